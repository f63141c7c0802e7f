"""Results already computed in one run, shared between its problems.

Problems that share candidates and plant sets (the two seed_cases problems differ only
in their disturbances) then pay once for what does not depend on the disturbances: the
closed-loop eigenvalues, the margins and worst margins over the plant set, the cases'
H2 limits, the coefficient-quantisation analysis; and problems that also share the
disturbance realisation (the redesign problems' baseline) for the whole evaluation,
simulation included.

When a run's problems go to several processes (``dualservo run`` with ``--jobs`` above
one and more than one problem), the processes share one :class:`RunCache` through a
folder: each result is a pickle named by a digest of its key (:func:`key_digest`), written
under a temporary name and renamed into place, so a reader finds a whole file or none.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import os
import pickle
import tempfile
from collections.abc import Callable, Hashable
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["RunCache", "key_digest"]


def key_digest(key: Hashable) -> str | None:
    """A digest of what ``key`` holds: tuples, lists, dicts, numbers, strings, numpy
    arrays, dataclasses (the plants, field by field) and state-space models (their
    matrices and sample time), each with its type; None for a key holding anything else
    (then it is not shared)."""
    h = hashlib.sha256()

    def feed(x: Any) -> bool:
        h.update(type(x).__qualname__.encode() + b"\0")
        if x is None or isinstance(x, (bool, int, float, complex, str)):
            h.update(repr(x).encode())
        elif isinstance(x, np.ndarray):
            h.update(f"{x.dtype.str}{x.shape}".encode())
            h.update(np.ascontiguousarray(x).tobytes())
        elif isinstance(x, (np.floating, np.integer)):
            h.update(repr(x.item()).encode())
        elif isinstance(x, (tuple, list)):
            h.update(str(len(x)).encode())
            return all(feed(v) for v in x)
        elif isinstance(x, dict):
            h.update(str(len(x)).encode())
            return all(feed(k) and feed(v) for k, v in sorted(x.items(), key=lambda kv: repr(kv[0])))
        elif dataclasses.is_dataclass(x) and not isinstance(x, type):
            return all(feed(f.name) and feed(getattr(x, f.name)) for f in dataclasses.fields(x))
        elif all(hasattr(x, a) for a in ("A", "B", "C", "D", "dt")):  # control.StateSpace
            return all(feed(np.asarray(getattr(x, a), float)) for a in ("A", "B", "C", "D")) and feed(x.dt)
        else:
            return False
        h.update(b"\1")
        return True

    return h.hexdigest() if feed(key) else None


class RunCache:
    """A dictionary of results by a key that names everything each result depends on.

    Values are copied in and out, so a caller that edits what it got back cannot change
    what the next problem gets.

    Parameters
    ----------
    folder : path or None
        A folder the results are also kept in, for other processes of the same run
        (None: this process only). Two processes may compute the same key at once; both
        then write the same value, and either file stands.
    """

    def __init__(self, folder: str | os.PathLike | None = None) -> None:
        self._store: dict[Hashable, Any] = {}
        self._folder = None if folder is None else Path(folder)
        self.hits = 0

    def _path(self, key: Hashable) -> Path | None:
        if self._folder is None:
            return None
        digest = key_digest(key)
        return None if digest is None else self._folder / f"{digest}.pkl"

    def get(self, key: Hashable) -> Any | None:
        if key in self._store:
            self.hits += 1
            return copy.deepcopy(self._store[key])
        path = self._path(key)
        if path is None or not path.is_file():
            return None
        with open(path, "rb") as fh:
            value = pickle.load(fh)
        self._store[key] = value
        self.hits += 1
        return copy.deepcopy(value)

    def put(self, key: Hashable, value: Any) -> None:
        self._store[key] = copy.deepcopy(value)
        path = self._path(key)
        if path is None:
            return
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".part-")
        try:
            with os.fdopen(fd, "wb") as fh:
                pickle.dump(value, fh, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def get_or_compute(self, key: Hashable, compute: Callable[[], Any]) -> Any:
        """The stored value for ``key``, or ``compute()`` stored under it."""
        value = self.get(key)
        if value is None:
            value = compute()
            self.put(key, value)
        return value
