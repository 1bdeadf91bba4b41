"""Entry point: known errors become one line on stderr and exit code 1."""

from __future__ import annotations

import importlib
import sys

import click

from lidarslam.cli.app import app
from lidarslam.errors import LidarSlamError

# Each module adds its commands to the app on import.
COMMAND_MODULES: tuple[str, ...] = ("match2d", "slam2d", "service", "map3d", "evaluate")


def load_commands() -> None:
    for name in COMMAND_MODULES:
        importlib.import_module(f"lidarslam.cli.{name}")


def main(argv: list[str] | None = None) -> int:
    load_commands()
    try:
        app(args=argv, standalone_mode=False)
    except LidarSlamError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except click.exceptions.Abort:
        print("aborted", file=sys.stderr)
        return 1
    except click.ClickException as err:
        err.show()
        return err.exit_code
    except click.exceptions.Exit as err:
        return int(err.exit_code)
    return 0


if __name__ == "__main__":
    sys.exit(main())
