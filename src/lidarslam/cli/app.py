"""The root typer application and its command groups.

Command modules import these objects and add their commands to them;
:mod:`lidarslam.cli.main` imports every command module.
"""

from __future__ import annotations

import typer

app = typer.Typer(
    name="lidarslam",
    help="Turn lidar scans into maps.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
bench_app = typer.Typer(help="Benchmarks: matchers against ground truth and each other.", no_args_is_help=True)
eval_app = typer.Typer(help="Evaluate trajectories and clouds against references.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
app.add_typer(eval_app, name="eval")
