"""Where the parallel sweeps run: joblib's local processes by default, or a Dask
distributed cluster (``--executor dask://HOST:PORT``, the optional ``dask`` extra).

Everything that grows with the plant set goes through ``joblib.Parallel``, and under
a Dask executor joblib's ``dask`` backend ships each task to the cluster's workers:

- the closed-loop eigenvalues, one task per plant case
  (:func:`validation.stability.stability_sweep`);
- the time simulation, one task per shard of cases
  (:func:`validation.study.simulate_in_shards`; a set of at most
  ``validation.study.SHARD_CASES`` cases stays one local compiled call); the
  disturbance arrays are arguments of their own, which the backend scatters to the
  workers once per call;
- the further disturbance seeds, one task per seed (:func:`validation.study.seed_sweep`).

A case's simulation does not depend on the cases that share its shard, so a run on a
cluster gives the local run's metrics bit for bit (on workers of the host's
instruction set: numba compiles for the CPU it runs on).
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterator

__all__ = ["ExecutorError", "executor", "parse_executor"]


class ExecutorError(ValueError):
    """A bad or unreachable executor address."""


def parse_executor(text: str) -> str | None:
    """``"local"`` gives None; ``"dask://HOST:PORT"`` the scheduler's ``tcp://`` address."""
    if text == "local":
        return None
    m = re.fullmatch(r"dask://([A-Za-z0-9_.\-]+|\[[0-9a-fA-F:]+\]):(\d{1,5})", text)
    if not m or not 0 < int(m.group(2)) < 65536:
        raise ExecutorError(f"expected 'local' or 'dask://HOST:PORT', got {text!r}")
    return f"tcp://{m.group(1)}:{m.group(2)}"


@contextlib.contextmanager
def executor(text: str, *, timeout_s: float = 10.0) -> Iterator[int | None]:
    """Run the body's joblib sweeps on the given executor; yields the cluster's number
    of worker threads (None when local)."""
    address = parse_executor(text)
    if address is None:
        yield None
        return
    try:
        import joblib
        from distributed import Client
    except ImportError as exc:
        raise ExecutorError(f"a Dask executor needs the 'dask' extra (pip install 'dualservo[dask]'): {exc}") from None
    try:
        client = Client(address, timeout=timeout_s)
    except OSError as exc:
        raise ExecutorError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
    try:
        threads = sum(client.nthreads().values())
        with joblib.parallel_config(backend="dask"):
            yield threads
    finally:
        client.close()
