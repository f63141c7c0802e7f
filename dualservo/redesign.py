"""Problem kind ``redesign``: the RDOB numerators (VCM-loop Q, PZT band shaping)
redesigned by :mod:`design.passes` around the problem's baseline (for the bundled
problems the robust reconstruction of the report's design), optionally refined to
low-order IIR filters, then every candidate judged against the baseline on the whole
plant set (:mod:`validation.judge`).

The shell's part: the problem's values into :class:`design.passes.RedesignSettings`
and :class:`design.convex.QLimits`, the disturbance data from :mod:`validation.spectral`,
design errors into ``error: FILE: KEY: reason``, and the result record.
"""

from __future__ import annotations

import time

import numpy as np

from dualservo.build import Built
from dualservo.design.convex import QLimits
from dualservo.design.dualstage import DualStageDesign
from dualservo.design.errors import InfeasibleError, SolverError
from dualservo.design.grids import harmonic_grid
from dualservo.design.passes import (
    LimitBrokenError,
    LoopRefinement,
    LoopStep,
    RedesignData,
    RedesignSettings,
    convex_redesign,
    redesign_data,
    refine_design,
)
from dualservo.design.plants import PlantCase, discretize
from dualservo.problem import Problem, ProblemError
from dualservo.studies import KindResult, judge_candidates, simulated_result
from dualservo.validation.bounds import NrroH2Limit, nrro_h2_limit
from dualservo.validation.cache import RunCache
from dualservo.validation.judge import (
    baseline_ratios,
    bode_integral,
    frequency_checks,
    published_comparison,
    summary_rows,
)
from dualservo.validation.redesign_report import redesign_sections
from dualservo.validation.sampled_data import SampledDataModel
from dualservo.validation.sampled_data_lifted import SampledDataH2Limit, pes_nrro_weight, sampled_data_h2_limit
from dualservo.validation.spectral import nrro_weight, rro_harmonic_power
from dualservo.validation.stability import design_digest
from dualservo.validation.study_report import render_validation_report

__all__ = ["run_redesign", "redesign_settings", "problem_limits", "redesign_inputs"]


def redesign_settings(problem: Problem) -> RedesignSettings:
    """The problem's ``[redesign]`` section as the design layer takes it."""
    r = problem.redesign
    return RedesignSettings(
        loops=tuple(r.loops), objective=r.objective, worst_plants=r.worst_plants, vcm_half_taps=r.vcm_half_taps,
        pzt_half_taps=r.pzt_half_taps, low_band_hz=r.low_band_hz, solver=r.solver, sweeps=r.sweeps,
        solve_approximation=r.solve_approximation,
        refine_loops=None if r.refine_loops is None else tuple(r.refine_loops),
        refine_order=r.refine_order, refine_max_iter=r.refine_max_iter, refine_pole_radius=r.refine_pole_radius,
    )


def problem_limits(problem: Problem) -> QLimits:
    """The problem's constraints that the convex problems impose, by their CONTRACT names."""
    stated = {c.name: c.limit for c in problem.constraints}
    return QLimits(**{k: stated.get(k) for k in QLimits.NAMES})


def redesign_inputs(built: Built) -> RedesignData:
    """Grid, plant set, NRRO weights, RRO power and limits of ``built``'s redesign."""
    p, r = built.problem, built.problem.redesign
    dt, N = built.dt, p.timing.sectors
    model = built.disturbances
    stated = {c.name: c.limit for c in p.constraints}
    if isinstance(model, SampledDataModel):
        # The PES-instant variance of the lifted model; the RRO is in the PES only (the head
        # position sees it through 1 - S, which the objective cannot hold): left out of it.
        k, power = np.arange(1, (N + 1) // 2), np.zeros((N + 1) // 2 - 1)
        nominal = _nominal_case(built)
        cached: dict[bytes, np.ndarray] = {}

        def weight(f: np.ndarray, pv_f: np.ndarray) -> np.ndarray:
            # every plant gets the nominal's disturbance spectrum (its VCM-input part
            # differs with the VCM); computed once for the grid
            key = np.asarray(f, float).tobytes()
            if key not in cached:
                cached[key] = pes_nrro_weight(nominal, model, dt, f)
            return cached[key]
    else:
        k, power = rro_harmonic_power(model, N)

        def weight(f: np.ndarray, pv_f: np.ndarray) -> np.ndarray:
            return nrro_weight(f, pv_f, model, dt)
    return redesign_data(
        built.candidates[built.baseline_name],
        discretize(built.vcm_plant, dt),
        discretize(built.pzt_plant, dt) if built.pzt_plant is not None else None,
        [(discretize(c.vcm, dt), None if c.pzt is None else discretize(c.pzt, dt)) for c in built.cases],
        harmonic_grid(dt, N, n_log=r.grid_log_points, per_harmonic=r.grid_points_per_harmonic,
                      halfwidth_hz=r.grid_halfwidth_hz),
        harmonics_hz=k / (N * dt), rro_power=power, nrro_weight=weight,
        limits=problem_limits(p), gamma=stated.get("mismatch_bound", r.mismatch_gamma), vcm_gamma=r.vcm_mismatch_gamma,
    )


def _nominal_case(built: Built) -> PlantCase:
    """The nominal plants (the drive's, unvaried) as a case of the sampled-data model."""
    return PlantCase("nominal", built.vcm_plant, built.pzt_plant)


def _design_error(path: str, exc: Exception) -> ProblemError:
    """A design error as the CLI reports it, keyed to what the user can change."""
    if isinstance(exc, InfeasibleError):
        return ProblemError(path, [("constraints", f"{exc}; constraints involved: {', '.join(exc.constraints)}")])
    if isinstance(exc, SolverError):
        return ProblemError(path, [("redesign.solver", f"{exc} (status {exc.status})")])
    return ProblemError(path, [("constraints", str(exc))])


def run_redesign(built: Built, path: str, timings: dict, *, jobs: int = 1, progress: bool = False,
                 cache: RunCache | None = None) -> KindResult:
    """Kind ``redesign``: the convex redesign (and refinement) of the baseline's RDOB
    numerators, then every candidate judged on the plant set.

    Raises
    ------
    ProblemError
        A loop's problem is infeasible (the constraints named), a solve ends unusable,
        or a pass breaks a limit on the exact sensitivity.
    """
    p = built.problem
    settings = redesign_settings(p)
    t0 = time.perf_counter()
    data = redesign_inputs(built)
    base_name = built.baseline_name
    base = built.candidates[base_name]
    if isinstance(built.disturbances, SampledDataModel):
        h2: NrroH2Limit = sampled_data_h2_limit(_nominal_case(built), built.disturbances, built.dt)
    else:
        h2 = nrro_h2_limit(data.pv, data.pm if base.dual_stage else None, built.disturbances)
    names = {src: next((c.name for c in p.candidates if c.source == src), src) for src in ("convex", "refined")}
    try:
        convex, steps = convex_redesign(data, settings, base, names["convex"])
        t_convex = time.perf_counter() - t0
        refined, refinements = None, []
        if p.redesign.refine:
            t = time.perf_counter()
            refined, refinements = refine_design(data, settings, convex, base, names["refined"])
            timings["refinement"] = time.perf_counter() - t
    except (InfeasibleError, SolverError, LimitBrokenError) as exc:
        raise _design_error(path, exc) from None
    designs: dict[str, DualStageDesign] = {
        c.name: {"design": built.candidates[c.name], "convex": convex, "refined": refined}[c.source]
        for c in p.candidates}
    # the checks once a distinct design (a refined loop that fell back to its convex FIR
    # is the convex design again)
    digests = {name: design_digest(d) for name, d in designs.items()}
    checks: dict[str, tuple[dict, dict]] = {}
    for name, d in designs.items():
        if digests[name] not in checks:
            checks[digests[name]] = (frequency_checks(data, settings, d, base, period=p.timing.sectors),
                                     bode_integral(data, d, base, (settings.low_band_hz, 3600.0),
                                                   period=p.timing.sectors))
    freq = {name: checks[key][0] for name, key in digests.items()}
    bode = {name: checks[key][1] for name, key in digests.items()}
    timings["design"] = time.perf_counter() - t0
    timings["convex"] = t_convex
    judged = judge_candidates(built, designs, timings, frequency_values=freq, jobs=jobs, progress=progress,
                              cache=cache)
    for cand in judged.candidates:
        nrpe = cand["metrics"]["nrpe_3sigma_pct"]
        cand["gap_to_h2_limit_pct"] = None if nrpe is None else nrpe - h2.three_sigma_pct
        cand["bode_integral"] = bode[cand["name"]]
    record = {
        "h2_limit": {"nrpe_3sigma_pct": h2.three_sigma_pct, "rho": h2.rho,
                     "plant": "dual stage" if base.dual_stage else "VCM alone",
                     "exact": h2.exact, "left_out": list(h2.left_out), "note": h2.note},
        "convex": [_step_record(s) for s in steps],
        "refined": [_refine_record(x) for x in refinements],
        "grid_points": int(data.f.size),
        "targets": [] if p.redesign.targets is None else baseline_ratios(
            judged.candidates, base_name, **p.redesign.targets.model_dump()),
        # as stated (the convex problems solve them backed off)
        "limits": dict(problem_limits(p).items()),
    }
    nrpe = {c["name"]: c["metrics"]["nrpe_3sigma_pct"] for c in judged.candidates}
    published = published_comparison(p.published, judged.candidates, judged.evals)
    sections = redesign_sections(data, settings, designs, base_name, bode, h2, record, nrpe)
    html_text = render_validation_report(
        p.title, p.description, judged.evals, base_name, constraints=judged.constraints,
        margins={k: m.as_dict() for k, m in judged.margins.items()}, spectrum_max_hz=p.validation.spectrum_max_hz,
        figure_set="all", timings=timings, stroke_limit_track=p.validation.stroke_limit_track, extra_sections=sections,
        published=published,
    )
    result = simulated_result(built, designs, judged, timings, jobs=jobs)
    result["bounds"] = {"nrpe_3sigma_pct": h2.three_sigma_pct}
    if isinstance(h2, SampledDataH2Limit):
        result["bounds"]["head_position_3sigma_pct"] = h2.head_position_3sigma_pct
        record["h2_limit"]["head_position_3sigma_pct"] = h2.head_position_3sigma_pct
    result["redesign"] = record
    if published:
        result["published"] = published
    return KindResult(result, html_text, summary_rows(judged.candidates), designs)


def _pct3(var: float) -> float:
    return float(300 * np.sqrt(max(var, 0.0)))


def _step_record(s: LoopStep) -> dict:
    res = s.result
    return {
        "loop": s.loop, "sweep": s.sweep, "status": res.status, "solver": res.solver, "solve_time_s": res.solve_time_s,
        "iterations": res.iterations, "passes": s.passes, "note": s.note, "taps": int(res.taps.size),
        "predicted_pes_3sigma_pct": _pct3(s.exact["pes_variance"]),
        "predicted_worst_pes_3sigma_pct": _pct3(s.exact["pes_variance_worst"]) if "pes_variance_worst" in s.exact
        else None,
        "start_worst_pes_3sigma_pct": _pct3(s.start["pes_variance_worst"]) if "pes_variance_worst" in s.start
        else None,
        "predicted_pes_3sigma_pct_under_31": None if s.approx is None else _pct3(s.approx["pes_variance"]),
        "start_pes_3sigma_pct": _pct3(s.start["pes_variance"]),
        "exact": s.exact, "start": s.start,
    }


def _refine_record(x: LoopRefinement) -> dict:
    res = x.result
    return {
        "loop": x.loop, "order": res.numerator.order, "ipopt_status": res.status, "accepted": res.accepted,
        "start_feasible": res.start_feasible,
        "numerator_used": "refined IIR" if res.feasible else "convex FIR (no feasible IIR found)",
        "iterations": res.iterations, "solve_time_s": res.solve_time_s, "objective": res.objective,
        "start_objective": res.start_objective, "convex_objective": res.convex_objective,
        "sos": res.numerator.sos.tolist(), "achieved": res.achieved,
    }
