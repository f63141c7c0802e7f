"""Sweeps and the time simulation of a population on a Dask distributed cluster (a
LocalCluster here) give what the local run gives; bad executor addresses are bad input."""

from __future__ import annotations

import time

import pytest

from dualservo.cli import main
from dualservo.executor import ExecutorError, executor, parse_executor
from dualservo.validation.engine import simulate
from dualservo.validation.metrics import case_metrics
from dualservo.validation.stability import stability_sweep
from dualservo.validation.study import SHARD_CASES, simulate_in_shards
from tests.population_cases import (
    PERIOD,
    STROKE_LIMIT_TRACK,
    assert_same_bits,
    built_seed_drive,
    population,
    short_disturbances,
)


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


def test_population_on_a_local_cluster_matches_the_local_run():
    """1000 random plant cases of the seed drive (tests/population_cases.py), three
    revolutions: one local compiled call, and four shards on two Dask worker processes
    through the executor; the same accumulators and metrics for every case, bit for bit."""
    distributed = pytest.importorskip("distributed")
    built = built_seed_drive()
    d = built.candidates["dual_stage_rdob"]
    cases = population(built, 1000)
    dist = short_disturbances(built.dt)
    t = time.perf_counter()
    local = simulate(d, cases, dist, period=PERIOD, stroke_limit_track=STROKE_LIMIT_TRACK, record=1, chunks=2)
    t_local = time.perf_counter() - t
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        host, port = cl.scheduler_address.removeprefix("tcp://").rsplit(":", 1)
        with executor(f"dask://{host}:{port}") as threads:
            assert threads == 2
            t = time.perf_counter()
            remote = simulate_in_shards(d, cases, dist, period=PERIOD, stroke_limit_track=STROKE_LIMIT_TRACK,
                                        record=1, jobs=threads)
            t_remote = time.perf_counter() - t
    print(f"1000 cases x {dist.n} samples: local {t_local:.1f} s, {-(-1000 // SHARD_CASES)} shards on 2 workers "
          f"{t_remote:.1f} s")
    assert_same_bits(remote, local, "on the cluster")
    ok = ~local.diverged
    assert 0 < ok.sum() < len(cases), "the population should hold diverging cases and others"
    got, want = case_metrics(remote), case_metrics(local)
    for c, g, w, k in zip(cases, got, want, ok):
        if k:
            assert g == w, f"case {c.label}: {g} on the cluster, {w} locally"
    assert remote.recorded["pes"].tobytes() == local.recorded["pes"].tobytes()


def test_unreachable_or_malformed_executor_is_bad_input(tmp_path, capsys):
    rc = main(["run", "problems/seed_reproduction.toml", "--out", str(tmp_path), "--quiet", "--executor", "dask://nohost"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --executor:")
    assert not any(tmp_path.iterdir())
