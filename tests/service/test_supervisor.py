import os
import sys
import time

from lidarslam.service.supervisor import WorkerSupervisor


def test_a_worker_that_dies_is_restarted_and_stop_ends_it(tmp_path) -> None:
    marker = tmp_path / "starts"
    # each start appends a line, then the "worker" dies at once
    crash = [sys.executable, "-c", f"open({str(marker)!r}, 'a').write('x\\n')"]
    supervisor = WorkerSupervisor(crash, dict(os.environ), min_backoff_s=0.05, max_backoff_s=0.1).start()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and (not marker.exists() or len(marker.read_text().split()) < 3):
        time.sleep(0.05)
    supervisor.stop()
    assert len(marker.read_text().split()) >= 3
    assert supervisor.starts >= 3


def test_stop_terminates_a_running_worker() -> None:
    sleeper = [sys.executable, "-c", "import time; time.sleep(60)"]
    supervisor = WorkerSupervisor(sleeper, dict(os.environ)).start()
    deadline = time.monotonic() + 10
    while supervisor.starts == 0 and time.monotonic() < deadline:
        time.sleep(0.02)
    started = time.monotonic()
    supervisor.stop(timeout_s=5)
    assert time.monotonic() - started < 6
    assert supervisor.starts == 1
