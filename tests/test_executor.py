"""Sweeps on a Dask distributed cluster (a LocalCluster here) give what the local
joblib executor gives; bad executor addresses are bad input."""

from __future__ import annotations

import pytest
from dualservo.validation.stability import stability_sweep

from dualservo.cli import main
from dualservo.executor import ExecutorError, executor, parse_executor


def test_parse_executor():
    assert parse_executor("local") is None
    assert parse_executor("dask://127.0.0.1:8786") == "tcp://127.0.0.1:8786"
    assert parse_executor("dask://sched-1.lab:9000") == "tcp://sched-1.lab:9000"
    for bad in ("dask://host", "dask://host:0", "dask://host:70000", "ray://host:1", "", "dask:// :1"):
        with pytest.raises(ExecutorError):
            parse_executor(bad)


def test_stability_sweep_on_a_local_cluster_matches_joblib(built):
    distributed = pytest.importorskip("distributed")
    d = built.candidates["dual_stage_rdob"]
    cases = built.cases[:1] * 4  # the nominal case four times: small but a real sweep
    local = stability_sweep(d, cases, built.dt, jobs=2)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        host, port = cl.scheduler_address.removeprefix("tcp://").rsplit(":", 1)
        with executor(f"dask://{host}:{port}") as threads:
            assert threads == 2
            remote = stability_sweep(d, cases, built.dt, jobs=threads)
    assert [r.spectral_radius for r in remote] == pytest.approx([r.spectral_radius for r in local], rel=1e-12)
    assert [r.label for r in remote] == [c.label for c in cases]


def test_unreachable_or_malformed_executor_is_bad_input(tmp_path, capsys):
    rc = main(["run", "problems/seed_reproduction.toml", "--out", str(tmp_path), "--quiet", "--executor", "dask://nohost"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --executor:")
    assert not any(tmp_path.iterdir())
