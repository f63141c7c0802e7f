"""Problem kinds ``seed_reproduction`` and ``validation``, and the judging every kind
that simulates shares: from a built problem to result.json's candidates and the report.

The computing is in :mod:`validation` (:mod:`validation.judge`, :mod:`validation.study`,
:mod:`validation.seed_study`); this module passes the problem's values down and
assembles what the pipeline writes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from dualservo.build import Built, build
from dualservo.design.dualstage import DualStageDesign
from dualservo.problem import ProblemError, as_written_problem
from dualservo.progress import steps
from dualservo.validation.cache import RunCache
from dualservo.validation.judge import (
    LoopMargins,
    candidate_constraints,
    candidate_margins,
    candidate_record,
    published_comparison,
    summary_rows,
)
from dualservo.validation.margin_checks import plant_set_checks, worst_margins
from dualservo.validation.sampled_data import SampledDataModel, protocol_record
from dualservo.validation.seed_report import render_seed_report
from dualservo.validation.seed_study import AsWritten, seed_study
from dualservo.validation.study import (
    CandidateEvaluation,
    evaluate_candidate,
    make_disturbances,
    seed_sweep_record,
)
from dualservo.validation.study_report import render_validation_report

__all__ = ["KindResult", "Judged", "judge_candidates", "run_study", "run_seed_reproduction"]


@dataclass(frozen=True)
class KindResult:
    """What a problem kind gives the pipeline: result.json's kind-specific part, the
    report, the CLI's summary rows, and the designs of the candidates as judged (the
    exports are written from these)."""

    result: dict
    html: str
    summary: list[dict]
    designs: dict[str, DualStageDesign]


@dataclass(frozen=True)
class Judged:
    """Every candidate simulated and judged: evaluations, margins, constraints, records."""

    evals: dict[str, CandidateEvaluation]
    margins: dict[str, LoopMargins]
    constraints: dict[str, list[dict]]
    candidates: list[dict]


def judge_candidates(built: Built, designs: dict[str, DualStageDesign], timings: dict, *,
                     frequency_values: dict[str, dict[str, float]] | None = None, jobs: int = 1,
                     progress: bool = False, cache: RunCache | None = None) -> Judged:
    """Margins, time-domain evaluation on the plant set and constraints of every
    candidate of ``built``'s problem, with ``designs`` as the candidates' designs;
    ``frequency_values`` the frequency-domain constraint values by candidate."""
    p = built.problem
    spec = p.validation
    t = time.perf_counter()
    margins = candidate_margins(designs, built.vcm_plant, built.pzt_plant, built.dt, cache)
    timings["margins"] = time.perf_counter() - t
    dist = make_disturbances(built.disturbances, spec.revolutions, built.dt, p.timing.sectors)
    evals: dict[str, CandidateEvaluation] = {}
    t = time.perf_counter()
    for c in steps(p.candidates, "validation (candidates x plants)", enabled=progress):
        evals[c.name] = evaluate_candidate(
            c.name, designs[c.name], built.cases, dist, period=p.timing.sectors,
            stroke_limit_track=spec.stroke_limit_track, saturate=spec.saturate, jobs=jobs, cache=cache,
            track_pitch_nm=p.drive.track_pitch_nm,
        )
    timings["validation"] = time.perf_counter() - t
    timings["simulation_only"] = sum(ev.sim_seconds for ev in evals.values())
    limits = [(c.name, c.limit) for c in p.constraints]
    extra = frequency_values or {}
    constraints = {name: candidate_constraints(limits, ev, extra.get(name)) for name, ev in evals.items()}
    t = time.perf_counter()
    simulated = {name: {k: m.nrpe_3sigma_pct for k, m in ev.metrics.items()} for name, ev in evals.items()}
    checks = plant_set_checks(designs, built.cases, built.dt, built.disturbances, p.timing.sectors, simulated,
                              cache=cache)
    timings["plant_set_checks"] = time.perf_counter() - t
    candidates = [candidate_record(c.name, c.role, evals[c.name], margins[c.name], constraints[c.name],
                                   worst_margins=checks[c.name][0], flags=checks[c.name][1])
                  for c in p.candidates]
    return Judged(evals, margins, constraints, candidates)


def simulated_result(built: Built, designs: dict[str, DualStageDesign], judged: Judged, timings: dict, *,
                     jobs: int) -> dict:
    """result.json's candidates, plant count, samples simulated and, with
    ``validation.extra_seeds``, the seed sweep."""
    spec = built.problem.validation
    result = {"candidates": judged.candidates, "plants": len(built.cases),
              "samples_simulated": sum(ev.samples for ev in judged.evals.values())}
    if isinstance(built.disturbances, SampledDataModel):
        result["protocol"] = protocol_record(built.disturbances, built.dt, built.problem.timing.sectors)
    if spec.extra_seeds:
        t = time.perf_counter()
        result["seed_sweep"] = {
            name: seed_sweep_record(ev, designs[name], built.cases, spec, built.dt, built.problem.timing.sectors,
                                    disturbances=built.disturbances, jobs=jobs) for name, ev in judged.evals.items()}
        timings["seed_sweep"] = time.perf_counter() - t
    return result


def run_study(built: Built, path: str, timings: dict, *, jobs: int = 1, progress: bool = False,
              cache: RunCache | None = None) -> KindResult:
    """Kind ``validation``: the problem's candidates judged on its plant set (the seed's
    configurations, Figs. 17-18)."""
    p = built.problem
    designs = dict(built.candidates)
    judged = judge_candidates(built, designs, timings, jobs=jobs, progress=progress, cache=cache)
    timings["design"] = timings["margins"]
    published = published_comparison(p.published, judged.candidates, judged.evals)
    spec = p.validation
    html_text = render_validation_report(
        p.title, p.description, judged.evals, built.baseline_name, constraints=judged.constraints,
        margins={k: m.as_dict() for k, m in judged.margins.items()}, spectrum_max_hz=spec.spectrum_max_hz,
        figure_set="rro" if set(spec.sources) == {"rro"} else "all", timings=timings,
        stroke_limit_track=spec.stroke_limit_track, seed_claims=spec.report_claims, published=published,
    )
    result = simulated_result(built, designs, judged, timings, jobs=jobs)
    if published:
        result["published"] = published
    return KindResult(result, html_text, summary_rows(judged.candidates), designs)


def run_seed_reproduction(built: Built, path: str, timings: dict, *, jobs: int = 1, progress: bool = False,
                          cache: RunCache | None = None) -> KindResult:
    """Kind ``seed_reproduction``: Table 2 and every printed number, for the
    reconstruction and for the report read literally, and stability on the plant set."""
    p = built.problem
    aw, aw_err = None, ""
    if p.as_written:
        try:
            b = build(as_written_problem(p, path), path)
            aw = AsWritten(b.candidates[b.baseline_name], b.vcm_plant, b.pzt_plant, b.cases[0])
        except ProblemError as exc:
            aw_err = "The as-written design could not be built: " + "; ".join(f"{k}: {r}" for k, r in exc.errors)
    t = time.perf_counter()
    study = seed_study(
        dict(built.candidates), built.baseline_name, vcm_plant=built.vcm_plant, pzt_plant=built.pzt_plant,
        vcm_nominal=built.vcm_nominal, vcm_controller=built.vcm_controller, pzt_controller=built.pzt_controller,
        cases=built.cases, dt=built.dt, rpm=p.timing.rpm, sectors=p.timing.sectors,
        rdob_alpha=p.design.vcm_rdob.alpha if p.design.vcm_rdob is not None else 0.999,
        as_written=aw, as_written_error=aw_err, jobs=jobs, cache=cache,
    )
    timings["design"] = time.perf_counter() - t
    candidates, summary = [], []
    for c in p.candidates:
        ev = CandidateEvaluation(c.name, study.stability[c.name])  # stability only: nothing simulated
        cons = candidate_constraints([], ev)
        candidates.append(candidate_record(c.name, c.role, ev, study.with_rdob[c.name], cons,
                                           worst_margins=worst_margins(built.candidates[c.name], built.cases,
                                                                       built.dt)))
        summary.append({"candidate": c.name, "stable": ev.stable, "constraints_held": cons[0]["satisfied"]})
    result = {
        "seed_checks": [c.as_dict() for c in study.checks],
        "candidates": candidates,
        "reproduction": {
            "table2_reconstructed": study.table2.as_dict(),
            "table2_as_written": None if study.as_written is None else study.as_written.as_dict(),
            "as_written_spectral_radius": None if study.as_written_stability is None
            else study.as_written_stability.spectral_radius,
            "as_written_note": study.as_written_note,
        },
    }
    html_text = render_seed_report(p.title, p.description, p.assumptions, built.dt, study, timings)
    return KindResult(result, html_text, summary, dict(built.candidates))
