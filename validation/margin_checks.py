"""The checks every judged candidate carries in result.json beside its simulation:
``worst_margins`` (every crossing of every loop over the plant set) and ``flags``
(predictions that cannot be right: a predicted NRPE below its case's H2 limit, a
simulation that misses the prediction by more than 3 %, a simulated NRPE below its
case's H2 limit by more than the seed-to-seed scatter).

The prediction is the NRRO variance through ``|S|^2`` on a variance grid
(:func:`design.margin_set.plant_set_responses`, :func:`validation.spectral.nrro_weight`);
a case it flags is predicted again on a grid four times finer, and the flag says
whether the finer grid removes the cause (the grid) or not (the design or the model).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import numpy as np

from dualservo.design.dualstage import DualStageDesign
from dualservo.design.grids import variance_grid
from dualservo.design.h2 import lqg_closed_loop_variance
from dualservo.design.margin_set import margin_set, plant_set_responses
from dualservo.design.plants import PlantCase, discretize
from dualservo.validation.bounds import benchmark_generalized_plant, nrro_h2_limit
from dualservo.validation.cache import RunCache
from dualservo.validation.disturbances import DisturbanceModel
from dualservo.validation.spectral import nrro_weight
from dualservo.validation.stability import design_digest

__all__ = ["SEED_SCATTER_PCT", "PREDICTION_TOLERANCE", "worst_margins", "predicted_nrpe", "case_h2_limits",
           "prediction_flags", "plant_set_checks"]

SEED_SCATTER_PCT = 0.02
"""Seed-to-seed scatter of a simulated NRPE3σ at 1000 revolutions [%TP] (issue 12's
measurement): a simulated figure this far below its case's H2 limit is noise."""
PREDICTION_TOLERANCE = 0.03
"""Relative gap between the simulated and the predicted NRPE3σ beyond which a
candidate is flagged [-]."""


def worst_margins(design: DualStageDesign, cases: Sequence[PlantCase], dt: float) -> dict[str, dict]:
    """result.json ``worst_margins``: the least ``|GM|`` and ``|PM|`` of each loop over
    every crossing of every case, with the case (:func:`design.margin_set.margin_set`)."""
    return margin_set(design, cases, dt).worst_margins()


def predicted_nrpe(design: DualStageDesign, cases: Sequence[PlantCase], dt: float, model: DisturbanceModel,
                   period: int, *, refine: int = 1) -> np.ndarray:
    """Predicted NRPE3σ [%TP] of every case: the NRRO spectra through ``|S|^2`` on
    :func:`design.grids.variance_grid` (``refine`` times its points)."""
    f = variance_grid(dt, period, n_base=8000 * refine, per_harmonic=20 * refine)
    f = f[f > 0]
    r = plant_set_responses(design, cases, dt, f)
    out = nrro_weight(f, np.zeros(f.size), model, dt)
    force = nrro_weight(f, np.ones(f.size), model, dt) - out
    var = np.sum((out[None] + force[None] * np.abs(r.vcm_plant) ** 2) * np.abs(r.sensitivity) ** 2, axis=1)
    return 300 * np.sqrt(var)


def case_h2_limits(cases: Sequence[PlantCase], dt: float, model: DisturbanceModel, *, dual: bool) -> np.ndarray:
    """The H2 limit [%TP] of every case (dual stage, or the VCM alone), at the control
    weight the nominal plant's continuation (:func:`validation.bounds.nrro_h2_limit`)
    stopped at: the least NRPE3σ any LTI controller reaches on that case."""
    plants = [(discretize(c.vcm, dt), discretize(c.pzt, dt) if dual and c.pzt is not None else None) for c in cases]
    pv0, pm0 = plants[0]
    h2 = nrro_h2_limit(pv0, pm0, model)
    out = [h2.three_sigma_pct]
    for pv, pm in plants[1:]:
        out.append(float(300 * np.sqrt(lqg_closed_loop_variance(benchmark_generalized_plant(pv, pm, model), h2.rho))))
    return np.array(out)


def prediction_flags(design: DualStageDesign, cases: Sequence[PlantCase], dt: float, model: DisturbanceModel,
                     period: int, simulated: dict[str, float], lim: np.ndarray) -> list[str]:
    """result.json ``flags`` of one candidate.

    Parameters
    ----------
    simulated : dict of str to float
        Simulated NRPE3σ [%TP] by case label (the stable cases simulated).
    lim : (n_cases,) ndarray
        The cases' H2 limits [%TP] (:func:`case_h2_limits`, of the candidate's stages).
    """
    pred = predicted_nrpe(design, cases, dt, model, period)
    flags: list[str] = []
    finer: np.ndarray | None = None
    for k, case in enumerate(cases):
        why = []
        if pred[k] < lim[k]:
            why.append(f"predicted NRPE3σ {pred[k]:.3f} %TP below the case's H2 limit {lim[k]:.3f}")
        sim = simulated.get(case.label)
        if sim is not None and abs(sim - pred[k]) > PREDICTION_TOLERANCE * pred[k]:
            why.append(f"simulated NRPE3σ {sim:.3f} %TP misses the predicted {pred[k]:.3f} by "
                       f"{100 * (sim / pred[k] - 1):+.1f} %")
        if sim is not None and sim < lim[k] - SEED_SCATTER_PCT:
            why.append(f"simulated NRPE3σ {sim:.3f} %TP below the case's H2 limit {lim[k]:.3f} by more than the "
                       f"seed scatter {SEED_SCATTER_PCT} %TP")
        if not why:
            continue
        if finer is None:
            finer = predicted_nrpe(design, cases, dt, model, period, refine=4)
        gone = (finer[k] >= lim[k] and (sim is None or abs(sim - finer[k]) <= PREDICTION_TOLERANCE * finer[k]))
        flags.append(f"{case.label}: " + "; ".join(why) + f" (on a 4x finer grid the prediction is "
                     f"{finer[k]:.3f}: {'the grid was the cause' if gone else 'not the grid'})")
    return flags


def plant_set_checks(designs: dict[str, DualStageDesign], cases: Sequence[PlantCase], dt: float,
                     model: DisturbanceModel, period: int, simulated: dict[str, dict[str, float]],
                     cache: RunCache | None = None) -> dict[str, tuple[dict, list[str]]]:
    """``(worst_margins, flags)`` of every candidate (``simulated``: by candidate, its
    simulated NRPE3σ [%TP] by case). The H2 limits once for the problem, of each stage
    count present; no NRRO source, or no sensor noise (the H2 limit is then not finite):
    no prediction flags. ``cache`` shares the worst margins and the H2 limits (neither
    depends on the simulation) with the run's other problems on the same plant set."""
    out: dict[str, tuple[dict, list[str]]] = {}
    nrro = {"sensor_noise", "force", "flutter"} & set(model.sources)
    can_flag = bool(nrro) and "sensor_noise" in model.sources and model.sensor_noise.sigma > 0
    cases = tuple(cases)
    limits: dict[bool, np.ndarray] = {}
    for name, d in designs.items():
        flags: list[str] = []
        if can_flag:
            if d.dual_stage not in limits:
                limits[d.dual_stage] = _cached(cache, ("case_h2_limits", cases, dt, model, d.dual_stage),
                                               partial(case_h2_limits, cases, dt, model, dual=d.dual_stage))
            flags = prediction_flags(d, cases, dt, model, period, simulated.get(name, {}), limits[d.dual_stage])
        margins = _cached(cache, ("worst_margins", design_digest(d), cases, dt), partial(worst_margins, d, cases, dt))
        out[name] = (margins, flags)
    return out


def _cached(cache: RunCache | None, key: tuple, compute: Callable[[], Any]) -> Any:
    return compute() if cache is None else cache.get_or_compute(key, compute)
