"""Solve time of the convex Q-filter problem against grid size and FIR length, and of
the CasADi refinement against the order of G; printed as tables (one run, this machine).

    .venv/bin/python benchmarks/bench_redesign.py
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from dualservo.build import build
from dualservo.design.convex import SOLVER_OPTIONS, QLimits, cosine_basis, solve_rdob_q
from dualservo.design.passes import loop_problem
from dualservo.design.refine import refine_numerator
from dualservo.problem import parse_problem, read_problem_data
from dualservo.redesign import redesign_inputs, redesign_settings

ROOT = Path(__file__).resolve().parents[1]


def instance(n_log: int, per_harmonic: int, half_taps: int):
    path = ROOT / "problems" / "redesign_vcm_q.toml"
    data = read_problem_data(path)
    data["redesign"].update({"grid_log_points": n_log, "grid_points_per_harmonic": per_harmonic,
                             "vcm_half_taps": half_taps})
    b = build(parse_problem(data, str(path)), str(path))
    return b, loop_problem(redesign_inputs(b), redesign_settings(b.problem), b.candidates[b.baseline_name], "vcm")


def main() -> None:
    print("Convex VCM-loop Q problem (Clarabel; waterbed 1 dB, peak 36 dB on the nominal and 6 robust plants, "
          "mismatch on 54 plants, stroke)")
    print(f"{'grid points':>11} {'FIR taps':>8} {'variables':>9} {'solve [s]':>9} {'wall [s]':>8} {'iters':>5} status")
    for n_log, per in ((300, 3), (1200, 9), (3000, 15)):
        for K in (8, 24, 48):
            b, pb = instance(n_log, per, K)
            t = time.perf_counter()
            r = solve_rdob_q(pb, QLimits(waterbed_amplification_db=1.0, peak_sensitivity_db=36.0,
                                         pzt_stroke_3sigma_pct=19.7, pzt_stroke_peak_pct=19.7), allow_inaccurate=True)
            wall = time.perf_counter() - t
            print(f"{pb.f_hz.size:>11} {2 * K + 1:>8} {K + 1:>9} {r.solve_time_s:>9.3f} {wall:>8.2f} {r.iterations:>5} "
                  f"{r.status}")
    print()
    print("CasADi/IPOPT refinement (limited-memory Hessian) on the 1200-point grid, from the 49-tap convex optimum")
    print(f"{'order of G':>10} {'wall [s]':>8} {'iters':>5} {'status':>28} {'kept':>5}")
    b, pb = instance(1200, 9, 24)
    lim = QLimits(waterbed_amplification_db=1.0, peak_sensitivity_db=36.0)
    r = solve_rdob_q(pb, lim, allow_inaccurate=True)
    point = tuple(cosine_basis(f, b.dt, pb.n_taps) @ r.coefficients for f in (pb.f_hz, pb.f_harm, pb.f_mid))
    for order in (2, 4, 6, 8):
        res = refine_numerator(pb, point, order=order, r_max=0.9, limits=lim, max_iter=150)
        print(f"{order:>10} {res.solve_time_s:>8.2f} {res.iterations:>5} {res.status:>28} {str(res.accepted):>5}")
    print(f"\nPES3σ predicted [%TP]: convex {300 * np.sqrt(r.achieved['pes_variance']):.3f}")
    print()
    joint_ldl()


def joint_ldl() -> None:
    """Clarabel's defaults, its supernodal LDL (faer) on one thread and the project's
    settings (:data:`design.convex.SOLVER_OPTIONS`) on redesign_joint's PZT problem
    (401 taps, first exact pass), the same data and limits."""
    path = ROOT / "problems" / "redesign_joint.toml"
    data = read_problem_data(path)
    b = build(parse_problem(data, str(path)), str(path))
    prep = redesign_inputs(b)
    base = b.candidates[b.baseline_name]
    pb0 = loop_problem(prep, redesign_settings(b.problem), base, "pzt", reference=base)
    q = base.pzt_dob.q_filter
    pb = pb0.linearised_at(*(np.real(q.h_response(f, b.dt)) for f in (pb0.f_hz, pb0.f_harm, pb0.f_mid)))
    lim = prep.limits_for("pzt")
    print(f"Clarabel on redesign_joint's PZT problem ({2 * pb.n_taps + 1} taps, {pb.f_hz.size} points, "
          "objective pes_variance_worst)")
    print(f"{'settings':>58} {'solve [s]':>9} {'iters':>5} {'objective':>17} status")
    ours = SOLVER_OPTIONS["CLARABEL"]
    runs = {}
    for label, opts in (("Clarabel's defaults (auto: faer, every core)", {}),
                        ("faer, one thread, <= 3 refinement steps",
                         {**ours, "direct_solve_method": "faer"}),
                        (f"SOLVER_OPTIONS ({ours['direct_solve_method']}, one thread, <= 3 steps)", ours)):
        r = solve_rdob_q(pb, lim, objective="pes_variance_worst", allow_inaccurate=True, solver_options=opts)
        runs[label] = r
        print(f"{label:>58} {r.solve_time_s:>9.2f} {r.iterations:>5} {r.objective:>17.12e} {r.status}")
    mine = runs[list(runs)[-1]]
    for label, r in list(runs.items())[:-1]:
        print(f"{label}: {r.solve_time_s / mine.solve_time_s:.2f}x SOLVER_OPTIONS' time; "
              f"objectives differ by {abs(r.objective / mine.objective - 1):.1e}")


if __name__ == "__main__":
    main()
