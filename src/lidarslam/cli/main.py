"""Entry point: what each way of failing prints and which exit code it returns.

- a usage error (unknown option or command, missing or malformed argument): click's usage line, a hint
  and ``Error: ...`` on stderr, exit code 2;
- a known error (:class:`LidarSlamError`): ``error: ...``, one line, exit code 1;
- Ctrl-C: one line, exit code 130 (the command may have written a partial run, see ``cli/interrupt.py``);
- anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import importlib
import sys

import typer

from lidarslam.cli.app import app
from lidarslam.cli.interrupt import EXIT_INTERRUPTED, INTERRUPTED, Interrupted
from lidarslam.errors import LidarSlamError

# Each module adds its commands to the app on import, in the order of --help.
COMMAND_MODULES: tuple[str, ...] = (
    "match2d", "slam2d", "localize", "merge", "map3d", "export", "evaluate", "service", "replay",
)


def load_commands() -> None:
    for name in COMMAND_MODULES:
        importlib.import_module(f"lidarslam.cli.{name}")


def main(argv: list[str] | None = None) -> int:
    try:
        load_commands()
        code = app(args=argv, prog_name="lidarslam", standalone_mode=False)
    except Interrupted as err:
        print(err, file=sys.stderr)
        return EXIT_INTERRUPTED
    except KeyboardInterrupt:
        print(INTERRUPTED, file=sys.stderr)
        return EXIT_INTERRUPTED
    except LidarSlamError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except typer.Abort:
        print("aborted", file=sys.stderr)
        return 1
    except typer.TyperException as err:
        # Usage errors. typer >= 0.26 raises them from its own copy of click (typer._click), so
        # click.ClickException never matches; typer >= 0.28 roots them at the public TyperException.
        show = getattr(err, "show", None)
        if callable(show):
            show()
        else:
            print(f"Error: {err.format_message()}", file=sys.stderr)
        return int(err.exit_code)
    # Without standalone mode typer returns what a command returned (None), or the code of a typer.Exit;
    # it turns Ctrl-C into typer.Exit(130) itself.
    if code == EXIT_INTERRUPTED:
        print(INTERRUPTED, file=sys.stderr)
    return code if isinstance(code, int) else 0


if __name__ == "__main__":
    sys.exit(main())
