"""Tables the CLI prints, cut nowhere: as wide as they need off a terminal (a pipe, a file), and on a
terminal too narrow for their columns turned a quarter (one column per row of the data), so a number is
never shortened to ``0.2…``."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

UNLIMITED = 10_000  # columns: what a table is measured in when nothing limits it


def console(*, stderr: bool = False, width: int | None = None) -> Any:
    """A rich console that prints text as given (no emoji codes such as ``:office:``, no markup guessing);
    off a terminal as wide as ``width`` (default 160) instead of 80."""
    from rich.console import Console

    probe = Console(stderr=stderr)
    wide = None if probe.is_terminal else (width or 160)
    return Console(stderr=stderr, emoji=False, highlight=False, markup=False, width=wide)


def build_table(title: str, columns: Sequence[str], rows: Sequence[Sequence[str]]) -> Any:
    """The first column names each row (left-aligned), the others hold values (right-aligned). Cells fold
    rather than end in an ellipsis when a terminal is narrower than anything else allows."""
    from rich.table import Table
    from rich.text import Text

    table = Table(title=Text(title))
    for k, name in enumerate(columns):
        table.add_column(name, justify="left" if k == 0 else "right", overflow="fold")
    for row in rows:
        table.add_row(*row)
    return table


def print_table(title: str, columns: Sequence[str], rows: Sequence[Sequence[str]]) -> None:
    """Print a table whole: natural width off a terminal; on one, headers wrapped at spaces when that is
    enough, else transposed (``columns[0]`` then one column per row)."""
    from rich.measure import Measurement

    def measure(c: Any, t: Any) -> Measurement:
        return Measurement.get(c, c.options.update_width(UNLIMITED), t)

    table = build_table(title, columns, rows)
    probe = console()
    if not probe.is_terminal:
        console(width=max(80, measure(probe, table).maximum)).print(table)
        return
    if measure(probe, table).minimum > probe.width and rows:
        transposed = [[name, *(row[k] for row in rows)] for k, name in enumerate(columns) if k > 0]
        table = build_table(title, [columns[0], *(row[0] for row in rows)], transposed)
    probe.print(table)
