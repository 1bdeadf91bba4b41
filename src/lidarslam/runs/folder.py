"""Run folders that appear whole or not at all.

A run is written into ``<out>.incomplete`` beside ``<out>`` and moved to ``<out>`` once every file is
there, so a folder named ``<out>`` holding ``metrics.json`` is always one whole run (``"partial": true`` in
it when Ctrl-C cut the run short). A write that fails or is interrupted removes ``<out>.incomplete`` and
leaves ``<out>`` as it was.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import threading
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from lidarslam.errors import WriterError

METRICS = "metrics.json"  # written last: its presence says the folder is complete


def json_safe(value: Any) -> Any:
    """JSON has no NaN: NaN and inf become null, recursively through dicts, lists and tuples."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def write_json(path: Path, value: Any, *, indent: int = 2) -> None:
    """``value`` as strict JSON (NaN and inf as null) with a final newline: metrics.json and its kin."""
    path.write_text(json.dumps(json_safe(value), indent=indent, allow_nan=False) + "\n")


@contextmanager
def ctrl_c_ignored() -> Iterator[None]:
    """Ctrl-C is ignored within the block: the few renames that finish a run are not cut half-way."""
    if threading.current_thread() is not threading.main_thread():  # Python sets handlers in the main thread only
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def staging_path(out: Path) -> Path:
    out = out.absolute()
    return out.with_name(out.name + ".incomplete")


@contextmanager
def staged_run_folder(out: Path, *, outputs: Iterable[str] = ()) -> Iterator[Path]:
    """Yield an empty folder to write the run into; on leaving the block normally it becomes ``out``.

    ``outputs`` names every file this kind of run may write: when ``out`` already holds an earlier run,
    those of its files that this run did not write again are removed, so the folder never mixes two runs.
    Other files in ``out`` are left alone.
    """
    stage = staging_path(out)
    if stage.exists():
        shutil.rmtree(stage)  # left by a run that was killed (SIGKILL, power) while writing
    try:
        stage.mkdir(parents=True)
    except OSError as err:
        raise WriterError(f"{out}: cannot create output folder: {err.strerror}") from err
    try:
        yield stage
        with ctrl_c_ignored():
            _move_into(stage, out.absolute(), set(outputs))
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)


def _move_into(stage: Path, out: Path, outputs: set[str]) -> None:
    try:
        if not out.exists() or (out.is_dir() and not any(out.iterdir())):
            os.replace(stage, out)  # one rename: the folder appears complete
            return
        if not out.is_dir():
            raise WriterError(f"{out}: exists and is not a folder")
        written = {p.name for p in stage.iterdir()}
        (out / METRICS).unlink(missing_ok=True)  # from here until the last replace, out is not a complete run
        for name in outputs - written:
            (out / name).unlink(missing_ok=True)
        for name in sorted(written - {METRICS}):
            os.replace(stage / name, out / name)
        if METRICS in written:
            os.replace(stage / METRICS, out / METRICS)
        stage.rmdir()
    except OSError as err:
        raise WriterError(f"{out}: cannot move the run into place: {err.strerror}") from err
