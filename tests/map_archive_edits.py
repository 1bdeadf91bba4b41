"""Edits of a saved map archive (map2d.npz, map3d.npz: ``lidarslam.io.map_archive``) for the maps' bad-file
tests: an array rewritten, dropped or replaced, the JSON header changed, the file's bytes damaged."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

Change = Callable[[dict[str, Any]], None]


def rewritten(saved: Path, target: Path, name: str, change: Change) -> Path:
    """A folder ``target`` holding the archive ``name`` of the folder ``saved`` with its arrays ``change``d."""
    with np.load(saved / name, allow_pickle=False) as npz:
        arrays = {key: npz[key] for key in npz.files}
    change(arrays)
    target.mkdir()
    with (target / name).open("wb") as f:
        np.savez(f, **arrays)
    return target


def header(**changes: Any) -> Change:
    def change(arrays: dict[str, Any]) -> None:
        fields = json.loads(str(arrays["header"]))
        fields.update(changes)
        arrays["header"] = np.array(json.dumps(fields))

    return change


def set_array(name: str, value: Any) -> Change:
    """Array ``name`` replaced by ``value``, or by ``value(array)`` when it is callable."""

    def change(arrays: dict[str, Any]) -> None:
        arrays[name] = value(arrays[name]) if callable(value) else value

    return change


def drop(name: str) -> Change:
    def change(arrays: dict[str, Any]) -> None:
        del arrays[name]

    return change


def foreign(arrays: dict[str, Any]) -> None:
    """Someone else's archive: none of the map's arrays."""
    arrays.clear()
    arrays["x"] = np.zeros(3)


def non_finite(a: np.ndarray) -> np.ndarray:
    a = a.copy()
    a[0, 0] = np.nan
    return a


def flipped(data: bytes) -> bytes:
    """64 bytes in the middle of the file inverted."""
    middle = bytearray(data)
    for k in range(len(data) // 2, len(data) // 2 + 64):
        middle[k] ^= 0xFF
    return bytes(middle)


def damages(text_file: bytes) -> dict[str, tuple[Callable[[bytes], bytes], str]]:
    """Damaged files, each with the message it must give; ``text_file`` is a text file of the field put there."""
    return {
        "truncated": (lambda data: data[: len(data) // 2], "truncated or corrupt"),
        "bytes flipped": (flipped, "truncated or corrupt"),
        "empty": (lambda data: b"", "empty file"),
        "a text file": (lambda data: text_file, "not a numpy .npz archive"),
    }


def damaged(saved: Path, target: Path, name: str, damage: Callable[[bytes], bytes]) -> Path:
    """A folder ``target`` holding the archive ``name`` of the folder ``saved``, its bytes ``damage``d."""
    target.mkdir()
    (target / name).write_bytes(damage((saved / name).read_bytes()))
    return target
