"""A time budget per frame (issue 14, item 3): a frame still being mapped after ``budget_s`` is stopped.

The worker runs each frame through :meth:`FrameBudget.run`. A watchdog thread raises :class:`FrameOverBudget` in
the worker's thread once the budget is spent (``PyThreadState_SetAsyncExc``: delivered at the thread's next
Python bytecode, so it works in the main thread and in any other, unlike a signal). The pipeline it interrupted is
in an unknown state mid-frame: the worker records the frame as failed and rebuilds the pipeline from its checkpoint
and the frames committed since, without the stopped frames (:data:`OVER_BUDGET`), so a resumed session reaches the
same state as the one that went on.

Limit: the exception lands only between bytecodes. A single call into compiled code (a numba kernel, GTSAM's
optimiser) ends first; the config bounds (:mod:`lidarslam.service.config_bounds`) keep every such call short. Landing
as such a call returns, it may come out as another error (numba's dispatcher: ``SystemError: ... returned a result
with an exception set``): whatever a call raises once :attr:`FrameBudget.fired` is the budget's stop.
"""

from __future__ import annotations

import ctypes
import threading
import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")
# The error text of a stopped frame, after "frame N: "; the replay after a checkpoint skips frames recorded with it.
OVER_BUDGET = "over its time budget"


class FrameOverBudget(BaseException):
    """Raised inside the worker's thread when the frame in hand has spent its budget. A BaseException, so the
    pipeline's own ``except Exception`` handlers do not swallow it."""


def over_budget_error(seq: int, budget_s: float, elapsed_s: float) -> str:
    """The error recorded against a stopped frame (the pose row's ``error``, the session's ``last_error``)."""
    return (f"frame {seq}: {OVER_BUDGET} of {budget_s:g} s: stopped after {elapsed_s:.2f} s and left out of the "
            "map; the session goes on with the next frame")  # fmt: skip


def _raise_in(thread_id: int, exc: type[BaseException] | None) -> None:
    """Set (or with None clear) the asynchronous exception pending in thread ``thread_id``."""
    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread_id), ctypes.py_object(exc) if exc else None)


class FrameBudget:
    """Runs calls under a deadline of ``budget_s`` seconds each (0 or less: no budget), one call at a time."""

    def __init__(self, budget_s: float) -> None:
        self.budget_s = budget_s
        self._cond = threading.Condition()
        self._armed: tuple[int, float] | None = None  # (thread id, monotonic deadline) of the call in hand
        self._fired = False
        self._closed = False
        self._thread: threading.Thread | None = None

    def run(self, fn: Callable[[], T]) -> T:
        """``fn()``; FrameOverBudget when it has not returned ``budget_s`` after the start."""
        if self.budget_s <= 0:
            return fn()
        self._start()
        with self._cond:
            self._armed, self._fired = (threading.get_ident(), time.monotonic() + self.budget_s), False
            self._cond.notify()
        try:
            return fn()
        finally:
            with self._cond:
                if self._fired:  # fired as fn returned: the exception may still be pending; never let it out later
                    _raise_in(threading.get_ident(), None)
                self._armed, self._fired = None, False

    @property
    def fired(self) -> bool:
        """Whether the call in hand has had its budget's stop raised into it."""
        with self._cond:
            return self._fired

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()

    def _start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._watch, daemon=True, name="frame-budget")
            self._thread.start()

    def _watch(self) -> None:
        with self._cond:
            while not self._closed:
                if self._armed is None or self._fired:
                    self._cond.wait()
                    continue
                thread_id, deadline = self._armed
                left = deadline - time.monotonic()
                if left > 0:
                    self._cond.wait(left)
                    continue
                _raise_in(thread_id, FrameOverBudget)
                self._fired = True
