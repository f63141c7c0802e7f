"""Run one problem end to end: load, build, evaluate, write its outputs as a set."""

from __future__ import annotations

import copy
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from dualservo.build import Built, build
from dualservo.export import closed_loop_arrays, filters_document
from dualservo.firmware import c_header, mat_bytes
from dualservo.io import atomic_write_bytes, json_bytes, npz_bytes, write_set
from dualservo.problem import Problem, ProblemError, load_problem, parse_problem
from validation.quantisation import quantisation_effects, quantisation_key
from validation.report import plotly_js_path

__all__ = ["Outcome", "run_problem", "write_index", "as_written_problem"]


@dataclass
class Outcome:
    """What running a problem gave: exit status and a summary for stdout."""

    path: str
    name: str
    status: int  # 0 ok, 1 constraint failed, 2 bad input
    errors: list[str] = field(default_factory=list)
    summary: list[dict] = field(default_factory=list)


def _set_dotted(d: dict, key: str, value) -> None:
    parts = key.split(".")
    cur = d
    for p in parts[:-1]:
        if p not in cur or not isinstance(cur[p], dict):
            raise KeyError(key)
        cur = cur[p]
    if parts[-1] not in cur and not isinstance(cur, dict):
        raise KeyError(key)
    cur[parts[-1]] = value


def as_written_problem(problem: Problem, path: str) -> Problem:
    """The problem with its ``as_written`` values substituted (the report read literally)."""
    data = copy.deepcopy(problem.model_dump(by_alias=True, exclude_none=True))
    errors = []
    for key, value in problem.as_written.items():
        try:
            _set_dotted(data, key, value)
        except KeyError:
            errors.append((f"as_written.{key}", "no such key in the problem"))
    if errors:
        raise ProblemError(path, errors)
    data["as_written"] = {}
    return parse_problem(data, path)


def _seed_reproduction(built: Built, path: str, timings: dict, *, jobs: int, cache) -> tuple[dict, str, list[dict]]:
    from validation.seed_report import render_seed_report
    from validation.seed_study import seed_study

    aw_built = None
    aw_err = ""
    if built.problem.as_written:
        try:
            aw_built = build(as_written_problem(built.problem, path), path)
        except ProblemError as exc:
            aw_err = "The as-written design could not be built: " + "; ".join(f"{k}: {r}" for k, r in exc.errors)
    t = time.perf_counter()
    study = seed_study(built, aw_built, aw_err, jobs=jobs, cache=cache)
    timings["design"] = time.perf_counter() - t
    candidates = []
    summary = []
    for c in built.problem.candidates:
        lm = study.with_rdob[c.name]
        st = study.stability[c.name]
        rho = max(s.spectral_radius for s in st)
        cons = [{"name": "robust_stability", "value": rho, "limit": 1.0, "satisfied": rho < 1.0}]
        margins = {"vcm": lm.vcm.as_dict()}
        if lm.pzt is not None:
            margins["pzt"] = lm.pzt.as_dict()
        candidates.append({
            "name": c.name, "role": c.role, "closed_loop_stable": all(s.stable for s in st), "margins": margins,
            "metrics": _no_metrics(), "worst_case": _no_metrics(), "plants": len(st), "constraints": cons,
            "unstable_cases": [s.label for s in st if not s.stable],
        })
        summary.append({"candidate": c.name, "stable": all(s.stable for s in st), "constraints_held": rho < 1.0})
    result = {
        "seed_checks": [c.as_dict() for c in study.checks],
        "candidates": candidates,
        "reproduction": {
            "table2_reconstructed": {"vcm": study.table2.vcm.as_dict(),
                                     **({"pzt": study.table2.pzt.as_dict()} if study.table2.pzt else {})},
            "table2_as_written": None if study.as_written is None else {
                "vcm": study.as_written.vcm.as_dict(),
                **({"pzt": study.as_written.pzt.as_dict()} if study.as_written.pzt else {})},
            "as_written_spectral_radius": None if study.as_written_stability is None
            else study.as_written_stability.spectral_radius,
            "as_written_note": study.as_written_note,
        },
    }
    html_text = render_seed_report(built, study, timings)
    return result, html_text, summary


def _no_metrics() -> dict:
    """The metrics keys of result.json schema 1 for a problem that does not simulate."""
    return dict.fromkeys(
        ("nrpe_3sigma_pct", "rpe_pp_pct", "tpe_pp_pct", "pes_3sigma_pct", "pzt_stroke_peak_pct",
         "pzt_stroke_3sigma_pct", "pzt_saturated_samples")
    )


def run_problem(path: Path, out_dir: Path, *, jobs: int = 1, progress: bool = False, cache=None,
                quantisation: bool = True) -> Outcome:
    """Run one problem file; on bad input nothing of it is written. ``quantisation``
    False leaves out the fixed-point analysis of result.json (the exports stay)."""
    t0 = time.perf_counter()
    name = Path(path).stem
    try:
        problem = load_problem(path)
        built = build(problem, str(path))
    except ProblemError as exc:
        return Outcome(str(path), name, 2, exc.lines())
    timings: dict[str, float] = {}
    try:
        if problem.kind == "seed_reproduction":
            result, html_text, summary = _seed_reproduction(built, str(path), timings, jobs=jobs, cache=cache)
        else:
            from dualservo.studies import run_study

            result, html_text, summary = run_study(built, str(path), timings, jobs=jobs, progress=progress, cache=cache)
    except ProblemError as exc:
        return Outcome(str(path), name, 2, exc.lines())
    timings.setdefault("design", 0.0)
    timings.setdefault("validation", 0.0)
    extra_filters = result.pop("_extra_filters", None)
    filters = filters_document(built, extra_filters)
    if quantisation:
        t = time.perf_counter()
        limits = {c.name: c.limit for c in built.problem.constraints}
        q_args = dict(vcm_plant=built.vcm_plant, pzt_plant=built.pzt_plant, cases=built.cases, dt=built.dt,
                      period=built.problem.timing.sectors, baseline=built.baseline_name,
                      peak_sensitivity_limit_db=limits.get("peak_sensitivity_db"))
        if cache is None:
            result["quantisation"] = quantisation_effects(built.candidates, filters, **q_args)
        else:
            result["quantisation"] = cache.get_or_compute(
                quantisation_key(built.candidates, filters, **q_args),
                lambda: quantisation_effects(built.candidates, filters, **q_args))
        timings["quantisation"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    failed = any(not c["satisfied"] for cand in result["candidates"] for c in cand["constraints"])
    failed |= any(not c["pass"] for c in result.get("seed_checks", []))
    doc = {
        "schema": 1,
        "problem": name,
        "status": "constraint_failed" if failed else "ok",
        "sample_time_s": built.dt,
        **result,
        "timings_s": timings,
    }
    files = {
        "report.html": html_text.encode(),
        "closed_loops.npz": npz_bytes(closed_loop_arrays(built)),
        "filters.json": json_bytes(filters),
        "filters.mat": mat_bytes(filters, problem=name),
        "filters.h": c_header(filters, problem=name).encode(),
        "result.json": json_bytes(doc),
    }
    _ensure_plotly(out_dir)
    write_set(out_dir / name, files)
    return Outcome(str(path), name, 1 if failed else 0, [], summary)


def _ensure_plotly(out_dir: Path) -> None:
    target = out_dir / "plotly.min.js"
    src = plotly_js_path()
    if not target.exists() or target.stat().st_size != src.stat().st_size:
        out_dir.mkdir(parents=True, exist_ok=True)
        tmp = out_dir / ".plotly.min.js.tmp"
        shutil.copyfile(src, tmp)
        tmp.replace(target)


def write_index(out_dir: Path) -> None:
    """reports/index.html linking every problem report present in ``out_dir``."""
    import html as _html
    import json

    from validation.report import Page

    page = Page("dualservo reports", js_src="plotly.min.js")
    rows = []
    for res in sorted(out_dir.glob("*/result.json")):
        try:
            r = json.loads(res.read_text())
        except (OSError, ValueError):
            continue
        prob = res.parent.name
        n_checks = len(r.get("seed_checks", []))
        n_pass = sum(bool(c.get("pass")) for c in r.get("seed_checks", []))
        rows.append([f'<a href="{_html.escape(prob)}/report.html">{_html.escape(prob)}</a>', r.get("status", "?"),
                     len(r.get("candidates", [])), f"{n_pass}/{n_checks}" if n_checks else "-",
                     r.get("timings_s", {}).get("total")])
    page.text("Every problem's report; result.json, closed_loops.npz and filters.json sit beside each report.")
    page.table(["problem", "status", "candidates", "seed checks passing", "total time [s]"], rows)
    _ensure_plotly(out_dir)
    atomic_write_bytes(out_dir / "index.html", page.render().encode())
