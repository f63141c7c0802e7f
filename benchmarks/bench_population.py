"""Throughput of the time simulation of a 1000-case random plant population: one local
compiled call, shards in local joblib processes, and shards on a Dask LocalCluster of
two worker processes; and whether the three give the same metrics (they must, bit for
bit).

The population: the seed drive of problems/seed_cases.toml with its dual_stage_rdob
candidate, every mode of both actuators drawn with 3 % frequency, 20 % damping and
10 % gain (one sigma), and a common loop gain of 5 %; the problem's disturbances and
PZT stroke limit. Cases that diverge are simulated too (evaluate_candidate would have
left the unstable ones out by their eigenvalues first) and counted.

Run: python benchmarks/bench_population.py [--revolutions R]   (needs the dask extra).
One run of each, printed; nothing asserted about time.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace
from pathlib import Path

import cloudpickle
import distributed
import numpy as np
from joblib import Parallel, delayed

from dualservo.build import build
from dualservo.design.plantsets import RandomSpread, random_population
from dualservo.executor import executor
from dualservo.problem import load_problem
from dualservo.validation.disturbances import Disturbances, generate
from dualservo.validation.engine import SimulationResult, simulate
from dualservo.validation.metrics import case_metrics
from dualservo.validation.study import SHARD_CASES, disturbance_model, simulate_in_shards

ROOT = Path(__file__).resolve().parents[1]
CASES = 1000
SPREAD = RandomSpread(freq_pct=3.0, damping_pct=20.0, gain_pct=10.0)
LOOP_GAIN_PCT = 5.0
SEED = 7
FULL_REVOLUTIONS = 1000  # the benchmark protocol's
SEQUENCES = ("force_A", "output_track", "noise_track", "flutter_track", "rro_track")  # Disturbances' arrays


def _first(dist: Disturbances, n: int) -> Disturbances:
    """The first ``n`` samples of a realisation."""
    return replace(dist, **{k: getattr(dist, k)[:n] for k in SEQUENCES})


def _received(*parts: object) -> int:
    """A task that only receives its arguments (what shipping them costs)."""
    return len(parts)


def _same(a: SimulationResult, b: SimulationResult) -> bool:
    """Accumulators equal to the last bit (NaN where a case diverged to NaN)."""
    return a.labels == b.labels and all(
        np.array_equal(getattr(a, k), getattr(b, k), equal_nan=True) for k in ("sector_sum", "sector_sq", "stats"))


def _row(name: str, sim: SimulationResult, samples: int, seconds: float, reference: SimulationResult | None) -> str:
    if reference is None:
        same = "(reference)"
    else:
        ok = ~reference.diverged
        with np.errstate(over="ignore", invalid="ignore"):  # the diverged cases' sums overflow; left out
            metrics_equal = [m for m, k in zip(case_metrics(sim), ok) if k] == [
                m for m, k in zip(case_metrics(reference), ok) if k]
        same = "identical" if _same(sim, reference) and metrics_equal else "DIFFERENT"
    return f"{name:<40} {samples / 1e6:>9.1f} {seconds:>8.1f} {samples / seconds / 1e6:>10.2f}   {same}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--revolutions", type=int, default=100,
                        help="revolutions simulated (the benchmark's 1000 take about 10x as long)")
    args = parser.parse_args()

    problem = load_problem(ROOT / "problems" / "seed_cases.toml")
    b = build(problem)
    spec = problem.validation
    period = problem.timing.sectors
    d = b.candidates["dual_stage_rdob"]
    cases = random_population(b.vcm_plant, b.pzt_plant, count=CASES, seed=SEED, vcm_spread=SPREAD,
                              pzt_spread=SPREAD, loop_gain_pct=LOOP_GAIN_PCT)
    # The benchmark's whole realisation (shipping is measured on it), and its first
    # revolutions simulated: the same draws, a source's sequence does not depend on its length.
    full = generate(disturbance_model(spec), b.dt, FULL_REVOLUTIONS * period, period=period)
    dist = _first(full, args.revolutions * period)
    kw = dict(period=period, stroke_limit_track=spec.stroke_limit_track, saturate=spec.saturate, record=1)
    jobs = os.cpu_count() or 1
    shards = -(-CASES // SHARD_CASES)
    samples = CASES * dist.n
    print(f"population: {CASES} cases of the seed drive (frequency {SPREAD.freq_pct} %, damping "
          f"{SPREAD.damping_pct} %, gain {SPREAD.gain_pct} %, loop gain {LOOP_GAIN_PCT} %, seed {SEED}), "
          f"candidate dual_stage_rdob")
    print(f"disturbances: {args.revolutions} revolutions x {period} sectors = {dist.n} samples a case "
          f"(the protocol's {FULL_REVOLUTIONS}; first 10 ms discarded), {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.1f} at the start")

    short = _first(dist, 4 * period)
    simulate(d, cases[:2], short, **kw)  # compile, or load the compiled kernel

    t = time.perf_counter()
    one = simulate(d, cases, dist, chunks=2, **kw)
    t_one = time.perf_counter() - t
    rows = [_row("local, one call (2 threads)", one, samples, t_one, None)]

    simulate_in_shards(d, cases[:8], short, shard_cases=4, jobs=jobs, **kw)  # start the processes
    t = time.perf_counter()
    local = simulate_in_shards(d, cases, dist, jobs=jobs, **kw)
    rows.append(_row(f"local, {shards} shards, {jobs} processes", local, samples, time.perf_counter() - t, one))

    arrays = tuple(getattr(full, k) for k in SEQUENCES)
    t = time.perf_counter()
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        t_start = time.perf_counter() - t
        host, port = cl.scheduler_address.removeprefix("tcp://").rsplit(":", 1)
        with executor(f"dask://{host}:{port}") as threads:
            assert threads is not None
            simulate_in_shards(d, cases[:8], short, shard_cases=4, jobs=threads, **kw)  # import, load the kernel
            t = time.perf_counter()
            remote = simulate_in_shards(d, cases, dist, jobs=threads, **kw)
            rows.append(_row(f"Dask LocalCluster, {shards} shards, 2 workers", remote, samples,
                             time.perf_counter() - t, one))
            # What shipping the realisation to every shard costs: as arrays, scattered once
            # per call (what simulate_in_shards does), or inside one object, pickled per task.
            t = time.perf_counter()
            Parallel(n_jobs=threads)(delayed(_received)(*arrays) for _ in range(shards))
            t_arrays = time.perf_counter() - t
            t = time.perf_counter()
            Parallel(n_jobs=threads)(delayed(_received)(full) for _ in range(shards))
            t_object = time.perf_counter() - t

    print(f"\n{'run':<40} {'Msamples':>9} {'wall s':>8} {'Msamples/s':>10}   metrics against one call")
    print("\n".join(rows))
    print(f"({int(one.diverged.sum())} of {CASES} cases diverge; {int((one.stats[8] > 0).sum())} saturate the PZT; "
          f"load average {os.getloadavg()[0]:.1f} at the end)")
    size = sum(a.nbytes for a in arrays) / 1e6
    t = time.perf_counter()
    cloudpickle.loads(cloudpickle.dumps(full))
    t_pickle = time.perf_counter() - t
    print(f"\ncluster start {t_start:.1f} s; the {FULL_REVOLUTIONS}-revolution realisation: {size:.1f} MB, "
          f"pickled and unpickled in {1e3 * t_pickle:.0f} ms; shipped to {shards} empty tasks on the cluster: "
          f"as arrays (scattered once) {t_arrays:.2f} s, inside the Disturbances object (pickled per task) "
          f"{t_object:.2f} s")


if __name__ == "__main__":
    main()
