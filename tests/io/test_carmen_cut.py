"""A CARMEN log whose last line is cut mid-record (a logger stopped while writing, gzip intact): read
without that record and a ReaderWarning naming the file and the line; other malformed lines stay errors."""

from __future__ import annotations

import gzip
import warnings
from pathlib import Path

import numpy as np
import pytest

from lidarslam.errors import ReaderError
from lidarslam.io import ReaderWarning
from lidarslam.io.carmen import read_carmen, write_carmen
from lidarslam.io.registry import read_scans
from lidarslam.sim import sensors, simulate_sequence, worlds


def _log_lines(tmp_path: Path, sensor: sensors.SensorModel, n: int = 6) -> list[str]:
    scans = simulate_sequence(worlds.office(), sensor, worlds.office_path(n), np.random.default_rng(5))
    path = tmp_path / "whole.clf"
    write_carmen(path, scans)
    return path.read_text().splitlines(keepends=True)


def _write_gz(path: Path, text: str) -> Path:
    with gzip.open(path, "wt", encoding="ascii") as fh:
        fh.write(text)
    return path


def _read_quietly(path: Path) -> list:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a warning would fail the read
        return read_scans(path)


@pytest.mark.parametrize("keep", [0.02, 0.5, 0.97])
@pytest.mark.parametrize("sensor", [sensors.SICK_LMS, sensors.HOKUYO_URG], ids=["FLASER", "ROBOTLASER1"])
def test_cut_last_line_warns_and_is_left_out(tmp_path: Path, sensor: sensors.SensorModel, keep: float) -> None:
    lines = _log_lines(tmp_path, sensor)
    whole = _read_quietly(tmp_path / "whole.clf")
    last = lines[-1].rstrip("\n")
    cut = _write_gz(tmp_path / "cut.log.gz", "".join(lines[:-1]) + last[: int(len(last) * keep)])
    with pytest.warns(ReaderWarning, match=rf"cut\.log\.gz: line {len(lines)}: the last line is cut mid-record"):
        scans = read_scans(cut)
    assert len(scans) == len(whole) - 1
    assert [s.stamp for s in scans] == [s.stamp for s in whole[:-1]]


def test_cut_odom_and_cut_message_name(tmp_path: Path) -> None:
    body = "".join(_log_lines(tmp_path, sensors.SICK_LMS, 3))
    odom = "ODOM 1.0 2.0 0.1 0.0 0.0 0.0 12.5 host 12.5"
    for tail, what in ((odom[:20], r"ODOM with 5 of its 10 fields"), ("FLAS", r"'FLAS', the start of a message")):
        path = tmp_path / "cut.clf"
        path.write_text(body + tail)
        with pytest.warns(ReaderWarning, match=rf"cut\.clf: line \d+: the last line is cut mid-record \({what}"):
            assert len(read_carmen(path)) == 3


def test_whole_last_line_without_newline_reads_silently(tmp_path: Path) -> None:
    lines = _log_lines(tmp_path, sensors.SICK_LMS)
    path = _write_gz(tmp_path / "no-newline.log.gz", "".join(lines).rstrip("\n"))
    assert len(_read_quietly(path)) == 6


def test_short_line_with_its_newline_is_still_an_error(tmp_path: Path) -> None:
    lines = _log_lines(tmp_path, sensors.SICK_LMS)
    last = lines[-1]
    path = _write_gz(tmp_path / "short.log.gz", "".join(lines[:-1]) + last[: len(last) // 2] + "\n")
    with pytest.raises(ReaderError, match=rf"short\.log\.gz: line {len(lines)}: FLASER with 361 beams needs"):
        read_scans(path)
    middle = tmp_path / "middle.clf"  # a cut line followed by more lines is malformed, not cut
    middle.write_text("".join(lines[:2]) + lines[2][:100] + "\n" + "".join(lines[3:]))
    with pytest.raises(ReaderError, match=r"middle\.clf: line 3: FLASER"):
        read_carmen(middle)
