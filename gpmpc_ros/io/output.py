"""Writing results: output paths checked before the work starts, and strict JSON."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np


def output_directory(path: str | Path) -> Path:
    """`path` as a directory to write into, created now: an unusable path fails before the work, not after.

    Raises:
        ValueError: the path (or a parent) is a file, or it cannot be created or written; the message
            names the path.
    """
    path = Path(path)
    for parent in (path, *path.parents):
        if parent.exists() and not parent.is_dir():
            raise ValueError(f'{path}: {parent} exists and is not a directory')
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f'{path}: cannot create the directory: {exc.strerror or exc}') from exc
    if not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(f'{path}: the directory is not writable')
    return path


def output_file(path: str | Path) -> Path:
    """`path` as a file to write, its directory created now (see `output_directory`).

    Raises:
        ValueError: the path is a directory, or its directory is unusable; the message names it.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f'{path}: is a directory, expected a file name')
    output_directory(path.parent)
    return path


def _plain(value: Any) -> Any:
    """`value` with numpy types as Python ones and non-finite floats as None."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def json_text(value: Any, *, indent: int | None = 2) -> str:
    """Strict JSON (RFC 8259) of `value`: NaN and infinities, which JSON has no literal for, become null.

    Python's `json` writes them as bare `NaN` / `Infinity`, which strict parsers (jq, JavaScript,
    serde) reject.
    """
    return json.dumps(_plain(value), indent=indent, allow_nan=False)


def write_json(path: str | Path, value: Any) -> Path:
    """Write `json_text(value)` and a final newline to `path`; returns the path."""
    path = Path(path)
    path.write_text(json_text(value) + '\n')
    return path
