"""The MIMO LQG's weights optimised over the plant set: least predicted PES variance
under margin, stroke and stability constraints on every case.

The decision variables are ``log10`` of chosen :class:`design.feedback.LqgWeights`
entries (the noise inflation, the control weights, the weights of the
frequency-weighted terms). Each point is the controller :func:`design.feedback.mimo_lqg`
gives on the nominal model, realised in the decoupled structure with the problem's
RDOBs on top, and judged on the whole plant set:

* objective: the predicted PES variance [track^2] (NRRO spectra through ``|S|^2`` on a
  grid that resolves the flutter peaks and the RDOB trenches, plus the RRO power at
  every harmonic), on the nominal plant, or the mean of the nominal's and the worst
  case's (``objective = "nominal_and_worst"``);
* constraints, every case: ``|GM| >= `` and ``|PM| >=`` the requirement at every
  crossing of the VCM loop, the PZT loop and the loop broken at the PES
  (:func:`design.margin_set.margin_set`, RDOBs included); the predicted PZT stroke 3σ
  within its limit; every closed loop without the RDOB combs stable (eigenvalues; the
  combs' own stability is the judge's, on the full closed loop).

The optimiser is COBYLA (Powell, "A direct search optimization method that models the
objective and constraint functions by linear interpolation", Advances in Optimization
and Numerical Analysis, 1994), derivative-free: the margins at every crossing are a
minimum over crossings that appear and vanish, not differentiable, and each point
costs one LQG and one margin set (about 0.5 s). It starts from the problem's weights;
a start that breaks a constraint is allowed (COBYLA moves to feasibility first), a
start that cannot be designed is an error.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import control
import numpy as np
from scipy.optimize import minimize

from dualservo.design.dualstage import DualStageDesign
from dualservo.design.errors import DesignError
from dualservo.design.feedback import DecoupledController, LqgWeights, MimoLqg, closed_loop_truncation, mimo_lqg
from dualservo.design.h2 import GeneralizedPlant
from dualservo.design.lti import spectral_radius
from dualservo.design.margin_set import MarginRequirement, MarginSet, margin_set, plant_set_responses
from dualservo.design.plants import PlantCase, discretize
from dualservo.design.rdob import DisturbanceObserver

__all__ = ["TuningSpec", "PredictionData", "Point", "TuningResult", "evaluate", "predict", "residual_harmonics", "tune",
           "variable_names", "closed_loop_radius"]

Objective = Literal["nominal", "nominal_and_worst"]


def variable_names(weights: LqgWeights) -> tuple[str, ...]:
    """Every name :class:`TuningSpec.variables` may use for ``weights``: the scalar
    fields and ``shaping[i]`` (the weight of the ``i``-th frequency-weighted term)."""
    return ("rho_vcm", "rho_pzt", "noise_inflation", "vcm_input_noise_A", "pzt_input_noise_V",
            *(f"shaping[{i}]" for i in range(len(weights.shaping))))


def _get(weights: LqgWeights, name: str) -> float:
    if name.startswith("shaping["):
        return weights.shaping[int(name[8:-1])].rho
    return float(getattr(weights, name))


def _set(weights: LqgWeights, values: dict[str, float]) -> LqgWeights:
    shaping = list(weights.shaping)
    scalars = {}
    for name, v in values.items():
        if name.startswith("shaping["):
            i = int(name[8:-1])
            shaping[i] = replace(shaping[i], rho=v)
        else:
            scalars[name] = v
    return replace(weights, shaping=tuple(shaping), **scalars)


@dataclass(frozen=True)
class TuningSpec:
    """What the optimisation asks.

    Attributes
    ----------
    variables : tuple of str
        The weights optimised (names of :func:`variable_names`), each in ``log10``.
    lower, upper : tuple of float
        Bounds on each ``log10`` variable.
    requirement : MarginRequirement
        The margins asked at every crossing of every loop of every case.
    stroke_limit_track : float
        Limit on the predicted PZT stroke 3σ of every case [track].
    objective : {"nominal", "nominal_and_worst"}
    max_evaluations : int
        Points COBYLA may evaluate (at least the number of variables + 2, its least).
    step : float
        COBYLA's initial step in ``log10`` units (its ``rhobeg``).
    order : int or None
        The controller order judged: each point's LQG reduced to it by
        :func:`design.feedback.closed_loop_truncation` before it is judged (the
        implementable controller optimised directly); None: full order.
    """

    variables: tuple[str, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    requirement: MarginRequirement = MarginRequirement()
    stroke_limit_track: float = np.inf
    objective: Objective = "nominal_and_worst"
    max_evaluations: int = 40
    step: float = 0.3
    order: int | None = None

    def __post_init__(self) -> None:
        n = len(self.variables)
        if len(self.lower) != n or len(self.upper) != n:
            raise DesignError(f"{n} variables need {n} lower and upper bounds, got {len(self.lower)} and "
                              f"{len(self.upper)}")
        if any(lo >= hi for lo, hi in zip(self.lower, self.upper)):
            raise DesignError(f"every lower bound must be below its upper bound: {self.lower} vs {self.upper}")


@dataclass(frozen=True)
class PredictionData:
    """What the prediction of the PES and the stroke reads (given by the caller: the
    disturbance spectra are the validation layer's).

    Attributes
    ----------
    design_plant : GeneralizedPlant
        The LQG's design model: :func:`validation.bounds.benchmark_generalized_plant` on
        the nominal ZOH plants, with the RRO harmonics it models
        (:func:`design.feedback.with_harmonics`, :func:`residual_harmonics`).
    dt : float
        PES sample time [s].
    cases : tuple of PlantCase
        The plant set, nominal first.
    f_hz : (n_f,) ndarray
        The variance grid [Hz].
    output_weight, force_weight : (n_f,) ndarray
        Quadrature weights of the NRRO at the PES on ``f_hz``: the output-additive
        sources per unit ``|S|^2`` and the force per unit ``|S P_v|^2`` [track^2], so
        that a case's NRRO variance is ``sum (output_weight + force_weight |P_v|^2) |S|^2``
        (:func:`validation.spectral.nrro_weight`, linear in ``|P_v|^2``).
    harmonics_hz, rro_power : (n_k,) ndarray
        The RRO harmonics [Hz] and the RRO power at each [track^2].
    pm_hat : control.StateSpace
        ``P_m_hat`` of the decoupled structure.
    vcm_dob, pzt_dob : DisturbanceObserver or None
        The RDOBs on top.
    """

    design_plant: GeneralizedPlant
    dt: float
    cases: tuple[PlantCase, ...]
    f_hz: np.ndarray
    output_weight: np.ndarray
    force_weight: np.ndarray
    harmonics_hz: np.ndarray
    rro_power: np.ndarray
    pm_hat: control.StateSpace
    vcm_dob: DisturbanceObserver | None = None
    pzt_dob: DisturbanceObserver | None = None
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    def design(self, lqg: MimoLqg, name: str = "mimo_lqg", controller: control.StateSpace | None = None
               ) -> DualStageDesign:
        """``lqg``'s controller (or ``controller``, a reduction of it) in the decoupled
        structure with the RDOBs on top."""
        k = lqg.controller if controller is None else controller
        return DualStageDesign(self.dt, DecoupledController(k, self.pm_hat, "vcm"),
                               DecoupledController(k, self.pm_hat, "pzt"), self.pm_hat,
                               self.vcm_dob, self.pzt_dob, name=name)

    def discrete_plants(self) -> list[tuple[control.StateSpace, control.StateSpace]]:
        """Every case's ZOH plants, formed once."""
        if "plants" not in self._cache:
            self._cache["plants"] = [(discretize(c.vcm, self.dt), discretize(c.pzt, self.dt))  # type: ignore[arg-type]
                                     for c in self.cases]
        return self._cache["plants"]


@dataclass(frozen=True)
class Point:
    """One point of the optimisation, judged.

    Attributes
    ----------
    weights : LqgWeights
    lqg : MimoLqg
    controller : control.StateSpace
        The controller judged (``lqg``'s, or its reduction to ``TuningSpec.order``).
    design : DualStageDesign
    margins : MarginSet
        Every crossing of every loop of every case (RDOBs included).
    pes_variance : (n_cases,) ndarray
        Predicted PES variance of every case [track^2] (NRRO + RRO).
    nrro_variance : (n_cases,) ndarray
        Its NRRO part [track^2].
    stroke_3sigma_track : (n_cases,) ndarray
        Predicted PZT stroke 3σ [track].
    spectral_radius : (n_cases,) ndarray
        Of every closed loop without the RDOB combs.
    objective : float
        [track^2].
    constraints : dict of str to float
        Each constraint's slack (>= 0 met): ``gain_margin_db``, ``phase_margin_deg``,
        ``stroke_3sigma_track``, ``stability``.
    """

    weights: LqgWeights
    lqg: MimoLqg
    controller: control.StateSpace
    design: DualStageDesign
    margins: MarginSet
    pes_variance: np.ndarray
    nrro_variance: np.ndarray
    stroke_3sigma_track: np.ndarray
    spectral_radius: np.ndarray
    objective: float
    constraints: dict[str, float]

    @property
    def feasible(self) -> bool:
        return all(v >= 0 for v in self.constraints.values())

    def pes_3sigma_pct(self, case: int = 0) -> float:
        return float(300 * np.sqrt(self.pes_variance[case]))

    def nrro_3sigma_pct(self, case: int = 0) -> float:
        return float(300 * np.sqrt(self.nrro_variance[case]))


def closed_loop_radius(plants: Sequence[tuple[control.StateSpace, control.StateSpace]],
                       controller: control.StateSpace) -> np.ndarray:
    """Spectral radius of every case's closed loop with the MIMO controller ``K`` (from
    ``e = -pes`` to ``[u_v, u_m]``), without the RDOBs: the plants in parallel,
    ``pes = y_v + y_m``."""
    Ak, Bk, Ck, Dk = (np.asarray(m, float) for m in (controller.A, controller.B, controller.C, controller.D))
    out = []
    for pv, pm in plants:
        Av, Bv, Cv = (np.asarray(m, float) for m in (pv.A, pv.B, pv.C))
        Am, Bm, Cm = (np.asarray(m, float) for m in (pm.A, pm.B, pm.C))
        nv, nm = Av.shape[0], Am.shape[0]
        Ap = np.block([[Av, np.zeros((nv, nm))], [np.zeros((nm, nv)), Am]])
        Bp = np.block([[Bv, np.zeros((nv, 1))], [np.zeros((nm, 1)), Bm]])
        Cp = np.hstack([Cv, Cm])
        # u = Ck xk - Dk pes, xk+ = Ak xk - Bk pes, pes = Cp x
        A = np.block([[Ap - Bp @ Dk @ Cp, Bp @ Ck], [-Bk @ Cp, Ak]])
        out.append(spectral_radius(A))
    return np.array(out)


def evaluate(weights: LqgWeights, data: PredictionData, spec: TuningSpec) -> Point:
    """``weights`` designed and judged on ``data``'s plant set (module docstring).

    Raises
    ------
    SolverError
        The LQG cannot be designed for these weights (a DARE fails).
    """
    lqg = mimo_lqg(data.design_plant, weights, data.dt)
    controller = lqg.controller
    if spec.order is not None and spec.order < lqg.order:
        pv, pm = data.discrete_plants()[0]
        controller = closed_loop_truncation(lqg.controller, pv, pm, spec.order).system
    design = data.design(lqg, controller=controller)
    ms = margin_set(design, data.cases, data.dt)
    radius = closed_loop_radius(data.discrete_plants(), controller)
    pes, nrro, stroke = predict(design, data)
    if spec.objective == "nominal":
        obj = float(pes[0])
    else:
        obj = float(0.5 * (pes[0] + np.max(pes)))
    short = ms.shortfall(spec.requirement)
    cons = {
        "gain_margin_db": short["gain_margin_db"],
        "phase_margin_deg": short["phase_margin_deg"],
        "stroke_3sigma_track": float(spec.stroke_limit_track - np.max(stroke)) if np.isfinite(spec.stroke_limit_track)
        else 0.0,
        "stability": float(1.0 - np.max(radius)),
    }
    return Point(weights, lqg, controller, design, ms, pes, nrro, stroke, radius, obj, cons)


def predict(design: DualStageDesign, data: PredictionData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted PES variance (NRRO + RRO) [track^2], its NRRO part, and the PZT stroke
    3σ [track] of ``design`` on every case of ``data``."""
    r = plant_set_responses(design, data.cases, data.dt, data.f_hz)
    h = plant_set_responses(design, data.cases, data.dt, data.harmonics_hz)
    w = data.output_weight[None] + data.force_weight[None] * np.abs(r.vcm_plant) ** 2
    nrro = np.sum(w * np.abs(r.sensitivity) ** 2, axis=1)
    rro = np.abs(h.sensitivity) ** 2 @ data.rro_power
    ym = np.sum(w * np.abs(r.pzt_displacement) ** 2, axis=1) + np.abs(h.pzt_displacement) ** 2 @ data.rro_power
    return nrro + rro, nrro, 3 * np.sqrt(ym)


def residual_harmonics(design: DualStageDesign, data: PredictionData, count: int) -> np.ndarray:
    """Indices into ``data.harmonics_hz`` of the ``count`` harmonics whose predicted
    residual RRO power ``P_k |S(f_k)|^2`` on the nominal plant is largest under
    ``design`` (its RDOBs on): the ones the RDOBs leave, which the LQG then models
    (:func:`design.feedback.with_harmonics`). Sorted by frequency."""
    if count <= 0:
        return np.zeros(0, int)
    h = plant_set_responses(design, data.cases[:1], data.dt, data.harmonics_hz)
    residual = np.abs(h.sensitivity[0]) ** 2 * data.rro_power
    return np.sort(np.argsort(residual)[::-1][:count])


@dataclass(frozen=True)
class TuningResult:
    """The optimisation: the start and the best point found, with the solver's record.

    Attributes
    ----------
    start, best : Point
        ``best`` is the feasible point of least objective (the start when none is feasible).
    evaluations : int
    history : tuple of (dict, float, dict)
        ``(variables, objective, constraint slacks)`` of every point, in order.
    status : str
        COBYLA's message.
    seconds : float
    """

    start: Point
    best: Point
    evaluations: int
    history: tuple[tuple[dict[str, float], float, dict[str, float]], ...]
    status: str
    seconds: float
    spec: TuningSpec

    @property
    def feasible(self) -> bool:
        return self.best.feasible


def tune(start: LqgWeights, data: PredictionData, spec: TuningSpec) -> TuningResult:
    """Optimise ``spec.variables`` of ``start`` (module docstring).

    Raises
    ------
    DesignError
        ``start`` names an unknown variable or lies outside its bounds, or its LQG
        cannot be designed.
    """
    t0 = time.perf_counter()
    known = variable_names(start)
    for name in spec.variables:
        if name not in known:
            raise DesignError(f"unknown LQG variable {name!r}; known: {', '.join(known)}")
    x0 = np.array([np.log10(max(_get(start, n), 1e-300)) for n in spec.variables])
    lo, hi = np.array(spec.lower), np.array(spec.upper)
    if np.any(x0 < lo - 1e-12) or np.any(x0 > hi + 1e-12):
        bad = [n for n, x, a, b in zip(spec.variables, x0, lo, hi) if not a - 1e-12 <= x <= b + 1e-12]
        raise DesignError(f"the start lies outside the bounds of {', '.join(bad)} (log10 {x0.round(3).tolist()}, "
                          f"bounds {lo.tolist()} .. {hi.tolist()})")
    first = evaluate(start, data, spec)
    seen: dict[tuple, Point | None] = {tuple(np.round(x0, 12)): first}
    history: list[tuple[dict[str, float], float, dict[str, float]]] = [
        (dict(zip(spec.variables, x0.tolist())), first.objective, first.constraints)]
    scale = first.objective

    def point(x: np.ndarray) -> Point | None:
        key = tuple(np.round(x, 12))
        if key not in seen:
            w = _set(start, {n: float(10**v) for n, v in zip(spec.variables, x)})
            try:
                p: Point | None = evaluate(w, data, spec)
            except (DesignError, np.linalg.LinAlgError, ValueError):
                p = None  # a DARE without a solution: an infeasible point
            seen[key] = p
            history.append((dict(zip(spec.variables, np.asarray(x).tolist())),
                            float("inf") if p is None else p.objective, {} if p is None else p.constraints))
        return seen[key]

    # slacks scaled to O(1): 1 dB, 10 deg, 1 %TP of stroke, 1e-3 of spectral radius
    scales = {"gain_margin_db": 1.0, "phase_margin_deg": 10.0, "stroke_3sigma_track": 0.01, "stability": 1e-3}

    def objective(x: np.ndarray) -> float:
        p = point(x)
        return 1e3 if p is None else p.objective / scale

    def constraint(name: str) -> Callable[[np.ndarray], float]:
        def g(x: np.ndarray) -> float:
            p = point(x)
            return -1.0 if p is None else float(np.clip(p.constraints[name] / scales[name], -50, 50))
        return g

    cons = [{"type": "ineq", "fun": constraint(n)} for n in scales]
    cons += [{"type": "ineq", "fun": (lambda x, i=i: x[i] - lo[i])} for i in range(lo.size)]
    cons += [{"type": "ineq", "fun": (lambda x, i=i: hi[i] - x[i])} for i in range(hi.size)]
    # COBYLA needs n + 2 points for its first linear models
    res = minimize(objective, x0, method="COBYLA", constraints=cons,
                   options={"maxiter": max(spec.max_evaluations, x0.size + 2), "rhobeg": spec.step, "tol": 1e-3})
    feasible = [p for p in seen.values() if p is not None and p.feasible]
    best = min(feasible, key=lambda p: p.objective) if feasible else first
    return TuningResult(first, best, len(seen), tuple(history), str(res.message), time.perf_counter() - t0, spec)
