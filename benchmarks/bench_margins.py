"""Margins over a plant set: the one call (design.margin_set) against the per-case
search (DualStageDesign.margins), by number of cases and grid points; and one point of
the feedback design's optimisation (design.feedback_tuning.evaluate: the MIMO LQG, its
margins, stability and predicted PES on the plant set) by number of cases and variance
grid points, which sets its design time (COBYLA evaluates 25 + 10 points in
problems/redesign_feedback.toml). Printed as tables (one run, this machine, with its
load average: timings on a shared machine are noisy).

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
    print()
    feedback_point()
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


def feedback_point() -> None:
    """One optimisation point of problems/redesign_feedback.toml, by cases and grid."""
    from dataclasses import replace

    from dualservo.design.feedback import with_harmonics
    from dualservo.design.feedback_tuning import TuningSpec, evaluate
    from dualservo.design.grids import variance_grid
    from dualservo.design.margin_set import MarginRequirement
    from dualservo.feedback import prediction_data, start_weights
    from dualservo.pipeline import check_problem
    from dualservo.validation.spectral import nrro_weight
    from dualservo.validation.study import disturbance_model

    b = check_problem(ROOT / "problems" / "redesign_feedback.toml")
    data = prediction_data(b)
    k = np.array([34, 42, 64, 85]) - 1  # the harmonics the problem's Kalman filter models
    data = replace(data, design_plant=with_harmonics(data.design_plant, data.harmonics_hz[k], data.rro_power[k], b.dt))
    w = start_weights(b)
    spec = TuningSpec((), (), (), MarginRequirement(4.0, 30.0), b.problem.validation.stroke_limit_track)
    model = disturbance_model(b.problem.validation)
    print("Feedback design: one optimisation point (48-state MIMO LQG, RDOBs on), by cases and variance grid")
    print(f"{'cases':>5} {'grid points':>11} {'wall [s]':>8} {'cpu [s]':>7}")
    for n, n_base in ((6, 8000), (18, 8000), (54, 4000), (54, 8000), (54, 20000)):
        f = variance_grid(b.dt, b.problem.timing.sectors, n_base=n_base, per_harmonic=20)
        f = f[f > 0]
        out = nrro_weight(f, np.zeros(f.size), model, b.dt)
        d = replace(data, cases=data.cases[:: max(1, 54 // n)][:n], f_hz=f, output_weight=out,
                    force_weight=nrro_weight(f, np.ones(f.size), model, b.dt) - out, _cache={})
        wall, cpu = best_of(lambda d=d: evaluate(w, d, spec), repeat=2)
        print(f"{len(d.cases):>5} {f.size:>11} {wall:>8.3f} {cpu:>7.3f}")


if __name__ == "__main__":
    main()
