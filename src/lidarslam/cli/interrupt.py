"""Ctrl-C in the CLI: exit code 130 and one line, and long loops that stop between two steps.

A command that cleans up after Ctrl-C (a run folder written in part, or not at all) raises
:class:`Interrupted` with the line to print; :func:`lidarslam.cli.main.main` prints it and returns 130.
Any other Ctrl-C prints :data:`INTERRUPTED`.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

EXIT_INTERRUPTED = 130  # 128 + SIGINT, what shells report for a process stopped by Ctrl-C
INTERRUPTED = "interrupted (Ctrl-C)"


class Interrupted(Exception):  # noqa: N818 - a signal like KeyboardInterrupt, not an error
    """Ctrl-C, after the command cleaned up; the message is the one line printed before exit code 130."""


class StopRequest:
    """Set by the first Ctrl-C inside :func:`stop_on_ctrl_c`; the loop reads it between two steps."""

    def __init__(self) -> None:
        self.requested = False


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextmanager
def stop_on_ctrl_c() -> Iterator[StopRequest]:
    """Within the block the first Ctrl-C only sets ``requested``, so a loop can finish its step and stop with
    consistent state; a second one raises :class:`KeyboardInterrupt` at once. Outside the main thread (where
    Python cannot set signal handlers) Ctrl-C keeps its usual behaviour."""
    stop = StopRequest()
    if not _in_main_thread():
        yield stop
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        if stop.requested:
            raise KeyboardInterrupt
        stop.requested = True

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)
