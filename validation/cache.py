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
A process about to compute a result first claims it (:meth:`RunCache.claim`: a file
created exclusively, holding its pid); another process that wants it meanwhile waits
for it (:meth:`RunCache.wait`) instead of computing it a second time, unless the
claimer ends without it. Problems that start together (a fresh run's seed_cases and
seed_cases_rro, the redesign problems' common baseline) then compute their shared parts
once.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import os
import pickle
import tempfile
import time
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
        (None: this process only). A key is computed by the process that claims it
        first; should two write it all the same, both write the same value, and either
        file stands.
    """

    POLL_S = 0.05  # how often a waiting process looks for a claimed result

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

    def claim(self, key: Hashable) -> bool:
        """Whether this process is to compute ``key``: False when another live process
        of the run claimed it first (then :meth:`wait` for it), else True, the claim now
        this process's. Always True without a folder or for a key that is not shared."""
        path = self._path(key)
        if path is None:
            return True
        claim = path.with_suffix(".claim")
        try:
            fd = os.open(claim, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            pid = _claimer(claim)
            return pid == os.getpid() or not _alive(pid)
        with os.fdopen(fd, "w") as fh:
            fh.write(str(os.getpid()))
        return True

    def release(self, key: Hashable) -> None:
        """Give up this process's claim on ``key`` without a value (its computation
        failed): a process waiting for it then computes it itself."""
        path = self._path(key)
        if path is not None and _claimer(path.with_suffix(".claim")) == os.getpid():
            path.with_suffix(".claim").unlink(missing_ok=True)

    def wait(self, key: Hashable) -> Any | None:
        """The value of ``key`` once the process that claimed it has put it; None when
        that process ended, or gave up its claim, without putting it."""
        path = self._path(key)
        while True:
            value = self.get(key)
            if value is not None or path is None:
                return value
            claim = path.with_suffix(".claim")
            if not _alive(_claimer(claim)):
                return self.get(key)  # put just before its claimer ended, or never
            time.sleep(self.POLL_S)

    def get_or_compute(self, key: Hashable, compute: Callable[[], Any]) -> Any:
        """The stored value for ``key``; else, while another process of the run computes
        it, that value once put; else ``compute()`` stored under it."""
        value = self.get(key)
        if value is not None:
            return value
        if not self.claim(key):
            value = self.wait(key)
            if value is not None:
                return value
        try:
            value = compute()
        except BaseException:
            self.release(key)
            raise
        self.put(key, value)
        return value


_PROC = Path("/proc")  # Linux's process table (used where /proc/self/stat exists)
CLAIM_WRITE_S = 10.0  # a claim file still empty this long after it was made is abandoned


def _claimer(claim: Path) -> int | None:
    """The pid a claim file holds: None while it is being written, 0 when there is no
    claim (or an abandoned one)."""
    try:
        text = claim.read_text()
        if not text.strip() and time.time() - claim.stat().st_mtime > CLAIM_WRITE_S:
            return 0
    except FileNotFoundError:
        return 0
    return int(text) if text.strip() else None


def _alive(pid: int | None) -> bool:
    """Whether the claimer ``pid`` still runs (None: a claim being written). An ended
    process its parent has not yet reaped (a zombie) has ended."""
    if pid is None:
        return True
    if pid <= 0:
        return False
    if (_PROC / "self" / "stat").is_file():
        try:
            return (_PROC / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
        except FileNotFoundError:
            return False
        except (OSError, IndexError):
            pass
    try:  # no /proc (or it did not answer): ask the system
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
