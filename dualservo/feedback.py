"""Problem kind ``feedback``: the feedback controllers redesigned as one MIMO discrete
LQG whose weights are optimised over the plant set (:mod:`design.feedback`,
:mod:`design.feedback_tuning`), reduced by balanced truncation, with the problem's
RDOBs on top; every candidate then judged on the whole plant set.

The shell's part: the problem's values into the design layer's objects, the
disturbance model (:mod:`validation.bounds`, :mod:`validation.spectral`), design errors
into ``error: FILE: KEY: reason``, and the result record.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from dualservo.build import Built
from dualservo.design.dualstage import DualStageDesign
from dualservo.design.errors import DesignError
from dualservo.design.feedback import ControlWeight, LqgWeights, closed_loop_truncation, with_harmonics
from dualservo.design.feedback_tuning import (
    Point,
    PredictionData,
    TuningResult,
    TuningSpec,
    closed_loop_radius,
    evaluate,
    predict,
    residual_harmonics,
    tune,
)
from dualservo.design.grids import variance_grid
from dualservo.design.margin_set import MarginRequirement, margin_set
from dualservo.design.plants import discretize
from dualservo.problem import ProblemError
from dualservo.studies import KindResult, judge_candidates, simulated_result
from dualservo.validation.bounds import benchmark_generalized_plant, nrro_h2_limit
from dualservo.validation.cache import RunCache
from dualservo.validation.judge import published_comparison, summary_rows
from dualservo.validation.spectral import nrro_weight, rro_harmonic_power
from dualservo.validation.study_report import render_validation_report

__all__ = ["run_feedback", "start_weights", "prediction_data"]


def start_weights(built: Built) -> LqgWeights:
    """The problem's ``[feedback]`` start as the design layer takes it."""
    fb = built.problem.feedback
    assert fb is not None
    return LqgWeights(fb.rho_vcm, fb.rho_pzt, fb.noise_inflation, fb.vcm_input_noise_A, fb.pzt_input_noise_V,
                      tuple(ControlWeight(w.actuator, w.shape, w.freq_hz, w.rho, w.damping) for w in fb.shaping))


def prediction_data(built: Built) -> PredictionData:
    """The plant set, the disturbance spectra on the variance grid and the NRRO design
    model of ``built``'s problem (no harmonics modelled yet)."""
    p, fb = built.problem, built.problem.feedback
    assert fb is not None and built.pzt_plant is not None and built.pzt_nominal is not None
    dt, N = built.dt, p.timing.sectors
    model = built.disturbances
    assert model is not None
    pv, pm = discretize(built.vcm_plant, dt), discretize(built.pzt_plant, dt)
    k, power = rro_harmonic_power(model, N)
    f = variance_grid(dt, N, n_base=fb.grid_points, per_harmonic=fb.grid_points_per_harmonic)
    f = f[f > 0]
    # nrro_weight is linear in |P_v|^2 (the force enters through it)
    out = nrro_weight(f, np.zeros(f.size), model, dt)
    force = nrro_weight(f, np.ones(f.size), model, dt) - out
    base = next(c for c in p.candidates if c.source == "feedback" or c.source == "feedback_reduced")
    return PredictionData(benchmark_generalized_plant(pv, pm, model), dt, built.cases, f, out, force, k / (N * dt),
                          power, built.pzt_nominal, built.vcm_dob if base.vcm_rdob else None,
                          built.pzt_dob if base.pzt_rdob else None)


def _error(path: str, exc: Exception) -> ProblemError:
    return ProblemError(path, [("feedback", str(exc))])


def _infeasible(path: str, key: str, pt: Point, spec: TuningSpec, what: str) -> ProblemError:
    """No point met the constraints: which constraints, on which cases (the best point's)."""
    short = [f"{name} short by {-v:.3g}" for name, v in pt.constraints.items() if v < 0]
    cases = [str(v) for v in pt.margins.violations(spec.requirement)[:4]]
    unstable = [pt.margins.cases[i].label for i in np.nonzero(pt.spectral_radius >= 1)[0][:4]]
    parts = short + (["e.g. " + "; ".join(cases)] if cases else []) + (
        [f"unstable on {', '.join(unstable)}"] if unstable else [])
    return ProblemError(path, [(key, f"{what}: no point met every constraint: " + "; ".join(parts))])


def run_feedback(built: Built, path: str, timings: dict, *, jobs: int = 1, progress: bool = False,
                 cache: RunCache | None = None) -> KindResult:
    """Kind ``feedback``: the MIMO LQG designed (and its weights optimised), reduced,
    and every candidate judged on the plant set.

    Raises
    ------
    ProblemError
        The start cannot be designed (a DARE without a solution); no point met every
        constraint (the constraints short and the cases named), at full order or at the
        firmware order.
    """
    p = built.problem
    fb = p.feedback
    assert fb is not None
    t0 = time.perf_counter()
    try:
        start = start_weights(built)
        data = prediction_data(built)
        model = built.disturbances
        assert model is not None
        h2 = nrro_h2_limit(discretize(built.vcm_plant, built.dt), discretize(built.pzt_plant, built.dt), model)
        spec = TuningSpec(tuple(fb.optimise), tuple(fb.lower), tuple(fb.upper),
                          MarginRequirement(fb.gain_margin_db, fb.phase_margin_deg),
                          p.validation.stroke_limit_track, fb.objective, fb.max_evaluations, fb.step)
        modelled = np.zeros(0, int)
        if fb.model_harmonics:
            first = evaluate(start, data, spec)
            modelled = residual_harmonics(first.design, data, fb.model_harmonics)
            data = replace(data, design_plant=with_harmonics(
                data.design_plant, data.harmonics_hz[modelled], data.rro_power[modelled], built.dt,
                bandwidth_hz=fb.harmonic_bandwidth_hz), _cache={})
        result: TuningResult | None = None
        if fb.optimise:
            result = tune(start, data, spec)
            best = result.best
        else:
            best = evaluate(start, data, spec)
        if not best.feasible:
            raise _infeasible(path, "feedback.optimise" if fb.optimise else "feedback", best, spec,
                              f"{result.evaluations} points evaluated" if result is not None else "the start")
        timings["tuning"] = time.perf_counter() - t0
        t = time.perf_counter()
        reductions = [_reduction(best, data, spec, order) for order in fb.reduction_orders]
        reduced_result: TuningResult | None = None
        reduced: Point | None = None
        if fb.firmware_order is not None:
            # the implementable controller optimised at its own order, from the full order's optimum
            rspec = replace(spec, order=fb.firmware_order, max_evaluations=fb.reduced_max_evaluations,
                            step=spec.step / 3)
            if fb.optimise:
                reduced_result = tune(best.weights, data, rspec)
                reduced = reduced_result.best
            else:
                reduced = evaluate(best.weights, data, rspec)
            if not reduced.feasible:
                raise _infeasible(path, "feedback.firmware_order", reduced, rspec,
                                  f"at order {fb.firmware_order}")
        timings["reduction"] = time.perf_counter() - t
    except DesignError as exc:
        raise _error(path, exc) from None
    designs: dict[str, DualStageDesign] = {}
    for c in p.candidates:
        if c.source == "feedback":
            designs[c.name] = data.design(best.lqg, name=c.name)
        elif c.source == "feedback_reduced":
            assert reduced is not None
            designs[c.name] = data.design(reduced.lqg, name=c.name, controller=reduced.controller)
        else:
            designs[c.name] = built.candidates[c.name]
    timings["design"] = time.perf_counter() - t0
    judged = judge_candidates(built, designs, timings, jobs=jobs, progress=progress, cache=cache)
    for cand in judged.candidates:
        nrpe = cand["metrics"]["nrpe_3sigma_pct"]
        cand["gap_to_h2_limit_pct"] = None if nrpe is None else nrpe - h2.three_sigma_pct
    record = {
        "h2_limit": {"nrpe_3sigma_pct": h2.three_sigma_pct, "rho": h2.rho},
        "start": _point_record(result.start if result is not None else best),
        "best": _point_record(best),
        "optimiser": None if result is None else {
            "method": "COBYLA (scipy.optimize.minimize; Powell 1994)", "status": result.status,
            "evaluations": result.evaluations, "feasible": result.feasible, "seconds": result.seconds,
            "variables": list(fb.optimise), "lower": list(fb.lower), "upper": list(fb.upper),
            "history": [{"log10": x, "objective_pes_3sigma_pct": float(300 * np.sqrt(obj)) if np.isfinite(obj)
                         else None, "slacks": cons} for x, obj, cons in result.history],
        },
        "reduced": None if reduced is None else {
            **_point_record(reduced), "order": reduced.controller.nstates,
            "reduction": "closed-loop weighted balanced truncation (Enns 1984) of each point's LQG",
            "optimiser": None if reduced_result is None else {
                "status": reduced_result.status, "evaluations": reduced_result.evaluations,
                "feasible": reduced_result.feasible, "seconds": reduced_result.seconds}},
        "modelled_harmonics": (modelled + 1).tolist(),
        "controller_order": best.lqg.order,
        "reductions": reductions,
        "grid_points": int(data.f_hz.size),
    }
    published = published_comparison(p.published, judged.candidates)
    html_text = render_validation_report(
        p.title, p.description, judged.evals, built.baseline_name, constraints=judged.constraints,
        margins={k: m.as_dict() for k, m in judged.margins.items()}, spectrum_max_hz=p.validation.spectrum_max_hz,
        figure_set="all", timings=timings, stroke_limit_track=p.validation.stroke_limit_track, published=published,
    )
    out = simulated_result(built, designs, judged, timings, jobs=jobs)
    out["bounds"] = {"nrpe_3sigma_pct": h2.three_sigma_pct}
    out["feedback"] = record
    if published:
        out["published"] = published
    return KindResult(out, html_text, summary_rows(judged.candidates), designs)


def _point_record(pt: Point) -> dict:
    worst = int(np.argmax(pt.pes_variance))
    return {
        "weights": pt.weights.as_dict(),
        "feasible": pt.feasible,
        "slacks": pt.constraints,
        "predicted_nominal_pes_3sigma_pct": pt.pes_3sigma_pct(0),
        "predicted_nominal_nrpe_3sigma_pct": pt.nrro_3sigma_pct(0),
        "predicted_worst_pes_3sigma_pct": pt.pes_3sigma_pct(worst),
        "predicted_worst_case": pt.margins.cases[worst].label,
        "predicted_pzt_stroke_3sigma_pct": float(100 * np.max(pt.stroke_3sigma_track)),
        "worst_margins": pt.margins.worst_margins(),
        "spectral_radius_without_rdob": float(np.max(pt.spectral_radius)),
    }


def _reduction(best: Point, data: PredictionData, spec: TuningSpec, order: int) -> dict:
    """One closed-loop weighted truncation of the optimised full-order controller (its
    weights kept): Enns' error measure, the predicted NRPE3σ and PES3σ on the nominal
    plant and the NRPE cost, stability and the margins' slack on every case."""
    if order >= best.lqg.order:
        return {"order": order, "note": f"not below the controller's order {best.lqg.order}"}
    pv, pm = data.discrete_plants()[0]
    try:
        red = closed_loop_truncation(best.lqg.controller, pv, pm, order)
    except DesignError as exc:
        return {"order": order, "note": str(exc)}
    d = data.design(best.lqg, controller=red.system)
    radius = closed_loop_radius(data.discrete_plants(), red.system)
    pes, nrro, stroke = predict(d, data)
    ms = margin_set(d, data.cases, data.dt)
    return {
        "order": order, "enns_error": red.error_bound,
        "stable_without_rdob": bool(np.max(radius) < 1), "spectral_radius_without_rdob": float(np.max(radius)),
        "predicted_nominal_nrpe_3sigma_pct": float(300 * np.sqrt(nrro[0])),
        "predicted_nominal_pes_3sigma_pct": float(300 * np.sqrt(pes[0])),
        "nrpe_cost_pct": float(300 * np.sqrt(nrro[0]) - best.nrro_3sigma_pct(0)),
        "margin_slack": ms.shortfall(spec.requirement),
    }
