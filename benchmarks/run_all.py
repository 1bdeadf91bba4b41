"""Run every ``benchmarks/bench_*.py`` in turn (``make bench``); each rewrites its own section of
docs/BENCHMARKS.md. Extra arguments are passed to every script (e.g. ``--quick``).

    .venv/bin/python benchmarks/run_all.py [--only NAME ...] [script args]
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv: list[str]) -> int:
    only: list[str] = []
    rest: list[str] = []
    it = iter(argv)
    for a in it:
        if a == "--only":
            only.append(next(it, ""))
        else:
            rest.append(a)
    scripts = sorted(p for p in HERE.glob("bench_*.py") if not only or any(o in p.stem for o in only))
    if not scripts:
        print("no benchmark scripts found", file=sys.stderr)
        return 1
    failed: list[str] = []
    for script in scripts:
        t0 = time.perf_counter()
        print(f"==> {script.name}", flush=True)
        code = subprocess.call([sys.executable, str(script), *rest], cwd=HERE.parent)
        print(f"<== {script.name}: exit {code} after {time.perf_counter() - t0:.0f} s", flush=True)
        if code != 0:
            failed.append(script.name)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
