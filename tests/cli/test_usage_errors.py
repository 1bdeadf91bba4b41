"""Usage errors through the real entry point (a subprocess, not CliRunner): click's short usage message and
exit code 2, never a traceback; ``--version``."""

from __future__ import annotations

import subprocess
import sys

import pytest

from lidarslam.cli.app import package_version


def run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "lidarslam.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout)  # fmt: skip


def test_version() -> None:
    proc = run_cli("--version")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"lidarslam {package_version()}"
    assert proc.stderr == ""


USAGE_ERRORS = {
    "match without LOG": (["match"], "Missing argument"),
    "misspelt option": (["match", "sim:office", "--metod", "icp"], "No such option: --metod"),
    "pair not integers": (["match", "sim:office", "--pair", "a", "b"], "Invalid value for '--pair'"),
    "unknown command": (["mtach"], "No such command 'mtach'"),
    "unknown subcommand": (["eval", "atee"], "No such command 'atee'"),
    "bench match without LOG": (["bench", "match"], "Missing argument"),
    "bench trapezoid bad seed": (["bench", "trapezoid", "--seed", "x"], "Invalid value for '--seed'"),
    "bench match no pairs": (["bench", "match", "sim:office", "--pairs", "0"], "Invalid value for '--pairs'"),
    "slam2d without --out": (["slam2d", "a.clf"], "Missing option '--out'"),
    "map3d without CAPTURE": (["map3d"], "Missing argument"),
    "eval ate with one file": (["eval", "ate", "a.tum"], "Missing argument"),
    "eval rpe bad delta": (["eval", "rpe", "a.tum", "b.tum", "--delta", "one"], "Invalid value for '--delta'"),
    "serve bad port": (["serve", "--port", "http"], "Invalid value for '--port'"),
    "serve port out of range": (["serve", "--port", "99999"], "Invalid value for '--port'"),
    "replay without CAPTURE": (["replay"], "Missing argument"),
    "capture rplidar unknown option": (["capture", "rplidar", "--baud", "9600"], "No such option: --baud"),
}


@pytest.mark.parametrize("case", list(USAGE_ERRORS))
def test_usage_errors_print_usage_and_exit_2(case: str) -> None:
    args, message = USAGE_ERRORS[case]
    proc = run_cli(*args)
    assert "Traceback" not in proc.stderr, proc.stderr
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("Usage: lidarslam"), proc.stderr
    assert message in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) <= 4, proc.stderr
    assert proc.stdout == ""


def test_a_known_error_is_one_line_and_exit_1(tmp_path) -> None:  # type: ignore[no-untyped-def]
    proc = run_cli("slam2d", str(tmp_path / "missing.clf"), "--out", str(tmp_path / "out"))
    assert proc.returncode == 1
    assert proc.stderr == f"error: {tmp_path / 'missing.clf'}: no such file or folder\n"
    proc = run_cli("map3d", str(tmp_path / "missing"), "--out", str(tmp_path / "out"))
    assert proc.returncode == 1
    assert proc.stderr == f"error: {tmp_path / 'missing'}: capture does not exist\n"


def test_help_shows_flags_without_a_type() -> None:
    proc = run_cli("slam2d", "--help")
    assert proc.returncode == 0
    assert "<bool>" not in proc.stdout and "--plot " in proc.stdout


COMMANDS = [[], ["match"], ["slam2d"], ["map3d"], ["serve"], ["worker"], ["replay"], ["bench"], ["bench", "match"],
            ["bench", "trapezoid"], ["eval"], ["eval", "relations"], ["eval", "ate"], ["eval", "rpe"],
            ["eval", "clouds"], ["capture"], ["capture", "rplidar"]]  # fmt: skip
JARGON = ("<bool>", "the seed", "seed's", "the issue", "issue's", "+-")


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: " ".join(c) or "lidarslam")
def test_help_speaks_to_users(command: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    from lidarslam.cli.main import main

    assert main([*command, "--help"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("Usage: lidarslam")
    assert not [word for word in JARGON if word in text], text
    if "Commands:" in text:
        assert "..." not in text.split("Commands:")[1], text  # every command's summary whole
