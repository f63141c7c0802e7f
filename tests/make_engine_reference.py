"""Record tests/reference/engine_008f18d.npz: what the simulator of commit 008f18d (the
engine before its FIR numerators were computed a block ahead) returns on a few plant
cases of the seed drive, for tests/test_engine.py to compare bit for bit.

Run it with the interpreter of a checkout at 008f18d (a venv whose ``dualservo`` is
that checkout; this file uses only what that commit has):

    git worktree add /tmp/before 008f18d   # and a venv for it
    /tmp/before-venv/bin/python tests/make_engine_reference.py tests/reference/engine_008f18d.npz

The bits are those of an x86-64 processor with fused multiply-add (numba compiles
for the host, and contracts ``a * b + c`` where it can).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PERIOD = 220
CASES = 6
STROKE_LIMIT_TRACK = 0.04  # low enough that the PZT saturates on every case
HALF_TAPS = 200  # the long PZT numerator: 401 taps


def engine_inputs():
    """``(designs, cases, disturbances)``: the seed loop (dual stage, both RDOBs, the PZT
    numerator h = q) and the same loop with a 401-tap PZT numerator h of its own (the
    least-squares fit of q0 bp), on the nominal and five gains of the seed drive, over
    the 10 ms discarded and eight revolutions."""
    from dataclasses import replace

    from dualservo.build import build
    from dualservo.design.convex import cosine_basis
    from dualservo.design.redesign import with_numerator
    from dualservo.problem import load_problem
    from dualservo.validation.disturbances import generate

    b = build(load_problem(ROOT / "problems" / "seed_cases.toml"))
    seed = b.candidates["dual_stage_rdob"]
    f = np.linspace(1.0, 0.5 / b.dt - 1.0, 2000)
    # design.convex.cosine_fit, which 008f18d does not have
    c = np.linalg.lstsq(cosine_basis(f, b.dt, HALF_TAPS), np.real(seed.pzt_dob.q_filter.h_response(f, b.dt)),
                        rcond=None)[0]
    designs = {"seed": seed, "h401": with_numerator(seed, "pzt", c, "401-tap h")}
    c0 = b.cases[0]
    cases = [replace(c0, label=f"gain {g}", vcm=replace(c0.vcm, loop_gain=g), pzt=replace(c0.pzt, loop_gain=g))
             for g in (1.0, 1.1, 0.9, 1.05, 0.95, 1.2)][:CASES]
    return designs, cases, generate(replace(b.disturbances, seed=4), b.dt, 264 + 8 * PERIOD, period=PERIOD)


def engine_results(**options) -> dict[str, np.ndarray]:
    """The statistics and sector sums of squares of every case, and the PES of the first
    sample by sample, per design (``options`` passed to
    :func:`validation.engine.simulate`)."""
    from dualservo.validation.engine import simulate

    designs, cases, dist = engine_inputs()
    out = {}
    for name, d in designs.items():
        sim = simulate(d, cases, dist, period=PERIOD, stroke_limit_track=STROKE_LIMIT_TRACK, record=1, chunks=2,
                       **options)
        out.update({f"{name}_stats": sim.stats, f"{name}_sector_sq": sim.sector_sq, f"{name}_pes": sim.recorded["pes"]})
    return out


if __name__ == "__main__":
    np.savez_compressed(sys.argv[1], **engine_results())
