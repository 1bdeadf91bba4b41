"""Configs are nested frozen dataclasses; this reads them from JSON or TOML and applies overrides.

Shared by every stage's config (2D SLAM, the 3D mapper) so that a file means the same everywhere:
missing fields keep their defaults, unknown ones are errors that name the field.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import fields, is_dataclass, replace
from pathlib import Path
from typing import Any, TypeVar

from lidarslam.errors import ConfigError

T = TypeVar("T")


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The mapping in a JSON (``.json``) or TOML (``.toml``) file."""
    p = Path(path)
    is_toml = p.suffix.lower() == ".toml"
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{p}: cannot read config: {err}") from err
    try:
        data = tomllib.loads(text) if is_toml else json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as err:
        raise ConfigError(f"{p}: not valid {'TOML' if is_toml else 'JSON'}: {err}") from err
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: the config must be a table/object of sections")
    return data


def override(default: T, data: dict[str, Any], where: str) -> T:
    """``default`` (a dataclass instance) with the sections and fields in ``data`` replaced."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a section (table), got {type(data).__name__}")
    known = {f.name for f in fields(default)}  # type: ignore[arg-type]
    changes: dict[str, Any] = {}
    for key, value in data.items():
        if key not in known:
            raise ConfigError(f"{where}: unknown field {key!r} (known: {', '.join(sorted(known))})")
        current = getattr(default, key)
        if is_dataclass(current):
            changes[key] = override(current, value, f"{where}.{key}")
        else:
            changes[key] = _coerce(current, value, f"{where}.{key}")
    try:
        return replace(default, **changes)  # type: ignore[type-var]
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where}: {err}") from err


def _coerce(current: Any, value: Any, where: str) -> Any:
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if isinstance(current, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if isinstance(current, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if isinstance(current, tuple) and isinstance(value, list):
        return tuple(value)
    return value
