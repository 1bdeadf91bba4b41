"""The bystander of the soak's attacks phase (benchmarks/soak_attacks.py): another client, uploading 2D scans at 10 Hz
to its own session, in a process of its own.

    python benchmarks/soak_bystander.py URL SESSION TOKEN BODIES   # BODIES: a file of LS2D bodies (write_bodies)

It prints ``ready``, uploads until its standard input closes, then prints one JSON line: ``samples`` (monotonic time
of each acknowledged upload, its latency in ms), ``errors``, ``sent``. Its own process because the attackers run as
threads of the soak's: beside them the bystander's thread waited for the GIL they held (its p95 during the JSON
bodies 292-374 ms, against 189-257 ms measured in a process of its own in the same minutes).
"""

from __future__ import annotations

import json
import struct
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx

LENGTH = struct.Struct("<I")


def write_bodies(path: Path, bodies: list[bytes]) -> None:
    """The bodies, each after its length (u32)."""
    path.write_bytes(b"".join(LENGTH.pack(len(b)) + b for b in bodies))


def read_bodies(path: Path) -> list[bytes]:
    data, bodies, off = path.read_bytes(), [], 0
    while off < len(data):
        (n,) = LENGTH.unpack_from(data, off)
        bodies.append(data[off + LENGTH.size : off + LENGTH.size + n])
        off += LENGTH.size + n
    return bodies


def upload(url: str, sid: str, token: str, bodies: list[bytes], stop: threading.Event, out: dict[str, Any]) -> None:
    """One body every 0.1 s (a late one is sent at once, not skipped) until ``stop``; ``out`` gets the results."""
    headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/octet-stream"}
    with httpx.Client(base_url=url, timeout=30) as http:
        start = time.monotonic()
        for i, body in enumerate(bodies):
            if stop.is_set():
                return
            time.sleep(max(0.0, start + i / 10 - time.monotonic()))
            t0 = time.perf_counter()
            try:
                res = http.post(f"/api/v1/sessions/{sid}/frames", content=body, headers=headers)
            except httpx.HTTPError as err:
                out["errors"].append(f"frame {i}: {err}")
                continue
            if res.status_code == 200:
                out["samples"].append((time.monotonic(), 1000 * (time.perf_counter() - t0)))
                out["sent"] = i + 1
            else:
                out["errors"].append(f"frame {i}: {res.status_code} {res.text[:120]}")


def main(argv: list[str]) -> None:
    url, sid, token, bodies_file = argv
    out: dict[str, Any] = {"samples": [], "errors": [], "sent": 0}
    stop = threading.Event()
    thread = threading.Thread(target=upload, args=(url, sid, token, read_bodies(Path(bodies_file)), stop, out))
    thread.start()
    print("ready", flush=True)
    sys.stdin.read()  # until the soak closes it
    stop.set()
    thread.join()
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
