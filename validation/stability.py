"""Closed-loop stability of every candidate on every plant of a set.

The closed loop is formed in state space (RDOB delays as shift registers) and its
spectral radius computed from all its eigenvalues. A case whose closed loop cannot
be formed or evaluated is reported as unstable with the reason, never skipped.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
from joblib import Parallel, delayed
from threadpoolctl import threadpool_limits

from dualservo.design.dualstage import DualStageDesign
from dualservo.design.lti import spectral_radius
from dualservo.design.plants import PlantCase, discretize
from dualservo.validation.cache import RunCache

__all__ = ["CaseStability", "case_stability", "design_digest", "stability_sweep"]


@dataclass(frozen=True)
class CaseStability:
    """Spectral radius of one candidate's closed loop on one plant case."""

    label: str
    spectral_radius: float
    states: int
    note: str = ""

    @property
    def stable(self) -> bool:
        return bool(np.isfinite(self.spectral_radius) and self.spectral_radius < 1.0)


def case_stability(design: DualStageDesign, case: PlantCase, dt: float) -> CaseStability:
    """Closed-loop spectral radius of ``design`` on ``case`` (saturation left out)."""
    try:
        pv = discretize(case.vcm, dt)
        pm = discretize(case.pzt, dt) if (design.dual_stage and case.pzt is not None) else None
        cl = design.closed_loop(pv, pm)
        A = np.asarray(cl.A, float)
        if not np.all(np.isfinite(A)):
            return CaseStability(case.label, float("inf"), A.shape[0], "non-finite closed-loop matrix")
        return CaseStability(case.label, spectral_radius(A), A.shape[0])
    except (ValueError, np.linalg.LinAlgError) as exc:
        return CaseStability(case.label, float("inf"), 0, f"closed loop could not be formed: {exc}")


def design_digest(design: DualStageDesign) -> str:
    """A digest of everything that sets the closed loop apart from the plant."""
    h = hashlib.sha1()
    systems = [design.vcm_controller()]
    if design.dual_stage:
        systems += [design.pzt_controller(), design.pm_hat]
    for sys in systems:
        for m in (sys.A, sys.B, sys.C, sys.D):
            h.update(np.ascontiguousarray(np.asarray(m, float)).tobytes())
    return h.hexdigest()


def _one(design: DualStageDesign, case: PlantCase, dt: float) -> CaseStability:
    with threadpool_limits(1):
        return case_stability(design, case, dt)


def stability_sweep(
    design: DualStageDesign,
    cases: tuple[PlantCase, ...],
    dt: float,
    *,
    jobs: int = 1,
    cache: RunCache | None = None,
) -> tuple[CaseStability, ...]:
    """Spectral radius on every case, in parallel processes with one BLAS thread each."""
    digest = design_digest(design)
    keys = [("stability", digest, c.vcm, c.pzt if design.dual_stage else None, dt) for c in cases]
    found: dict[int, CaseStability] = {}  # by case index: the cache's hits, then the computed
    if cache is not None:
        for i, key in enumerate(keys):
            hit = cache.get(key)
            if hit is not None:
                found[i] = hit
    todo = [i for i in range(len(cases)) if i not in found]

    def compute(idx: list[int]) -> None:
        if jobs > 1 and len(idx) > 1:
            res = Parallel(n_jobs=jobs)(delayed(_one)(design, cases[i], dt) for i in idx)
        else:
            res = [_one(design, cases[i], dt) for i in idx]
        for i, r in zip(idx, res):
            found[i] = CaseStability(cases[i].label, r.spectral_radius, r.states, r.note)
            if cache is not None:
                cache.put(keys[i], found[i])

    # The cases another process of the run is computing are waited for, not computed twice.
    theirs = [] if cache is None else [i for i in todo if not cache.claim(keys[i])]
    mine = [i for i in todo if i not in theirs]
    try:
        compute(mine)
    except BaseException:
        for i in mine:
            if cache is not None and i not in found:
                cache.release(keys[i])
        raise
    if cache is not None and theirs:
        for i in theirs:
            hit = cache.wait(keys[i])
            if hit is not None:
                found[i] = hit
        compute([i for i in theirs if i not in found])  # their process ended without them
    return tuple(CaseStability(c.label, found[i].spectral_radius, found[i].states, found[i].note)
                 for i, c in enumerate(cases))
