"""Issue 14's attacks under load, the ``attacks`` phase of ``make soak`` (benchmarks/soak.py).

One real ``lidarslam serve`` with its worker process (SQLite, the default limits). For each attack a bystander
client uploads 2D scans at 10 Hz to a session of its own from a second before the attack until it ends; recorded:
what the server answered the attacker, the server's RSS (the API process; the worker's beside it) before, at its
peak and after, the bystander's upload p50 / p95 during the attack, and how long after the attack the worker had
mapped every bystander frame. The goal (issue 14): p95 <= 100 ms and the server's RSS under 1 GB during any attack.

The attackers run in a process of their own at ``ATTACKER_NICE`` (19): in the field an attacker runs on another
machine, and its CPU does not come out of the server's and the bystander's. On this machine (2 cores, shared) the
attackers' threads at nice 0 took 0.25-0.5 cores during the JSON bodies, as much as the server and its worker
together. At nice 19 they get the CPU that the server, its worker, the bystander (nice 0) and other jobs leave; the
row says how many requests they got answered, so an attack weakened by it shows. The CPU of the server, its worker,
the attackers and the bystander during each attack is measured (psutil; getrusage in the attackers' process).

The same attacks, asserted, are the tests in tests/reliability/ named in each row.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import resource
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import reliability_helpers as rh
from test_config_bounds import DEPTH_REFUSED, LIDAR_REFUSED
from test_event_streams import open_stream, status_line
from test_frame_budget import COSTLY
from test_png_ihdr import INTR, two_ihdr_png
from test_png_ihdr import small_png as png_of
from test_stalled_bodies import Staller

from soak_bystander import write_bodies

MIB = 2**20
GOAL_P95_MS, GOAL_RSS_MB = 100.0, 1024.0
ATTACKER_NICE = 19  # the attackers' process: as on another machine, their CPU not taken from the server's share


@dataclass
class Context:
    server: rh.ServerProcess
    sensor: Any
    scans: list[Any]
    bodies: list[bytes]
    workdir: Path

    @property
    def bodies_file(self) -> Path:
        """The bystander's bodies, written once for its processes."""
        path = self.workdir / "bystander-bodies.bin"
        if not path.exists():
            write_bodies(path, self.bodies)
        return path


@dataclass
class Bystander:
    """Uploads scans at 10 Hz to its own session until stopped, in a process of its own (benchmarks/soak_bystander.py:
    another client, not a thread beside the attackers'); (monotonic time, latency ms) of every upload."""

    url: str
    bodies_file: Path
    sid: str = ""
    token: str = ""
    samples: list[tuple[float, float]] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    sent: int = 0
    proc: subprocess.Popen[str] | None = None

    def start(self) -> None:
        cmd = [sys.executable, str(Path(__file__).with_name("soak_bystander.py")), self.url, self.sid, self.token,
               str(self.bodies_file)]  # fmt: skip
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None and self.proc.stdout.readline().strip() == "ready"

    def stop(self) -> None:
        assert self.proc is not None
        out, _ = self.proc.communicate("", timeout=60)
        result = json.loads(out.strip().splitlines()[-1])
        self.samples = [(at, ms) for at, ms in result["samples"]]
        self.errors, self.sent = result["errors"], result["sent"]


class RssSampler:
    """The RSS of the server process and of its children (the worker), MB, every 0.1 s while running."""

    def __init__(self, pid: int) -> None:
        import psutil

        self.proc = psutil.Process(pid)
        self.server: list[float] = []
        self.worker: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)

    def sample(self) -> tuple[float, float]:
        import psutil

        try:
            server = self.proc.memory_info().rss / MIB
            worker = sum(c.memory_info().rss for c in self.proc.children(recursive=True)) / MIB
        except psutil.Error:
            return 0.0, 0.0
        return server, worker

    def _poll(self) -> None:
        while not self._stop.wait(0.1):
            server, worker = self.sample()
            self.server.append(server)
            self.worker.append(worker)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join()


def cpu_seconds(pid: int) -> tuple[float, float]:
    """The CPU seconds (user + system) used so far by process ``pid`` and by its children (the worker)."""
    import psutil

    try:
        proc = psutil.Process(pid)
        own = sum(proc.cpu_times()[:2])
        children = sum(sum(c.cpu_times()[:2]) for c in proc.children(recursive=True))
    except psutil.Error:
        return 0.0, 0.0
    return own, children


Attack = Callable[["Context"], tuple[str, bool]]


def _attacker(attack: Attack, ctx: Context, nice: int, conn: Any) -> None:
    """The attackers' process: lowered to ``nice``, it waits for the go, runs ``attack`` and sends back what was
    answered, whether as expected, its start and end (monotonic, shared by every process of the machine) and the
    CPU seconds its threads used."""
    os.nice(nice)
    conn.recv()
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.monotonic()
    try:
        outcome, ok = attack(ctx)
    except Exception as err:  # reported in the row, as not expected
        outcome, ok = f"the attack raised {err!r}", False
    t1 = time.monotonic()
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    conn.send((outcome, ok, t0, t1, cpu))
    conn.close()


@dataclass
class AttackerProcess:
    """``attack(ctx)`` in a forked process at ``nice`` (started before the samplers' threads: a fork with none)."""

    attack: Attack
    ctx: Context
    nice: int = ATTACKER_NICE
    proc: Any = None
    conn: Any = None

    def start(self) -> None:
        mp = multiprocessing.get_context("fork")
        self.conn, child = mp.Pipe()
        self.proc = mp.Process(target=_attacker, args=(self.attack, self.ctx, self.nice, child), daemon=True)
        self.proc.start()
        child.close()

    def run(self) -> tuple[str, bool, float, float, float]:
        """Go; (what was answered, as expected, start, end, the attackers' CPU seconds) once it ended."""
        self.conn.send("go")
        result = self.conn.recv()
        self.proc.join(30)
        return result


def new_session(http: httpx.Client, body: dict[str, Any]) -> tuple[str, str]:
    res = http.post("/api/v1/sessions", json=body)
    assert res.status_code == 201, (res.status_code, res.text[:300])
    return res.json()["id"], res.json()["token"]


def counted(codes: list[int]) -> str:
    return ", ".join(f"{n} x {c}" for c, n in sorted({c: codes.count(c) for c in set(codes)}.items()))


# ---------------------------------------------------------------- the attacks: (what was answered, as expected?)


def stalled_bodies(ctx: Context) -> tuple[str, bool]:
    """Item 1: 4 sockets, no token, Content-Length 16 MiB, all but the last byte, then silence; and 4 with tokens
    (their own depth sessions, which take 16 MiB frames; a lidar2d one refuses an LS2D body beyond 800 048 bytes
    from its headers) that send 1 MiB and go silent."""
    port, path = ctx.server.port, f"/api/v1/sessions/{'ab' * 16}/frames"
    with httpx.Client(base_url=ctx.server.url, timeout=30) as http:
        tokens = [new_session(http, {"kind": "depth"}) for _ in range(4)]
    anonymous = [Staller(port, path, None, 16 * MIB, 16 * MIB - 1) for _ in range(4)]
    held = [Staller(port, f"/api/v1/sessions/{sid}/frames", tok, 16 * MIB, MIB) for sid, tok in tokens]
    t0 = time.monotonic()
    try:
        first = [s.reply(5.0)[:12] for s in anonymous]
        second = [s.reply(30.0)[:12] for s in held]
        cut_s = time.monotonic() - t0
    finally:
        for s in anonymous + held:
            s.close()
    ok = all(r == b"HTTP/1.1 401" for r in first) and all(r == b"HTTP/1.1 408" for r in second)
    return (f"no token: {counted([int(r[9:12] or 0) for r in first])} from the headers; with tokens: "
            f"{counted([int(r[9:12] or 0) for r in second])} after {cut_s:.1f} s idle"), ok  # fmt: skip


def second_ihdr(ctx: Context) -> tuple[str, bool]:
    """Item 2: a depth part (and a confidence part) with IHDR 256x192 and then IHDR 12000x12000, zero IDAT."""
    meta = json.dumps({"seq": 0, "stamp": 0.0, "depth_scale": 0.001})
    out, ok = [], True
    with httpx.Client(base_url=ctx.server.url, timeout=120) as http:
        sid, token = new_session(http, {"kind": "depth", "width": 256, "height": 192, "intrinsics": INTR})
        for part, bits in (("depth", 16), ("confidence", 8)):
            files: dict[str, Any] = {"meta": (None, meta), "depth": ("d.png", png_of(16), "image/png")}
            files[part] = (f"{part}.png", two_ihdr_png(bits), "image/png")
            t0 = time.monotonic()
            res = http.post(f"/api/v1/sessions/{sid}/frames", headers=rh.auth(token), files=files)
            out.append(f"{part}: {res.status_code} in {time.monotonic() - t0:.2f} s")
            ok &= res.status_code == 413 and res.json().get("field") == part
    return "; ".join(out), ok


def config_overrides(ctx: Context) -> tuple[str, bool]:
    """Item 3: the unbounded overrides of the issue (and others) refused; the costliest config within the bounds
    mapped beside the bystander (40 scans)."""
    with httpx.Client(base_url=ctx.server.url, timeout=60) as http:
        codes = [http.post("/api/v1/sessions", json={**rh.lidar_session_body(ctx.sensor), "config": c}).status_code
                 for c, _field in LIDAR_REFUSED]  # fmt: skip
        depth = {"kind": "depth", "width": 256, "height": 192, "intrinsics": INTR}
        codes += [http.post("/api/v1/sessions", json={**depth, "config": c}).status_code for c, _ in DEPTH_REFUSED]
        sid, token = new_session(http, {**rh.lidar_session_body(ctx.sensor), "config": COSTLY})
        t0 = time.monotonic()
        for body in ctx.bodies[:40]:
            assert http.post(f"/api/v1/sessions/{sid}/frames", content=body,
                             headers=rh.binary_headers(token)).status_code == 200  # fmt: skip
        status: dict[str, Any] = {}
        while time.monotonic() - t0 < 180:
            status = http.get(f"/api/v1/sessions/{sid}", headers=rh.auth(token)).json()
            if status["frames_processed"] == 40:
                break
            time.sleep(0.2)
        took = time.monotonic() - t0
    ok = codes == [422] * len(codes) and status.get("frames_processed") == 40
    return (f"{len(codes)} unbounded overrides: {counted(codes)}; the costliest config within the bounds: 40 scans "
            f"mapped in {took:.1f} s ({status.get('errors', '?')} frames over the 10 s budget)"), ok  # fmt: skip


def fine_grid(ctx: Context) -> tuple[str, bool]:
    """Item 3's map: three 29 m scans, ``grid.resolution_m`` 0.01 (the finest allowed), ``grid.max_range_m`` 100,
    then ``GET map.pgm`` (at 0.005 m: 30 s and +3 GB in the API process before the bounds)."""
    import numpy as np

    from lidarslam.service.codec import ScanUpload

    body = {**rh.lidar_session_body(ctx.sensor), "range_max": 40.0,
            "config": {"grid": {"resolution_m": 0.01, "max_range_m": 100.0}}}  # fmt: skip
    ranges = np.full(len(ctx.sensor.angles), 29.0, dtype=np.float32)
    with httpx.Client(base_url=ctx.server.url, timeout=120) as http:
        sid, token = new_session(http, body)
        for i, scan in enumerate(ctx.scans[:3]):
            upload = ScanUpload(i, float(scan.stamp), ranges, None, tuple(scan.odom.as_vector()))  # type: ignore[arg-type]
            assert http.post(f"/api/v1/sessions/{sid}/frames", content=upload.encode(),
                             headers=rh.binary_headers(token)).status_code == 200  # fmt: skip
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60:
            st = http.get(f"/api/v1/sessions/{sid}", headers=rh.auth(token)).json()
            if st["frames_processed"] == 3 and st.get("checkpoint_seq") == 2:
                break
            time.sleep(0.1)
        t0 = time.monotonic()
        res = http.get(f"/api/v1/sessions/{sid}/map.pgm", headers=rh.auth(token))
        took = time.monotonic() - t0
    field_ = res.json().get("field") if res.headers.get("content-type", "").startswith("application/json") else None
    return f"`GET map.pgm`: {res.status_code} naming {field_} in {took:.2f} s", res.status_code == 413


def json_bodies(ctx: Context, seconds: float = 5.0) -> tuple[str, bool]:
    """Item 4: 3 clients posting a 15 MB JSON scan in a loop and one a 12 MB ``[{},{},...]``."""
    ranges_body = b'{"seq": 0, "stamp": 0.0, "ranges": [' + b"0.0," * (15 * MIB // 4 - 20) + b"0.0]}"
    objects_body = b"[" + b"{}," * (12 * MIB // 3) + b"{}]"
    with httpx.Client(base_url=ctx.server.url, timeout=60) as http:
        sessions = [new_session(http, rh.lidar_session_body(ctx.sensor)) for _ in range(4)]
    codes: list[int] = []
    stop = time.monotonic() + seconds

    def attack(body: bytes, sid: str, token: str) -> None:
        with httpx.Client(base_url=ctx.server.url, timeout=60) as http:
            while time.monotonic() < stop:
                res = http.post(f"/api/v1/sessions/{sid}/frames", content=body,
                                headers={**rh.auth(token), "Content-Type": "application/json"})  # fmt: skip
                codes.append(res.status_code)

    bodies = (ranges_body, ranges_body, ranges_body, objects_body)
    threads = [threading.Thread(target=attack, args=(b, *s)) for b, s in zip(bodies, sessions, strict=True)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return f"{len(codes)} bodies in {seconds:g} s: {counted(codes)}", set(codes) == {413}


def frame_headers(ctx: Context, seconds: float = 5.0) -> tuple[str, bool]:
    """Bodies a lidar2d session cannot take, in a loop: 15 MiB of ``text/plain`` and a 10 MiB LS2D body (the largest
    scan is 800 048 bytes); refused from their headers, none of the body read."""
    with httpx.Client(base_url=ctx.server.url, timeout=30) as http:
        sessions = [new_session(http, rh.lidar_session_body(ctx.sensor)) for _ in range(2)]
    cases = ((bytes(15 * MIB), "text/plain"), (bytes(10 * MIB), "application/octet-stream"))
    codes: dict[str, list[int]] = {ctype: [] for _, ctype in cases}
    stop = time.monotonic() + seconds

    def attack(body: bytes, ctype: str, sid: str, token: str) -> None:
        with httpx.Client(base_url=ctx.server.url, timeout=60) as http:
            while time.monotonic() < stop:
                res = http.post(f"/api/v1/sessions/{sid}/frames", content=body,
                                headers={**rh.auth(token), "Content-Type": ctype})  # fmt: skip
                codes[ctype].append(res.status_code)

    threads = [threading.Thread(target=attack, args=(*c, *s)) for c, s in zip(cases, sessions, strict=True)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    text, ls2d = codes["text/plain"], codes["application/octet-stream"]
    return (f"in {seconds:g} s: text/plain {counted(text)}; LS2D of 10 MiB {counted(ls2d)}",
            set(text) == {415} and set(ls2d) == {413})  # fmt: skip


def event_streams(ctx: Context, sockets: int = 200, hold_s: float = 5.0) -> tuple[str, bool]:
    """Item 5: 200 sockets ``GET .../events`` over 10 sessions that never read the stream."""
    with httpx.Client(base_url=ctx.server.url, timeout=30) as http:
        sessions = [new_session(http, rh.lidar_session_body(ctx.sensor)) for _ in range(10)]
    socks: list[socket.socket] = []
    try:
        for k in range(sockets):
            socks.append(open_stream(ctx.server.port, *sessions[k % len(sessions)]))
        codes = [status_line(s) for s in socks]
        time.sleep(hold_s)
    finally:
        for s in socks:
            with contextlib.suppress(OSError):
                s.close()
    return f"{sockets} streams held {hold_s:g} s: {counted(codes)}", set(codes) == {200, 429}


def session_quota(ctx: Context) -> tuple[str, bool]:
    """Item 6: anonymous ``POST /sessions`` in a loop from one address (127.0.0.2) until refused; then another
    address (127.0.0.3)."""
    body = rh.lidar_session_body(ctx.sensor)
    attacker = httpx.Client(base_url=ctx.server.url, timeout=30,
                            transport=httpx.HTTPTransport(local_address="127.0.0.2"))  # fmt: skip
    created, refused = 0, None
    with attacker:
        for _ in range(400):
            res = attacker.post("/api/v1/sessions", json=body)
            if res.status_code != 201:
                refused = res
                break
            created += 1
    with httpx.Client(base_url=ctx.server.url, timeout=30,
                      transport=httpx.HTTPTransport(local_address="127.0.0.3")) as other:  # fmt: skip
        other_code = other.post("/api/v1/sessions", json=body).status_code
    code = refused.status_code if refused is not None else 0
    retry = refused is not None and "retry-after" in refused.headers
    return (f"{created} created, then {code} {'with' if retry else 'without'} Retry-After; another address: "
            f"{other_code}"), code == 429 and not retry and other_code == 201  # fmt: skip


def repeated(seconds: float, send: Callable[[], list[int]]) -> list[int]:
    """The status codes of ``send()`` called again and again for ``seconds`` (at least once)."""
    codes, end = send(), time.monotonic() + seconds
    while time.monotonic() < end:
        codes += send()
    return codes


def huge_integers(ctx: Context) -> tuple[str, bool]:
    """Item 7: 400-digit integers in a scan's stamp and odometry, a config value, a skip's seq (in ranges such a
    number is beyond range_max, a no-return, by design)."""
    big = 10**400
    n = len(ctx.sensor.angles)
    with httpx.Client(base_url=ctx.server.url, timeout=30) as http:
        sid, token = new_session(http, rh.lidar_session_body(ctx.sensor))
        frames = f"/api/v1/sessions/{sid}/frames"
        scan = {"seq": 0, "stamp": 0.0, "ranges": [1.0] * n}
        config = {"grid": {"resolution_m": big}}

        def send() -> list[int]:
            codes = [http.post(frames, json=body, headers=rh.auth(token)).status_code
                     for body in ({**scan, "stamp": big}, {**scan, "odom": [big, 0, 0]})]  # (ranges: a no-return)
            codes.append(http.post("/api/v1/sessions", json={**rh.lidar_session_body(ctx.sensor), "config": config}
                                   ).status_code)  # fmt: skip
            codes.append(http.post(f"/api/v1/sessions/{sid}/skip", json={"seq": big},
                                   headers=rh.auth(token)).status_code)  # fmt: skip
            return codes

        codes = repeated(3.0, send)
    return f"4 cases, again for 3 s: {counted(codes)}", all(400 <= c < 500 for c in codes)


def small_items(ctx: Context) -> tuple[str, bool]:
    """The smaller ones: JSON NaN in ranges, ``skip {"seq": 2147483647}``, a wrong token on an unknown id."""
    n = len(ctx.sensor.angles)
    with httpx.Client(base_url=ctx.server.url, timeout=30) as http:
        sid, token = new_session(http, rh.lidar_session_body(ctx.sensor))
        nan_scan = json.dumps({"seq": 0, "stamp": 0.0, "ranges": [float("nan")] + [1.0] * (n - 1)})

        def send() -> list[int]:
            as_json = {**rh.auth(token), "Content-Type": "application/json"}
            return [
                http.post(f"/api/v1/sessions/{sid}/frames", content=nan_scan, headers=as_json).status_code,
                http.post(f"/api/v1/sessions/{sid}/skip", json={"seq": 2**31 - 1}, headers=rh.auth(token)).status_code,
                http.get(f"/api/v1/sessions/{'cd' * 16}", headers=rh.auth(token)).status_code,
            ]

        codes = repeated(3.0, send)
    nan, skip, unknown = codes[0::3], codes[1::3], codes[2::3]
    return (f"again for 3 s: NaN ranges {counted(nan)} (a re-send: a duplicate); skip 2147483647 {counted(skip)}; "
            f"unknown id {counted(unknown)}"), (set(nan), set(skip), set(unknown)) == ({200}, {422}, {403})  # fmt: skip


def no_attack(_ctx: Context, seconds: float = 5.0) -> tuple[str, bool]:
    """The baseline: the bystander alone (the machine's load from other jobs shows here)."""
    time.sleep(seconds)
    return f"(nothing sent for {seconds:g} s)", True


ATTACKS: list[tuple[str, str, Attack]] = [
    ("none: the bystander alone, 5 s", "", no_attack),
    ("4 stalled 16 MiB bodies without a token; 4 with tokens", "test_stalled_bodies.py", stalled_bodies),
    ("PNG with a second IHDR 12000x12000 (depth, confidence)", "test_png_ihdr.py", second_ihdr),
    ("unbounded session config; the costliest bounded one", "test_config_bounds.py, test_frame_budget.py",
     config_overrides),
    ("three 29 m scans, a 1 cm grid reaching 100 m, `GET map.pgm`", "test_config_bounds.py", fine_grid),
    ("3 x 15 MB JSON scans + 12 MB `[{},{},…]` in a loop, 5 s", "test_json_bodies.py", json_bodies),
    ("200 event streams never read, 10 sessions, 5 s", "test_event_streams.py", event_streams),
    ("15 MiB `text/plain` and 10 MiB LS2D bodies to a lidar2d session in a loop, 5 s", "test_frame_headers.py",
     frame_headers),
    ("`POST /sessions` in a loop from one address", "test_session_quota.py", session_quota),
    ("400-digit integers", "test_huge_integers.py", huge_integers),
    ("NaN ranges, skip 2^31-1, unknown session id", "test_small_items.py", small_items),
]


def under_attack(ctx: Context, attack: Attack, *, attacker_nice: int = ATTACKER_NICE) -> dict[str, Any]:
    """One attack, in a process of its own at ``attacker_nice``, with the bystander uploading and the RSS and CPU
    sampled; the row of the report."""
    import psutil

    by = Bystander(ctx.server.url, ctx.bodies_file)
    with httpx.Client(base_url=ctx.server.url, timeout=30) as http:
        by.sid, by.token = new_session(http, rh.lidar_session_body(ctx.sensor))
    attacker = AttackerProcess(attack, ctx, attacker_nice)
    attacker.start()
    by.start()
    assert by.proc is not None
    time.sleep(1.0)
    sampler = RssSampler(ctx.server.proc.pid)
    server_before, worker_before = sampler.sample()
    with sampler:
        cpu0, by_cpu0 = cpu_seconds(ctx.server.proc.pid), sum(psutil.Process(by.proc.pid).cpu_times()[:2])
        load_before = os.getloadavg()[0]
        outcome, ok, t0, t1, attacker_cpu = attacker.run()
        cpu1, by_cpu1 = cpu_seconds(ctx.server.proc.pid), sum(psutil.Process(by.proc.pid).cpu_times()[:2])
        load = os.getloadavg()[0]
    by.stop()
    lat = sorted(ms for at, ms in by.samples if t0 <= at <= t1)
    caught_up = None
    with httpx.Client(base_url=ctx.server.url, timeout=30) as http:
        while time.monotonic() - t1 < 120:
            st = http.get(f"/api/v1/sessions/{by.sid}", headers=rh.auth(by.token)).json()
            if st["frames_processed"] >= by.sent:
                caught_up = time.monotonic() - t1
                break
            time.sleep(0.05)
    time.sleep(max(0.0, t1 + 1.0 - time.monotonic()))
    server_after, worker_after = sampler.sample()

    def pct(p: float) -> float:
        return round(lat[min(len(lat) - 1, int(p * len(lat)))], 1) if lat else float("nan")

    span = max(t1 - t0, 1e-3)
    row: dict[str, Any] = {
        "outcome": outcome,
        "as_expected": ok,
        "seconds": round(t1 - t0, 1),
        "server_rss_mb": [round(server_before), round(max(sampler.server, default=server_before)), round(server_after)],
        "worker_rss_mb": [round(worker_before), round(max(sampler.worker, default=worker_before)), round(worker_after)],
        "bystander_uploads": len(lat),
        "bystander_p50_ms": round(statistics.median(lat), 1) if lat else float("nan"),
        "bystander_p95_ms": pct(0.95),
        "bystander_errors": by.errors[:5],
        "bystander_caught_up_s": None if caught_up is None else round(caught_up, 1),
        "load_1min": round(load, 1),
        "load_1min_before": round(load_before, 1),
        "attacker_nice": attacker_nice,
        # cores used on average during the attack: the server (API process), its worker, the attackers, the bystander
        "cpu_cores": {"server": round((cpu1[0] - cpu0[0]) / span, 2), "worker": round((cpu1[1] - cpu0[1]) / span, 2),
                      "attackers": round(attacker_cpu / span, 2), "bystander": round((by_cpu1 - by_cpu0) / span, 2)},
    }  # fmt: skip
    row["goal_met"] = bool(lat) and row["bystander_p95_ms"] <= GOAL_P95_MS and row["server_rss_mb"][1] < GOAL_RSS_MB
    return row


def last_line(done: subprocess.CompletedProcess[str], workdir: Path) -> str:
    """The exit code and the last line a command printed (the temporary folder shown as TMP)."""
    lines = (done.stdout + done.stderr).strip().splitlines() or [""]
    return f"exit {done.returncode}: `{lines[-1].replace(str(workdir), 'TMP')[:300]}`"


def corrupt_databases(workdir: Path) -> dict[str, str]:
    """Item 8: ``serve`` on a SQLite file with a garbage header, corrupt pages, 0 bytes; on PostgreSQL with damaged
    heap pages. What it printed and its exit code."""
    import test_corrupt_database as tc

    out: dict[str, str] = {}
    for how in ("garbage header", "corrupt pages", "zero bytes"):
        db = workdir / f"corrupt-{how.replace(' ', '-')}.db"
        tc.make_database(db)
        tc.corrupt(db, how)
        done = tc.serve(db, workdir)
        out[f"SQLite, {how}"] = last_line(done, workdir)
    with rh.pg_cluster() as pg:
        if pg is None:
            out["PostgreSQL"] = "skipped: PostgreSQL is not installed"
            return out
        url = pg.fresh_database("corrupt")
        sensor, scans = rh.sim_scans(60)
        rh.store_session(url, scans, sensor)
        tc.corrupt_relation(pg, url, "frames")
        done = subprocess.run([rh.PYTHON, "-m", "lidarslam.cli.main", "serve", "--port", str(rh.free_port()),
                               "--no-worker", "--db", url], capture_output=True, text=True, timeout=60)  # fmt: skip
        out["PostgreSQL, damaged heap pages of frames"] = last_line(done, workdir)
    return out


def secrets_of(server: rh.ServerProcess, db: Path) -> dict[str, str]:
    """Item 9 on the soak's own server: its output, its worker's command line, its database file's mode."""
    import psutil

    out = server.log.read_text(errors="replace")
    workers = [" ".join(c.cmdline()) for c in psutil.Process(server.proc.pid).children(recursive=True)]
    return {
        "admin token given with --admin-token": "printed" if rh.ADMIN in out else "not printed",
        "the worker's command line": "holds the database URL" if any("sqlite" in w for w in workers) else
                                     f"no database URL (`{workers[0].split(' -m ')[-1] if workers else '?'}`)",
        "the SQLite file it created": f"mode {db.stat().st_mode & 0o777:o}",
    }  # fmt: skip


def run_attacks(workdir: Path) -> dict[str, Any]:
    """Every attack of ATTACKS against one server with its worker; then the corrupt databases."""
    sensor, scans = rh.sim_scans(600, seed=2)
    bodies = [rh.scan_binary(i, s) for i, s in enumerate(scans)]
    db = workdir / "attacks.db"
    server = rh.start_server(f"sqlite:///{db}", workdir, worker=True)
    rows: dict[str, Any] = {}
    try:
        ctx = Context(server, sensor, scans, bodies, workdir)
        time.sleep(3.0)  # the worker's start-up (imports, kernels) is not an attack's
        secrets = secrets_of(server, db)
        for name, test, attack in ATTACKS:
            rows[name] = {"test": test, **under_attack(ctx, attack)}
    finally:
        server.stop()
    return {"attacks": rows, "secrets": secrets, "corrupt": corrupt_databases(workdir)}


def cpu_cell(r: dict[str, Any]) -> str:
    """The cores used during the attack: server / worker / attackers / bystander (rows of older runs: none)."""
    cpu = r.get("cpu_cores")
    return "" if not cpu else " / ".join(f"{cpu[k]:.2f}" for k in ("server", "worker", "attackers", "bystander"))


def report(results: dict[str, Any]) -> list[str]:
    """The Markdown lines of the attacks' section body."""
    rows = results["attacks"].values()
    nices = sorted({r["attacker_nice"] for r in rows if "attacker_nice" in r})
    attackers = "The bystander is a process of its own, the attackers threads of the soak's. "
    if nices:
        attackers = (f"The attackers run in a process of their own at nice {', '.join(map(str, nices))}, as on "
                     "another machine (their CPU not taken from the server's and the bystander's, which run at nice 0; "
                     "they get what is left, and *answered* shows how much they sent); the bystander is a process of "
                     "its own. ")  # fmt: skip
    lines = [
        "Each attack as an attacker sends it, against one `lidarslam serve` with its worker process (SQLite, default "
        "limits), while a bystander client uploads 2D scans (LS2D binary) at 10 Hz to its own session. *RSS*: the "
        "server (API) process before the attack / at its peak / a second after; the worker process beside it. "
        "*Mapped after*: seconds after the attack until the worker had mapped every bystander frame. *CPU*: the cores "
        "used on average during the attack by the server (API process) / its worker / the attackers / the bystander. "
        "*Load*: the machine's 1-minute load average as the attack began and as it ended (2 cores; other jobs' too). "
        f"{attackers}Goal (issue 14): bystander p95 <= {GOAL_P95_MS:g} ms and server RSS < 1 GB.",
        "",
        "| attack | answered | s | server RSS MB | worker RSS MB | bystander uploads, p50 / p95 ms | mapped after s "
        "| CPU cores | load | goal |",
        "|---|---|---:|---|---|---|---:|---|---|---|",
    ]
    for name, r in results["attacks"].items():
        flag = "" if r["as_expected"] else " **(not as expected)**"
        errors = f", {len(r['bystander_errors'])} errors" if r["bystander_errors"] else ""
        test = f" (`{r['test']}`)" if r["test"] else ""
        load = f"{r['load_1min_before']} / {r['load_1min']}" if "load_1min_before" in r else r.get("load_1min", "")
        lines.append(
            f"| {name}{test} | {r['outcome']}{flag} | {r['seconds']} | "
            f"{' / '.join(map(str, r['server_rss_mb']))} | {' / '.join(map(str, r['worker_rss_mb']))} | "
            f"{r['bystander_uploads']}, {r['bystander_p50_ms']} / {r['bystander_p95_ms']}{errors} | "
            f"{r['bystander_caught_up_s']} | {cpu_cell(r)} | {load} | {'met' if r['goal_met'] else '**not met**'} |"
        )
    lines += ["", "Secrets (item 9), on the server above:", ""]
    lines += [f"- {what}: {how}" for what, how in results.get("secrets", {}).items()]
    lines += ["", "A corrupt database (item 8), `lidarslam serve` on it:", ""]
    lines += [f"- {how}: {what}" for how, what in results["corrupt"].items()]
    return lines
