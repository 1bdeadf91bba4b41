"""``lidarslam replay CAPTURE --url URL``: stream a recorded capture to the mapping service like a live sensor.

What a user sees, in order: the live-view URL (before the first frame, so the browser can watch from the start),
how long the capture's own pace will take (when no ``--rate`` was given), a progress bar with the sending rate,
with ``--wait`` a second one while the service maps, then a few lines of summary (``--json``: one JSON object).
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import typer

from lidarslam.cli.app import app
from lidarslam.errors import ServiceError

# --wait gives up when the service has processed no frame for this long (a stalled or missing worker)
STALL_S = 600.0


def view_url(base: str, sid: str, token: str) -> str:
    """The browser's live view of a session (the token travels in the fragment, never to a server log)."""
    return f"{base.rstrip('/')}/view/{sid}#token={token}"


def duration_words(seconds: float) -> str:
    """``7 min 12 s``, ``42 s``, ``1 h 3 min``."""
    s = round(seconds)
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60} s"
    return f"{s // 3600} h {s % 3600 // 60} min"


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """The readable form of replay's summary (the same keys as ``--json``)."""
    lines = [
        f"session {summary['session']}: sent {summary['frames']} frames in {summary['upload_s']:.1f} s "
        f"({summary['frames_per_s']:.1f} frames/s, 95 % of uploads under {summary['p95_upload_ms']:.0f} ms"
        + (f", {summary['retries']} retried" if summary["retries"] else "")
        + ")"
    ]
    if summary["imu_samples"]:
        lines.append(f"  with {summary['imu_samples']} IMU samples")
    if "processed" in summary:
        errors = summary["errors"]
        lines.append(f"  mapped {summary['processed']} frames" + (f", {errors} failed" if errors else ", no errors")
                     + f", {summary['wall_s']:.1f} s from the first upload")  # fmt: skip
    if summary.get("files"):
        folder = Path(summary["files"][0]).parent
        lines.append(f"  wrote {folder}: " + ", ".join(Path(f).name for f in summary["files"]))
    return lines


@app.command("replay", short_help="Stream a recorded capture to the service like a live sensor.")
def replay(
    capture: Path = typer.Argument(
        ..., metavar="CAPTURE", help="A recorded capture: 2D log (CARMEN, bag, .dat) or depth capture folder."),
    url: str = typer.Option("http://127.0.0.1:8000", help="URL of the mapping service (lidarslam serve)."),
    rate: float = typer.Option(
        None, help="Frames per second to send. Default: the capture's own pace, as long as it was recorded; "
        "0: as fast as the service accepts them."
    ),
    wait: bool = typer.Option(False, "--wait", help="Wait until every frame is processed."),
    out: Path = typer.Option(None, help="With --wait: download trajectory.tum and the map into this folder."),
    limit: int = typer.Option(0, min=0, help="Send only the first N frames (0 = all)."),
    every: int = typer.Option(1, min=1, help="Send every N-th frame (6: a 60 Hz capture at 10 Hz)."),
    no_imu: bool = typer.Option(False, "--no-imu", help="Depth: send depth only, not the capture's IMU samples."),
    json_out: bool = typer.Option(False, "--json", help="Print a JSON summary."),
    retries: int = typer.Option(8, min=0, help="Retries per request (exponential backoff, honouring Retry-After)."),
) -> None:
    """Stream a recorded capture to the service like a live sensor; prints the live-view URL first, then a
    summary."""
    import numpy as np

    from lidarslam.cli.progress import progress_bar
    from lidarslam.cli.service import _read_capture
    from lidarslam.cli.service_url import ReportUnreachable, check_service_url
    from lidarslam.service.client import ImuChunker, ServiceClient, save_downloads

    check_service_url(url)
    if rate is not None and rate < 0:
        raise ServiceError(f"--rate {rate:g}: a rate is 0 (as fast as the service accepts) or positive")

    from lidarslam.service.captures import add_imu_params, frame_upload

    loaded = _read_capture(capture)
    kind, all_frames, params, imu = loaded.kind, loaded.frames, loaded.params, loaded.imu
    picked = range(0, len(all_frames), every)
    frames: Sequence[Any] = [all_frames[i] for i in picked] if every > 1 and kind == "lidar2d" else all_frames
    if every > 1 and kind == "depth":  # lazy: frames are read from disk as they are sent
        from lidarslam.types.depth import LazyFrames

        frames = LazyFrames(len(picked), lambda i: all_frames[picked[i]])
    count = min(len(frames), limit) if limit > 0 else len(frames)
    chunker = None
    if kind == "depth" and imu is not None and not no_imu:  # each frame carries the samples since the last
        add_imu_params(params, imu)
        chunker = ImuChunker(imu)
    imu_sent = 0
    stamp0 = float(frames[0].stamp)
    with ServiceClient(url, retries=retries, transport=ReportUnreachable(url, retries=retries)) as client:
        sid = client.create_session(kind, **params)
        view = view_url(url, sid, client.token or "")  # create_session sets the session's token
        if not json_out:
            typer.echo(f"live view: {view}")
            if rate is None and count > 1:
                span = float(frames[count - 1].stamp) - stamp0
                if span > 30.0:
                    typer.echo(f"sending at the capture's own pace: {duration_words(span)} "
                               "(--rate 0: as fast as the service accepts, --rate HZ: that many frames a second)",
                               err=True)  # fmt: skip
        start = time.monotonic()
        latencies: list[float] = []
        with progress_bar("replay", "frames", enabled=not json_out) as progress:
            task = progress.add_task("sending", total=count, rate=0.0)
            for i in range(count):
                frame = frames[i]
                due = start + (frame.stamp - stamp0 if rate is None else (i / rate if rate > 0 else 0.0))
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                t0 = time.perf_counter()
                chunk = chunker.next(float(frame.stamp)) if chunker is not None else None
                imu_sent += len(chunk.stamps) if chunk is not None else 0
                client.send(sid, frame_upload(loaded, i, frame, chunk))
                latencies.append((time.perf_counter() - t0) * 1000.0)
                progress.update(task, completed=i + 1, rate=(i + 1) / max(time.monotonic() - start, 1e-9))
            upload_s = time.monotonic() - start
            status = wait_mapped(client, sid, count, progress) if wait else None
        summary: dict[str, Any] = {
            "session": sid,
            "token": client.token,
            "view": view,
            "frames": count,
            "imu_samples": imu_sent,
            "upload_s": round(upload_s, 3),
            "frames_per_s": round(count / max(upload_s, 1e-9), 1),
            "p95_upload_ms": round(float(np.percentile(latencies, 95)), 2),
            "retries": client.retry_count,
        }
        if status is not None:
            summary.update(processed=status["frames_processed"], errors=status["errors"],
                           wall_s=round(time.monotonic() - start, 3))  # fmt: skip
            if out is not None:
                summary["files"] = [str(p) for p in save_downloads(client, sid, kind, out)]
    if json_out:
        typer.echo(json.dumps(summary))
        return
    for line in summary_lines(summary):
        typer.echo(line)


def wait_mapped(client: Any, sid: str, count: int, progress: Any, *, poll_s: float = 0.25) -> dict[str, Any]:
    """Poll the session until its ``count`` frames are processed and the checkpoint caught up with them (what
    the downloads are rendered from), with a progress bar of the frames mapped; the last status. A
    ServiceError when no frame was processed for STALL_S seconds."""
    task = progress.add_task("mapping", total=count, rate=0.0)
    start = last_change = time.monotonic()
    last = -1
    while True:
        st = client.status(sid)
        done = int(st["frames_processed"])
        now = time.monotonic()
        if done != last:
            last, last_change = done, now
            progress.update(task, completed=done, rate=done / max(now - start, 1e-9))
        if done >= count and st["checkpoint_seq"] == st["next_seq"] - 1:
            return dict(st)
        if now - last_change > STALL_S:
            worker = "" if st.get("worker") else " (no worker holds the session: is one running?)"
            raise ServiceError(f"session {sid}: {done}/{count} frames processed and none for "
                               f"{STALL_S:.0f} s{worker}")  # fmt: skip
        time.sleep(poll_s)
