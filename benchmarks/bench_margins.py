"""Margins over a plant set: the one call (design.margin_set) against the per-case
search (DualStageDesign.margins), by number of cases and grid points; printed as
tables (one run, this machine, with its load average: timings on a shared machine
are noisy).

    .venv/bin/python benchmarks/bench_margins.py
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from dualservo.build import build
from dualservo.design.margin_set import margin_set
from dualservo.design.margins import margin_grid
from dualservo.design.plants import discretize
from dualservo.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]


def best_of(fun, repeat: int = 3) -> tuple[float, float]:
    """Least wall and process time [s] of ``repeat`` calls."""
    wall, cpu = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        fun()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return min(wall), min(cpu)


def main() -> None:
    b = build(load_problem(ROOT / "problems" / "seed_cases.toml"))
    d = b.candidates["dual_stage_rdob"]
    print(f"load average {os.getloadavg()[0]:.2f} (2 cores shared); seed design with both RDOBs, Ver.2 set, "
          "loops vcm, pzt and pes")
    margin_set(d, b.cases[:2], b.dt)  # first-call costs out of the way
    print()
    print("One call, default grid, by number of cases")
    print(f"{'cases':>5} {'distinct plants':>15} {'grid points':>11} {'crossings':>9} {'steps':>5} {'wall [s]':>8} "
          f"{'cpu [s]':>7}")
    for n in (1, 6, 18, 54):
        cases = b.cases[:: max(1, len(b.cases) // n)][:n] if n < len(b.cases) else b.cases
        ms = margin_set(d, cases, b.dt)
        crossings = sum(len(m.gain_crossings) + len(m.phase_crossings) for c in ms.cases for m in c.loops.values())
        wall, cpu = best_of(lambda cases=cases: margin_set(d, cases, b.dt))
        print(f"{len(cases):>5} {ms.distinct_plants:>15} {ms.grid_points:>11} {crossings:>9} {ms.refinement_steps:>5} "
              f"{wall:>8.3f} {cpu:>7.3f}")
    print()
    print("One call, 54 cases, by grid points (log + linear points each; plus the points around every pole "
          "and the RDOB combs)")
    print(f"{'log+lin':>7} {'grid points':>11} {'least VCM GM [dB]':>17} {'wall [s]':>8} {'cpu [s]':>7}")
    ref = margin_set(d, b.cases, b.dt)
    poles = np.concatenate([np.linalg.eigvals(np.asarray(discretize(c.vcm, b.dt).A)) for c in b.cases[:18]])
    for n in (1500, 3000, 6000, 12000):
        grid = np.unique(np.concatenate([margin_grid(b.dt, poles=poles, n_log=n, n_lin=n), d.vcm_dob.grid_hz(b.dt),
                                         d.pzt_dob.grid_hz(b.dt)]))
        ms = margin_set(d, b.cases, b.dt, grid_hz=grid)
        wall, cpu = best_of(lambda grid=grid: margin_set(d, b.cases, b.dt, grid_hz=grid))
        print(f"{n:>7} {ms.grid_points:>11} {ms.worst('vcm').gain_margin_db:>17.6f} {wall:>8.3f} {cpu:>7.3f}")
    print(f"(default grid: least VCM GM {ref.worst('vcm').gain_margin_db:.6f} dB)")
    print()
    print("Per-case search (DualStageDesign.margins: VCM and PZT loops, python-control responses), first cases")
    t = time.perf_counter()
    k = 3
    for c in b.cases[:k]:
        d.margins(discretize(c.vcm, b.dt), discretize(c.pzt, b.dt))
    per = (time.perf_counter() - t) / k
    print(f"{per:.2f} s a case: {54 * per:.0f} s for the 54 cases (two loops, no PES loop)")
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
