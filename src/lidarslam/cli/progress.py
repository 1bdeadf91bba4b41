"""The progress bar every long command shows: on stderr (stdout stays for results and --json), drawn only
on a terminal (rich draws nothing when stderr is a pipe or a file), gone once the command prints its result."""

from __future__ import annotations

from typing import Any


def progress_bar(label: str, unit: str, *, enabled: bool = True) -> Any:
    """A rich Progress: ``label``, what is being done, the bar, done/total, ``{rate} {unit}/s``, time left.

    Tasks take a ``rate`` field: ``bar.add_task(what, total=n, rate=0.0)``; ``bar.update(task, completed=k,
    rate=r)``. A task with ``total=None`` pulses and shows no counts (a step of unknown length, such as
    reading a log).
    """
    from rich.console import Console
    from rich.progress import BarColumn, Progress, ProgressColumn, Task, TextColumn, TimeRemainingColumn
    from rich.text import Text

    class CountAndRate(ProgressColumn):
        def render(self, task: Task) -> Text:
            if task.total is None:
                return Text("")
            rate = task.fields.get("rate", 0.0)
            return Text(f"{task.completed:>{len(str(int(task.total)))}.0f}/{task.total:.0f}  {rate:6.1f} {unit}/s",
                        style="progress.download")  # fmt: skip

    console = Console(stderr=True)
    return Progress(
        TextColumn(f"[bold]{label}[/bold] {{task.description}}"),
        BarColumn(),
        CountAndRate(),
        TimeRemainingColumn(),
        console=console,
        disable=not (enabled and console.is_terminal),  # off a terminal rich would still end with an empty line
        transient=True,
    )
