"""Closed-loop stability of every candidate on every plant of a set.

The closed loop is formed in state space (RDOB delays as shift registers) and its
spectral radius computed from all its eigenvalues. A case whose closed loop cannot
be formed or evaluated is reported as unstable with the reason, never skipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from design.dualstage import DualStageDesign
from design.plants import PlantCase, discretize

__all__ = ["CaseStability", "case_stability", "spectral_radius"]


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


def spectral_radius(A: np.ndarray) -> float:
    if A.size == 0:
        return 0.0
    w = sla.eigvals(np.array(A, dtype=float), check_finite=False, overwrite_a=True)
    return float(np.max(np.abs(w)))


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
