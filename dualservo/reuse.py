"""Incremental runs: a problem whose inputs have not changed since its outputs were
written is not recomputed.

The key is a digest of everything a run reads: the problem as loaded (with what it
extends, file names made absolute), the bytes of every file it names (RRO sequences,
plant and controller files, and the NSS disturbances a problem without its own takes),
the source of the installed packages (``dualservo``, ``dualservo.design``,
``dualservo.validation``), the versions of the libraries whose numerics set the results,
and the run options that change outputs. A run writes the key into a ``.run.json``
beside the outputs, in the same set; a later run with the same key and every output in
place reuses them (``dualservo run --force`` recomputes).
"""

from __future__ import annotations

import hashlib
import json
from functools import lru_cache
from importlib import metadata
from pathlib import Path

__all__ = ["MARKER", "OUTPUTS", "inputs_digest", "marker_bytes", "reusable"]

MARKER = ".run.json"
"""The file of a problem's output set that holds its inputs' digest, status and summary."""

OUTPUTS = ("report.html", "closed_loops.npz", "filters.json", "filters.mat", "filters.h", "result.json")
"""The files a run writes for each problem (besides :data:`MARKER`)."""

LIBRARIES = ("numpy", "scipy", "control", "slycot", "casadi", "cvxpy", "clarabel", "numba", "plotly", "pydantic")
"""Libraries whose version is part of the key: their numerics or output format set results."""


@lru_cache(maxsize=1)
def _code_digest() -> str:
    """The source of the installed packages and the libraries' versions."""
    import dualservo
    import dualservo.design
    import dualservo.validation

    h = hashlib.sha256()
    for package in (dualservo, dualservo.design, dualservo.validation):
        root = Path(package.__file__).parent
        for path in sorted(root.glob("*.py")):
            h.update(path.name.encode())
            h.update(path.read_bytes())
    for name in LIBRARIES:
        try:
            h.update(f"{name}={metadata.version(name)}".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{name}=absent".encode())
    return h.hexdigest()


def _named_files(data: object) -> list[str]:
    """Every ``file`` / ``sequence_file`` string in the loaded problem."""
    found: list[str] = []
    if isinstance(data, dict):
        for key, value in data.items():
            if key in ("file", "sequence_file") and isinstance(value, str):
                found.append(value)
            else:
                found += _named_files(value)
    elif isinstance(data, list):
        for value in data:
            found += _named_files(value)
    return found


def inputs_digest(data: dict, *, options: dict, default_files: tuple[Path, ...] = ()) -> str | None:
    """The key of a run of the loaded problem ``data`` with ``options``; None when a file
    it names cannot be read (the run then reports it as bad input)."""
    h = hashlib.sha256()
    h.update(json.dumps(data, sort_keys=True, default=str).encode())
    h.update(json.dumps(options, sort_keys=True).encode())
    for name in [*_named_files(data), *map(str, default_files)]:
        try:
            h.update(name.encode())
            h.update(Path(name).read_bytes())
        except OSError:
            return None
    h.update(_code_digest().encode())
    return h.hexdigest()


def marker_bytes(digest: str | None, status: int, summary: list[dict]) -> bytes:
    """The :data:`MARKER` of an output set."""
    return json.dumps({"inputs_digest": digest, "status": status, "summary": summary}, indent=1).encode()


def reusable(directory: Path, digest: str | None) -> dict | None:
    """The marker of the outputs in ``directory`` when they can be reused for a run with
    ``digest``: the same key and every output present; else None."""
    if digest is None or not all((directory / name).is_file() for name in OUTPUTS):
        return None
    try:
        marker = json.loads((directory / MARKER).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(marker, dict) or marker.get("inputs_digest") != digest:
        return None
    return marker
