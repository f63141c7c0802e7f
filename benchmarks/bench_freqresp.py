"""Frequency responses of state-space blocks: design.lti.freqresp (the Hessenberg
form once, then the elimination in one compiled loop over the grid) against
python-control's ``StateSpace.__call__`` (SLICOT TB05AD, one call a frequency), the
call a user would otherwise make; on the seed drive's plants and controllers and
lightly damped 16- and 56-state blocks (the MIMO LQG's loops have 20 to 54 states),
each on a 3000-point grid. Prints each one's time, the ratio, and the largest
difference relative to the response's size (one run, this machine, with its load
average).

    .venv/bin/python benchmarks/bench_freqresp.py
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import control
import numpy as np
from threadpoolctl import threadpool_limits

from dualservo.build import build
from dualservo.design.lti import freqresp
from dualservo.design.plants import discretize
from dualservo.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]


def best_of(fun, repeat: int = 5) -> float:
    """Least wall time [s] of ``repeat`` calls."""
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fun()
        out.append(time.perf_counter() - t)
    return min(out)


def lightly_damped(n_modes: int, radius: float, dt: float) -> control.StateSpace:
    """A dense 2 n_modes-state system: rotation blocks of radius ``radius`` in random
    orthogonal coordinates, two inputs and two outputs."""
    rng = np.random.default_rng(0)
    theta = np.sort(rng.uniform(0.01, 3.0, n_modes))
    A = np.zeros((2 * n_modes, 2 * n_modes))
    for i, t in enumerate(theta):
        A[2 * i:2 * i + 2, 2 * i:2 * i + 2] = radius * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    Q, _ = np.linalg.qr(rng.normal(size=A.shape))
    return control.ss(Q @ A @ Q.T, rng.normal(size=(A.shape[0], 2)), rng.normal(size=(2, A.shape[0])),
                      np.zeros((2, 2)), dt)


def main() -> None:
    b = build(load_problem(ROOT / "problems" / "seed_cases.toml"))
    d = b.candidates["dual_stage_rdob"]
    systems = {
        "VCM plant (full order)": discretize(b.cases[0].vcm, b.dt),
        "PZT plant": discretize(b.cases[0].pzt, b.dt),
        "VCM LQG/LTR controller": d.bare_controller("vcm"),
        "PZT LQG/LTR controller": d.bare_controller("pzt"),
        "lightly damped, 8 modes": lightly_damped(8, 0.9999, b.dt),
        "lightly damped, 28 modes": lightly_damped(28, 0.9999, b.dt),
    }
    f = np.geomspace(1.0, 0.49 / b.dt, 3000)
    z = np.exp(2j * np.pi * f * b.dt)
    print(f"load average {os.getloadavg()[0]:.2f} (2 cores shared); {f.size} frequencies, one BLAS thread")
    print(f"{'block':<26} {'states':>6} {'in x out':>8} {'TB05AD [ms]':>11} {'freqresp [ms]':>13} {'ratio':>6} "
          f"{'max |diff| / max |H|':>20}")
    with threadpool_limits(1):
        for name, sys in systems.items():
            ref = np.moveaxis(np.asarray(sys(z, squeeze=False, warn_infinite=False)), -1, 0)
            got = freqresp(sys, f).reshape(ref.shape)
            diff = np.max(np.abs(got - ref) / np.max(np.abs(ref), axis=(1, 2), keepdims=True))
            t_ref = best_of(lambda sys=sys: sys(z, squeeze=False, warn_infinite=False))
            t_new = best_of(lambda sys=sys: freqresp(sys, f))
            ny, nu = np.shape(sys.D)
            print(f"{name:<26} {sys.nstates:>6} {f'{nu} x {ny}':>8} {1e3 * t_ref:>11.2f} {1e3 * t_new:>13.2f} "
                  f"{t_ref / t_new:>6.1f} {diff:>20.1e}")


if __name__ == "__main__":
    main()
