"""The root typer application and its command groups.

Command modules import these objects and add their commands to them;
:mod:`lidarslam.cli.main` imports every command module.

Help is click's plain layout (``rich_markup_mode=None``): typer's rich panels print a ``<bool>`` type after
every flag (``--plot <bool>``), which reads as if the flag took a value.
"""

from __future__ import annotations

from typing import Annotated, Any

import typer

PLAIN_HELP: dict[str, Any] = {"rich_markup_mode": None, "no_args_is_help": True}

app = typer.Typer(
    name="lidarslam",
    help="Turn lidar scans into maps.",
    add_completion=False,
    pretty_exceptions_enable=False,
    **PLAIN_HELP,
)
bench_app = typer.Typer(help="Benchmarks: matchers against ground truth and each other.", **PLAIN_HELP)
eval_app = typer.Typer(help="Evaluate trajectories and clouds against references.", **PLAIN_HELP)
app.add_typer(bench_app, name="bench")
app.add_typer(eval_app, name="eval")


def package_version() -> str:
    """The installed lidarslam's version (the source tree's when it runs uninstalled)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("lidarslam")
    except PackageNotFoundError:
        from lidarslam import __version__

        return __version__


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"lidarslam {package_version()}")
        raise typer.Exit()


@app.callback()
def root(
    version: Annotated[bool, typer.Option(
        "--version", callback=_print_version, is_eager=True, help="Print the version and exit.")] = False,
) -> None:
    """Turn lidar scans into maps."""
