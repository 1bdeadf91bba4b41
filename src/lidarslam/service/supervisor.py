"""Keeps the worker subprocess of ``lidarslam serve`` alive: restarts it, with backoff, whenever it dies.

A worker that crashes (or is killed) loses nothing: its lease expires and the restarted worker resumes the
session from its last checkpoint. Without a supervisor the frames behind ``serve`` would stay pending.
"""

from __future__ import annotations

import logging
import subprocess
import threading
from collections.abc import Mapping, Sequence

log = logging.getLogger("lidarslam.supervisor")


class WorkerSupervisor:
    """Runs ``command`` in a subprocess and restarts it after it exits, until :meth:`stop`."""

    def __init__(
        self,
        command: Sequence[str],
        env: Mapping[str, str],
        *,
        min_backoff_s: float = 1.0,
        max_backoff_s: float = 30.0,
        healthy_after_s: float = 60.0,
    ) -> None:
        self._command = list(command)
        self._env = dict(env)
        self._min_backoff_s = min_backoff_s
        self._max_backoff_s = max_backoff_s
        self._healthy_after_s = healthy_after_s
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self._child: subprocess.Popen[bytes] | None = None
        self._thread = threading.Thread(target=self._run, daemon=True, name="worker-supervisor")
        self.starts = 0

    def start(self) -> WorkerSupervisor:
        self._thread.start()
        return self

    def _run(self) -> None:
        backoff = self._min_backoff_s
        while not self._stopping.is_set():
            with self._lock:
                if self._stopping.is_set():
                    return
                self._child = subprocess.Popen(self._command, env=self._env)
                self.starts += 1
                child = self._child
            try:
                code = child.wait(timeout=self._healthy_after_s)
                ran_long = False
            except subprocess.TimeoutExpired:
                code = child.wait()
                ran_long = True
            if self._stopping.is_set():
                return
            backoff = self._min_backoff_s if ran_long else min(backoff * 2.0, self._max_backoff_s)
            log.warning("worker exited with code %s; restarting in %.0f s", code, backoff)
            self._stopping.wait(backoff)

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop restarting and end the current worker (SIGTERM, then SIGKILL after ``timeout_s``)."""
        with self._lock:
            self._stopping.set()
            child = self._child
        if child is not None and child.poll() is None:
            child.terminate()
            try:
                child.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
        self._thread.join(timeout=timeout_s)
