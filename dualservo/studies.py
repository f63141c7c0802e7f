"""Problem kinds that judge candidates in the time domain: ``validation`` (the seed's
candidates, Figs. 17-18) and ``redesign`` (convex and refined candidates)."""

from __future__ import annotations

import time

import numpy as np

from design.plants import discretize
from dualservo.build import Built
from dualservo.progress import steps
from validation.cache import RunCache
from validation.stability import design_digest
from validation.study import CandidateEvaluation, evaluate_candidate, make_disturbances, seed_sweep
from validation.study_report import render_validation_report

__all__ = ["run_study", "candidate_constraints", "result_candidate", "summary_rows", "sweep_seeds"]


def candidate_constraints(built: Built, ev: CandidateEvaluation, extra: dict[str, float] | None = None) -> list[dict]:
    """The problem's constraints evaluated for one candidate (time-domain ones here,
    frequency-domain ones passed in ``extra`` by the design step)."""
    values = {"robust_stability": ev.max_spectral_radius}
    if ev.worst is not None:
        values["pzt_stroke_peak_pct"] = ev.worst.pzt_stroke_peak_pct
        values["pzt_stroke_3sigma_pct"] = ev.worst.pzt_stroke_3sigma_pct
    values.update(extra or {})
    out = []
    names = [c.name for c in built.problem.constraints]
    if "robust_stability" not in names:
        out.append({"name": "robust_stability", "value": values["robust_stability"], "limit": 1.0,
                    "satisfied": values["robust_stability"] < 1.0})
    for c in built.problem.constraints:
        v = values.get(c.name)
        if v is None:
            out.append({"name": c.name, "value": None, "limit": c.limit, "satisfied": False,
                        "note": "not evaluated: no stable simulation"})
            continue
        ok = v < c.limit if c.name == "robust_stability" else v <= c.limit
        out.append({"name": c.name, "value": v, "limit": c.limit, "satisfied": bool(ok)})
    return out


def _metrics_dict(m) -> dict:
    keys = ("nrpe_3sigma_pct", "rpe_pp_pct", "tpe_pp_pct", "pes_3sigma_pct", "pzt_stroke_peak_pct",
            "pzt_stroke_3sigma_pct", "pzt_saturated_samples")
    return dict.fromkeys(keys) if m is None else m.as_dict()


def result_candidate(name: str, role: str, ev: CandidateEvaluation, margins: dict, cons: list[dict]) -> dict:
    return {
        "name": name,
        "role": role,
        "closed_loop_stable": ev.stable,
        "margins": margins,
        "metrics": _metrics_dict(ev.nominal),
        "worst_case": _metrics_dict(ev.worst),
        "plants": len(ev.stability),
        "constraints": cons,
        "unstable_cases": ev.unstable_cases,
    }


def _margins(built: Built, cache: RunCache | None = None) -> dict[str, dict]:
    """Each candidate's loop margins on the nominal full-order plant."""
    pv = discretize(built.vcm_plant, built.dt)
    pm = discretize(built.pzt_plant, built.dt) if built.pzt_plant is not None else None
    out = {}
    for name, d in built.candidates.items():
        def compute(d=d):
            mv, mm = d.margins(pv, pm if d.dual_stage else None)
            return {"vcm": mv.as_dict(), **({"pzt": mm.as_dict()} if mm is not None else {})}

        key = ("margins", design_digest(d), built.vcm_plant, built.pzt_plant if d.dual_stage else None, built.dt)
        out[name] = compute() if cache is None else cache.get_or_compute(key, compute)
    return out


def run_study(built: Built, path: str, timings: dict, *, jobs: int = 1, progress: bool = False, cache=None):
    p = built.problem
    if p.kind == "redesign":
        from dualservo.redesign import run_redesign

        return run_redesign(built, path, timings, jobs=jobs, progress=progress, cache=cache)
    spec = p.validation
    period = p.timing.sectors
    dist = make_disturbances(spec, built.dt, period)
    t0 = time.perf_counter()
    margins = _margins(built, cache)
    timings["design"] = time.perf_counter() - t0
    evals: dict[str, CandidateEvaluation] = {}
    t = time.perf_counter()
    sim_seconds = 0.0
    for c in steps(p.candidates, "validation (candidates x plants)", enabled=progress):
        ev = evaluate_candidate(
            c.name, built.candidates[c.name], built.cases, dist, period=period,
            stroke_limit_track=spec.stroke_limit_track, saturate=spec.saturate, jobs=jobs, cache=cache,
        )
        sim_seconds += ev.sim_seconds
        evals[c.name] = ev
    timings["validation"] = time.perf_counter() - t
    timings["simulation_only"] = sim_seconds
    constraints = {name: candidate_constraints(built, ev) for name, ev in evals.items()}
    candidates = [result_candidate(c.name, c.role, evals[c.name], margins[c.name], constraints[c.name])
                  for c in p.candidates]
    figure_set = "rro" if set(spec.sources) == {"rro"} else "all"
    html_text = render_validation_report(
        p.title, p.description, evals, built.baseline_name, constraints=constraints, margins=margins,
        spectrum_max_hz=spec.spectrum_max_hz, figure_set=figure_set, timings=timings,
        stroke_limit_track=spec.stroke_limit_track,
    )
    summary = summary_rows(candidates)
    result = {"candidates": candidates, "plants": len(built.cases),
              "samples_simulated": sum(ev.samples for ev in evals.values())}
    sweep = sweep_seeds(built, evals, jobs=jobs, timings=timings)
    if sweep:
        result["seed_sweep"] = sweep
    return result, html_text, summary


def summary_rows(candidates: list[dict]) -> list[dict]:
    """The CLI's summary table rows: each candidate's worst case and whether its constraints hold."""
    return [{"candidate": c["name"], "pes_3sigma_pct": c["worst_case"]["pes_3sigma_pct"],
             "rpe_pp_pct": c["worst_case"]["rpe_pp_pct"], "pzt_stroke_peak_pct": c["worst_case"]["pzt_stroke_peak_pct"],
             "constraints_held": all(x["satisfied"] for x in c["constraints"])} for c in candidates]


def sweep_seeds(built: Built, evals: dict[str, CandidateEvaluation], *, jobs: int, timings: dict) -> dict:
    """``validation.extra_seeds``: each candidate on each further disturbance seed, and
    the spread of its worst-case PES3σ and RPEpp over all seeds (the problem's included)."""
    spec = built.problem.validation
    if not spec.extra_seeds:
        return {}
    t = time.perf_counter()
    out = {}
    for name, ev in evals.items():
        runs = seed_sweep(ev, built.candidates[name], built.cases, spec, built.dt, built.problem.timing.sectors,
                          jobs=jobs)
        first = {"seed": spec.seed, "nominal": None if ev.nominal is None else ev.nominal.as_dict(),
                 "worst_case": None if ev.worst is None else ev.worst.as_dict(), "diverged": 0}
        runs = [first] + runs
        worst = [r["worst_case"]["pes_3sigma_pct"] for r in runs if r["worst_case"]]
        rpe = [r["worst_case"]["rpe_pp_pct"] for r in runs if r["worst_case"]]
        out[name] = {"runs": runs, "worst_pes_3sigma_pct": {"min": min(worst, default=None), "max": max(worst, default=None),
                                                           "mean": float(np.mean(worst)) if worst else None},
                     "worst_rpe_pp_pct": {"min": min(rpe, default=None), "max": max(rpe, default=None)}}
    timings["seed_sweep"] = time.perf_counter() - t
    return out

