"""A ``lidarslam`` command with a CPU-weighted stack sampler in its process: every 2 ms each thread's CPU time used
since the last look (its own clock, ``pthread_getcpuclockid``) is charged to where it is (the innermost lidarslam
line and the innermost function); the totals are written to ``$SAMPLE_OUT`` at exit. Stdlib only (no py-spy here).

    SAMPLE_OUT=api.txt .venv/bin/python benchmarks/cpu_sampler.py serve --port 8000   # then stop it with SIGTERM

Used by ``bench_upload_page.py --profile-api FILE``. Child processes (the worker) are not sampled.
"""

from __future__ import annotations

import atexit
import collections
import os
import signal
import sys
import threading
import time
from types import FrameType

OUT = os.environ.get("SAMPLE_OUT", "cpu_samples.txt")
cpu_by: collections.defaultdict[tuple[str, str | None, str], float] = collections.defaultdict(float)
thread_cpu: collections.defaultdict[str, float] = collections.defaultdict(float)
last: dict[int, float] = {}


def key(frame: FrameType) -> tuple[str, str | None]:
    """(innermost function, innermost line of lidarslam's own code) of a stack."""
    leaf = f"{frame.f_code.co_filename.rsplit('/', 2)[-1]}:{frame.f_code.co_name}"
    mine = None
    f: FrameType | None = frame
    while f is not None:
        fn = f.f_code.co_filename
        if "/lidarslam/" in fn and mine is None:
            mine = f"{fn.rsplit('/', 1)[-1]}:{f.f_code.co_name}:{f.f_lineno}"
        f = f.f_back
    return leaf, mine


def sample() -> None:
    me = threading.get_ident()
    names: dict[int | None, str] = {}
    while True:
        time.sleep(0.002)
        for t in threading.enumerate():
            names[t.ident] = t.name
        for ident, frame in sys._current_frames().items():
            if ident == me:
                continue
            try:
                c = time.clock_gettime(time.pthread_getcpuclockid(ident))
            except OSError:
                continue
            d = c - last.get(ident, c)
            last[ident] = c
            if d > 0:
                leaf, mine = key(frame)
                name = names.get(ident, "?").split("-")[0].split("_")[0]
                cpu_by[(name, mine, leaf)] += d
                thread_cpu[name] += d


def dump() -> None:
    with open(OUT, "w") as f:
        total = sum(thread_cpu.values())
        f.write(f"total sampled cpu {total:.2f} s\n")
        for n, v in sorted(thread_cpu.items(), key=lambda kv: -kv[1]):
            f.write(f"thread {n}: {v:.2f} s\n")
        for (n, mine, leaf), v in sorted(cpu_by.items(), key=lambda kv: -kv[1])[:60]:
            f.write(f"{v:7.3f} {n:14s} {mine}  <- {leaf}\n")


if __name__ == "__main__":
    atexit.register(dump)
    # uvicorn re-raises the SIGTERM it shut down on, once its own handler is gone: dump then, not die unwritten.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    threading.Thread(target=sample, daemon=True, name="sampler").start()
    from lidarslam.cli.main import main

    sys.argv = ["lidarslam", *sys.argv[1:]]
    main()
