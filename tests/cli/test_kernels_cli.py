"""The numba kernels: a first run says it compiles them and keeps the compilation out of the timing; ``make
install`` compiles them up front. Real subprocesses, each with a numba cache of its own (NUMBA_CACHE_DIR).

Compiling every kernel takes about a minute on two cores, so it is done once: ``make install``'s command fills an
empty cache (:func:`installed_cache`), and the first-match test runs on a copy of that cache with one kernel's
entries taken out, which it then compiles alone (extract_scan: ~8 s here, inside the match's timing it would show
as seconds)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from lidarslam.cli.kernels import COMPILING

CLI = [sys.executable, "-m", "lidarslam.cli.main"]
ROOT = Path(__file__).resolve().parents[2]
# numba names a kernel's cache files <module>.<function>-<line>.<python>[.<n>].nbi/.nbc
UNCACHED_KERNEL = "_segment_kernels.extract_scan-*"


def run(args: list[str], cache: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    return subprocess.run(args, capture_output=True, text=True, timeout=600, env=env)


@pytest.fixture(scope="module")
def installed_cache(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess[str]]:
    """An empty numba cache after ``python -m lidarslam.cli.kernels`` (make install), and what that printed."""
    cache = tmp_path_factory.mktemp("numba-cache")
    return cache, run([sys.executable, "-m", "lidarslam.cli.kernels"], cache)


def test_the_first_match_says_it_compiles_and_does_not_time_it(
    installed_cache: tuple[Path, subprocess.CompletedProcess[str]], tmp_path: Path
) -> None:
    assert installed_cache[1].returncode == 0, installed_cache[1].stderr
    cache = tmp_path / "cache"
    shutil.copytree(installed_cache[0], cache)
    removed = list(cache.rglob(UNCACHED_KERNEL))
    assert removed, f"no cache file {UNCACHED_KERNEL} in {cache}: has numba's cache layout changed?"
    for path in removed:
        path.unlink()
    first = run([*CLI, "match", "sim:office", "--pair", "0", "1", "--json"], cache)
    assert first.returncode == 0, first.stderr
    assert first.stderr.splitlines() == [COMPILING]
    # compiling takes seconds (all kernels: a minute); the match itself a few milliseconds (was 166171.75 ms)
    assert json.loads(first.stdout)["ms"] < 2000
    again = run([*CLI, "match", "sim:office", "--pair", "0", "1", "--json"], cache)
    assert again.returncode == 0 and again.stderr == ""  # loaded from the cache, nothing to say
    assert json.loads(again.stdout)["ms"] < 2000


def test_make_install_compiles_the_kernels_up_front(
    installed_cache: tuple[Path, subprocess.CompletedProcess[str]]
) -> None:
    install = next(line for line in (ROOT / "Makefile").read_text().splitlines() if "lidarslam.cli.kernels" in line)
    assert install.lstrip().startswith("$(PY) -m lidarslam.cli.kernels")
    cache, warm = installed_cache
    assert warm.returncode == 0, warm.stderr
    assert warm.stderr.splitlines() == [COMPILING, "kernels compiled and cached"]
    again = run([sys.executable, "-m", "lidarslam.cli.kernels"], cache)
    assert again.stderr.splitlines() == ["kernels already cached"]
    bench = run([*CLI, "bench", "match", "sim:office", "--pairs", "3", "--methods", "features", "--json"], cache)
    assert bench.returncode == 0 and bench.stderr == "", bench.stderr


def test_serve_says_its_worker_compiles_on_a_first_run(tmp_path: Path) -> None:
    import signal

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    args = [*CLI, "serve", "--port", "0", "--db", f"sqlite:///{tmp_path / 's.db'}", "--worker-mode", "thread"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout is not None and proc.stderr is not None
        assert proc.stdout.readline().startswith("lidarslam service on ")
        assert proc.stdout.readline().startswith("sessions: ")
        first = proc.stderr.readline()
        assert first.startswith("the worker is compiling its kernels (first run only")
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()


def test_slam2d_takes_the_feature_matcher_kernels_only_when_its_front_end_uses_them(
    installed_cache: tuple[Path, subprocess.CompletedProcess[str]], tmp_path: Path
) -> None:
    import numpy as np

    from lidarslam.io.carmen import write_carmen
    from lidarslam.sim import sensors, simulate_sequence, worlds

    assert installed_cache[1].returncode == 0, installed_cache[1].stderr
    cache = tmp_path / "cache"
    shutil.copytree(installed_cache[0], cache)
    for path in cache.rglob(UNCACHED_KERNEL):  # a feature matcher kernel the cache lacks
        path.unlink()
    log = tmp_path / "office.log"
    scans = simulate_sequence(worlds.office(), sensors.SICK_LMS, worlds.office_path(8), np.random.default_rng(1))
    write_carmen(log, scans)
    plain = run([*CLI, "slam2d", str(log), "--out", str(tmp_path / "plain"), "--json"], cache)
    assert plain.returncode == 0, plain.stderr
    # (the progress bar's console wraps the message at the terminal's width)
    assert "compiling" not in plain.stderr  # the default front end never calls the matcher: nothing to compile
    config = tmp_path / "features.toml"
    config.write_text("[frontend]\nfeature_initial = true\n")
    features = run([*CLI, "slam2d", str(log), "--out", str(tmp_path / "features"), "--config", str(config), "--json"],
                   cache)  # fmt: skip
    assert features.returncode == 0, features.stderr
    assert COMPILING in " ".join(features.stderr.split())
