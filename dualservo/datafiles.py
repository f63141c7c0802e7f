"""Data files a problem names: an RRO sequence (one revolution) and the named arrays of
a controller or a plant (``.json``, ``.npz``, ``.mat``). Readers only: every failure is a
``ValueError`` whose message names the file, for the caller to key."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import scipy.io

__all__ = ["MAX_FILE_BYTES", "read_arrays", "read_sequence"]

MAX_FILE_BYTES = 10_000_000
"""Largest data file read [bytes]."""


def _checked_path(path: Path) -> Path:
    try:
        size = path.stat().st_size
        if not path.is_file():
            raise ValueError(f"{path} is not a file")
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror or exc}") from None
    if size > MAX_FILE_BYTES:
        raise ValueError(f"{path} has {size} bytes, more than {MAX_FILE_BYTES}")
    return path


def read_sequence(path: str | Path) -> np.ndarray:
    """One revolution of RRO from a file: ``.txt`` (or ``.csv``: values separated by
    newlines, commas or blanks, ``#`` starting a comment), ``.npy`` (one array) or
    ``.mat`` (one numeric variable), as a ``(n,)`` float array in the file's unit.

    Raises
    ------
    ValueError
        The file is missing, unreadable, too large, of another format, or holds no
        finite one-dimensional sequence; the message says which.
    """
    path = _checked_path(Path(path))
    suffix = path.suffix.lower()
    try:
        if suffix in (".txt", ".csv"):
            values = _text_values(path.read_bytes().decode("utf-8"), path)
        elif suffix == ".npy":
            values = np.load(path, allow_pickle=False)
        elif suffix == ".mat":
            values = _mat_values(path)
        else:
            raise ValueError(f"{path}: unknown format {suffix or '(no suffix)'!r}; use .txt (one value a line), "
                             ".npy or .mat")
    except (OSError, UnicodeDecodeError, EOFError, scipy.io.matlab.MatReadError) as exc:
        raise ValueError(f"cannot read {path}: {exc}") from None
    except ValueError as exc:
        raise ValueError(str(exc) if str(path) in str(exc) else f"cannot read {path}: {exc}") from None
    array = np.asarray(values)
    if array.dtype.kind not in "iuf":
        raise ValueError(f"{path} holds {array.dtype} values, not real numbers")
    array = np.squeeze(array.astype(float))
    if array.ndim != 1 or array.size < 1:
        raise ValueError(f"{path} holds an array of shape {np.shape(values)}, not one sequence")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{path} holds a value that is not finite (sample {int(np.argmin(np.isfinite(array)))})")
    return array


def _text_values(text: str, path: Path) -> list[float]:
    values = []
    for number, line in enumerate(text.splitlines(), start=1):
        for token in line.split("#", 1)[0].replace(",", " ").split():
            try:
                values.append(float(token))
            except ValueError:
                raise ValueError(f"{path}, line {number}: {token!r} is not a number") from None
    return values


def _mat_values(path: Path) -> np.ndarray:
    data = {k: v for k, v in scipy.io.loadmat(path).items() if not k.startswith("__")}
    arrays = {k: v for k, v in data.items() if isinstance(v, np.ndarray) and v.dtype.kind in "iuf"}
    if len(arrays) != 1:
        raise ValueError(f"{path} holds {len(arrays)} numeric arrays ({', '.join(sorted(arrays)) or 'none'}); "
                         "keep the sequence alone in it")
    return next(iter(arrays.values()))


def read_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """The named numeric arrays of a ``.json`` (an object of numbers and nested lists),
    ``.npz`` or ``.mat`` file, as float arrays by name.

    Raises
    ------
    ValueError
        The file is missing, unreadable, too large, of another format, or holds no named
        numeric array; the message says which.
    """
    path = _checked_path(Path(path))
    suffix = path.suffix.lower()
    try:
        if suffix == ".json":
            raw = json.loads(path.read_bytes().decode("utf-8"))
            if not isinstance(raw, dict):
                raise ValueError(f"{path}: a JSON object of named arrays is expected, got {type(raw).__name__}")
            items = raw.items()
        elif suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                items = [(k, z[k]) for k in z.files]
        elif suffix == ".mat":
            items = [(k, v) for k, v in scipy.io.loadmat(path).items() if not k.startswith("__")]
        else:
            raise ValueError(f"{path}: unknown format {suffix or '(no suffix)'!r}; use .json, .npz or .mat")
    except (OSError, UnicodeDecodeError, EOFError, json.JSONDecodeError, scipy.io.matlab.MatReadError) as exc:
        raise ValueError(f"cannot read {path}: {exc}") from None
    out: dict[str, np.ndarray] = {}
    for name, value in items:
        if isinstance(value, (str, dict)) or value is None:
            continue
        try:
            array = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            continue  # text, structs, ragged lists: not an array of this file's
        out[name] = array
    if not out:
        raise ValueError(f"{path} holds no named numeric array")
    return out
