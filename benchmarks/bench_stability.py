"""The closed-loop eigenvalues of the stability sweep (validation.stability): what one
costs and why. On the seed drive's dual-stage RDOB loop (both RDOBs) for the nominal
plant and one off-nominal case: the states, how many of them are the RDOB delay lines
(rows with a single 1), the time of all eigenvalues by LAPACK dgeev
(design.lti.spectral_radius), the part of it that is the Hessenberg reduction, the
time of dgeev on a random dense matrix of the same size, and how many eigenvalues lie
near the unit circle. One run, this machine, one BLAS thread, with its load average.

    .venv/bin/python benchmarks/bench_stability.py
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import scipy.linalg as sla
from bench_freqresp import best_of  # beside this script (sys.path[0])
from threadpoolctl import threadpool_limits

from dualservo.build import build
from dualservo.design.lti import spectral_radius
from dualservo.design.plants import discretize
from dualservo.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    b = build(load_problem(ROOT / "problems" / "seed_cases.toml"))
    d = b.candidates["dual_stage_rdob"]
    rng = np.random.default_rng(0)
    print(f"load average {os.getloadavg()[0]:.2f} (2 cores shared); one BLAS thread")
    print(f"{'case':<28} {'states':>6} {'delay rows':>10} {'dgeev [s]':>9} {'Hessenberg [s]':>14} "
          f"{'random dense [s]':>16} {'|eig| > 0.95':>12} {'radius':>10}")
    with threadpool_limits(1):
        for case in (b.cases[0], b.cases[-1]):
            A = np.asarray(d.closed_loop(discretize(case.vcm, b.dt), discretize(case.pzt, b.dt)).A, float)
            nz = A != 0
            delay = int(np.sum((nz.sum(axis=1) == 1) & (np.abs(A).sum(axis=1) == 1.0)))
            lam = sla.eigvals(A)
            R = rng.standard_normal(A.shape)
            t_eig = best_of(lambda A=A: spectral_radius(A), 3)
            t_hess = best_of(lambda A=A: sla.hessenberg(A, check_finite=False), 3)
            t_rand = best_of(lambda R=R: spectral_radius(R), 3)
            print(f"{case.label:<28} {A.shape[0]:>6} {delay:>10} {t_eig:>9.3f} {t_hess:>14.3f} {t_rand:>16.3f} "
                  f"{int(np.sum(np.abs(lam) > 0.95)):>12} {spectral_radius(A):>10.6f}")


if __name__ == "__main__":
    main()
