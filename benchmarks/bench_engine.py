"""PES samples per second of the compiled simulator against python-control's
forced_response on the same closed loop (the dual-stage design with both RDOBs).

Run: python benchmarks/bench_engine.py   (or `make bench`). Prints what it measured.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path

import control
import numpy as np

from dualservo.build import build
from dualservo.design.plants import discretize
from dualservo.problem import load_problem
from dualservo.validation.disturbances import generate
from dualservo.validation.engine import simulate

ROOT = Path(__file__).resolve().parents[1]
REPEATS = 3


def main() -> None:
    problem = load_problem(ROOT / "problems" / "seed_cases.toml")
    b = build(problem)
    d = b.candidates["dual_stage_rdob"]
    cases = list(b.cases)
    model = replace(b.disturbances, seed=1)
    dist = generate(model, b.dt, 220 * 1000)
    simulate(d, cases[:2], generate(model, b.dt, 2200), period=220)  # compile
    n_samples = len(cases) * dist.n
    times = []
    for _ in range(REPEATS):  # a shared VM's timings vary by 10 %: all repeats printed, the median used
        t = time.perf_counter()
        sim = simulate(d, cases, dist, period=220, chunks=2)
        times.append(time.perf_counter() - t)
    el = float(np.median(times))
    rate = n_samples / el
    print(f"engine: {len(cases)} plant cases x {dist.n} samples = {n_samples:,} PES samples, "
          f"{REPEATS} runs in {', '.join(f'{x:.2f}' for x in times)} s on {os.cpu_count()} cores: "
          f"{rate / 1e6:.2f} million samples/s at the median ({int(sim.diverged.sum())} diverged)")
    n_fr = 220 * 20
    cl = d.closed_loop(discretize(cases[0].vcm, b.dt), discretize(cases[0].pzt, b.dt))
    U = np.vstack([dist.force_A[:n_fr], dist.output_track[:n_fr], dist.noise_track[:n_fr]])
    t = time.perf_counter()
    control.forced_response(cl, U=U)
    el_fr = time.perf_counter() - t
    rate_fr = n_fr / el_fr
    print(f"forced_response: {n_fr} samples of the {cl.nstates}-state closed loop in {el_fr:.2f} s: "
          f"{rate_fr:,.0f} samples/s")
    print(f"ratio engine / forced_response: {rate / rate_fr:,.0f}x")


if __name__ == "__main__":
    main()
