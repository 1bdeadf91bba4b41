"""``lidarslam replay CAPTURE --url URL``: stream a recorded capture to the mapping service like a live sensor.

What a user sees, in order: the live-view URL (before the first frame, so the browser can watch from the start),
how long the capture's own pace will take (when no ``--rate`` was given), a progress bar with the sending rate,
with ``--wait`` a second one while the service maps, then a few lines of summary (``--json``: one JSON object).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from lidarslam.cli.app import app
from lidarslam.errors import ReaderError, ServiceError

if TYPE_CHECKING:
    from lidarslam.service.replay_stream import ReplayPlan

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
    from lidarslam.cli.service_url import check_service_url
    from lidarslam.service.replay_stream import ReplayOptions, plan_replay

    check_service_url(url)
    if rate is not None and rate < 0:
        raise ServiceError(f"--rate {rate:g}: a rate is 0 (as fast as the service accepts) or positive")
    plan = plan_replay(_read_capture(capture), ReplayOptions(rate=rate, limit=limit, every=every, imu=not no_imu))
    summary = _stream(plan, url, rate, retries=retries, wait=wait, out=out, json_out=json_out)
    if json_out:
        typer.echo(json.dumps(summary))
        return
    for line in summary_lines(summary):
        typer.echo(line)


def _stream(plan: ReplayPlan, url: str, rate: float | None, *, retries: int, wait: bool, out: Path | None,
            json_out: bool) -> dict[str, Any]:  # fmt: skip
    """The plan's frames sent to a new session (with ``wait``, mapped, and with ``out`` downloaded); the
    summary (the keys of ``--json``)."""
    import numpy as np

    from lidarslam.cli.progress import progress_bar
    from lidarslam.cli.service_url import ReportUnreachable
    from lidarslam.service.client import ServiceClient, save_downloads
    from lidarslam.service.replay_stream import send_frames

    count = plan.count
    with ServiceClient(url, retries=retries, transport=ReportUnreachable(url, retries=retries)) as client:
        sid = client.create_session(plan.kind, **plan.capture.params)
        view = view_url(url, sid, client.token or "")  # create_session sets the session's token
        if not json_out:
            _announce(view, plan, rate)
        with progress_bar("replay", "frames", enabled=not json_out) as progress:
            task = progress.add_task("sending", total=count, rate=0.0)

            def sent(done: int, elapsed: float) -> None:
                progress.update(task, completed=done, rate=done / max(elapsed, 1e-9))

            stats = send_frames(client, sid, plan, rate, sent)
            status = wait_mapped(client, sid, count, progress) if wait else None
        summary: dict[str, Any] = {
            "session": sid,
            "token": client.token,
            "view": view,
            "frames": count,
            "imu_samples": stats.imu_samples,
            "upload_s": round(stats.upload_s, 3),
            "frames_per_s": round(count / max(stats.upload_s, 1e-9), 1),
            "p95_upload_ms": round(float(np.percentile(stats.latencies_ms, 95)), 2),
            "retries": client.retry_count,
        }
        if status is not None:
            summary.update(processed=status["frames_processed"], errors=status["errors"],
                           wall_s=round(time.monotonic() - stats.started, 3))  # fmt: skip
            if out is not None:
                summary["files"] = [str(p) for p in save_downloads(client, sid, plan.kind, out)]
    return summary


def _announce(view: str, plan: ReplayPlan, rate: float | None) -> None:
    """The live-view URL, and how long the capture's own pace takes when that is over half a minute."""
    typer.echo(f"live view: {view}")
    if rate is None and plan.count > 1:
        span = plan.span_s()
        if span > 30.0:
            typer.echo(f"sending at the capture's own pace: {duration_words(span)} "
                       "(--rate 0: as fast as the service accepts, --rate HZ: that many frames a second)",
                       err=True)  # fmt: skip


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


def _read_capture(path: Path) -> Any:
    """:func:`lidarslam.service.captures.load_capture`; a folder that is no capture gets the logs it holds named."""
    from lidarslam.service.captures import UnknownCaptureError, load_capture

    try:
        return load_capture(path)
    except UnknownCaptureError as err:
        if path.is_dir():  # neither a depth capture nor a ROS2 bag folder: name what it holds
            from lidarslam.cli.logs import folder_message

            raise ReaderError(folder_message(path, depth=True)) from err
        raise
