"""Run one problem end to end: load, build, evaluate, write its outputs as a set."""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path

from dualservo.build import Built, build
from dualservo.drive_disturbances import NSS_DISTURBANCES
from dualservo.export import closed_loop_arrays, filters_document
from dualservo.feedback import run_feedback
from dualservo.firmware import c_header, mat_bytes
from dualservo.io import atomic_write_bytes, json_bytes, npz_bytes, write_set
from dualservo.problem import ProblemError, load_problem, read_problem_data
from dualservo.redesign import run_redesign
from dualservo.reuse import MARKER, inputs_digest, marker_bytes, reusable
from dualservo.studies import KindResult, run_seed_reproduction, run_study
from dualservo.validation.disturbances import DisturbanceModel, generate
from dualservo.validation.quantisation import quantisation_effects, quantisation_key
from dualservo.validation.quantisation_report import with_quantisation
from dualservo.validation.quantised_loops import QUANTISED_REVOLUTIONS, quantised_closed_loops
from dualservo.validation.report import plotly_js_path
from dualservo.validation.sampled_data import SampledDataModel
from dualservo.validation.study import make_disturbances

__all__ = ["Outcome", "RUNNERS", "check_problem", "run_problem", "run_problems", "write_index"]


@dataclass
class Outcome:
    """What running a problem gave: exit status and a summary for stdout."""

    path: str
    name: str
    status: int  # 0 ok, 1 constraint failed, 2 bad input
    errors: list[str] = field(default_factory=list)
    summary: list[dict] = field(default_factory=list)
    reused: bool = False  # the outputs of an earlier run with the same inputs were kept


# one runner a problem kind
RUNNERS: dict[str, Callable[..., KindResult]] = {
    "seed_reproduction": run_seed_reproduction,
    "validation": run_study,
    "redesign": run_redesign,
    "feedback": run_feedback,
}


def check_problem(path: str | Path) -> Built:
    """What ``dualservo check`` does with one problem file: what a run does before it
    designs or simulates, so that a file a run would fail on fails here, as bad input.

    Loads and validates the file, builds the design (:func:`dualservo.build.build`: the
    nominal plants and their ZOH models, the controllers, RDOBs, candidates and the
    plant set, each case's continuous model checked finite) and, for a problem with a
    ``[validation]`` section, draws two revolutions of its disturbances: the run's
    generators, whose realisation differs only in length (bounded by the schema).

    Parameters
    ----------
    path : str or Path
        The problem file.

    Returns
    -------
    Built
        The built problem.

    Raises
    ------
    ProblemError
        Every error found, one ``(key, reason)`` each; a disturbance generator that
        fails on the ``[validation]`` values is keyed ``validation``.
    """
    built = build(load_problem(path), str(path))
    period = built.problem.timing.sectors
    if isinstance(built.disturbances, DisturbanceModel):  # a sampled-data model was checked when built
        try:
            generate(built.disturbances, built.dt, 2 * period, period=period)
        except (ValueError, ArithmeticError) as exc:
            raise ProblemError(str(path), [("validation", f"the disturbances cannot be generated: {exc}")]) from None
    return built


def _kept(path: Path, out_dir: Path, digest: str | None) -> Outcome | None:
    """The outcome of the earlier run whose outputs ``out_dir`` holds for ``path``, if
    its inputs' digest is ``digest`` (:func:`dualservo.reuse.reusable`)."""
    name = Path(path).stem
    marker = reusable(out_dir / name, digest)
    if marker is None:
        return None
    return Outcome(str(path), name, int(marker.get("status", 0)), [], list(marker.get("summary", [])), True)


def _digest(path: Path, quantisation: bool) -> str | None:
    """The key of a run of ``path`` (:func:`dualservo.reuse.inputs_digest`); None for a
    file that does not load (the run reports it)."""
    try:
        data = read_problem_data(path)
    except ProblemError:
        return None
    nss = NSS_DISTURBANCES.parent / "nss_rro_sequence.txt"
    return inputs_digest(data, options={"quantisation": quantisation}, default_files=(NSS_DISTURBANCES, nss))


def run_problem(path: Path, out_dir: Path, *, jobs: int = 1, progress: bool = False, cache=None,
                quantisation: bool = True, force: bool = False) -> Outcome:
    """Run one problem file; on bad input nothing of it is written. ``quantisation``
    False leaves out the fixed-point analysis of result.json (the exports stay). Outputs
    of an earlier run with the same inputs are kept (``reused``) unless ``force``."""
    t0 = time.perf_counter()
    name = Path(path).stem
    digest = _digest(Path(path), quantisation)
    if not force and (kept := _kept(path, out_dir, digest)) is not None:
        return kept
    try:
        built = check_problem(path)
    except ProblemError as exc:
        return Outcome(str(path), name, 2, exc.lines())
    timings: dict[str, float] = {}
    try:
        kind = RUNNERS[built.problem.kind](built, str(path), timings, jobs=jobs, progress=progress, cache=cache)
    except ProblemError as exc:
        return Outcome(str(path), name, 2, exc.lines())
    result, html_text, summary = kind.result, kind.html, kind.summary
    # the exports are of the candidates as judged (a redesign's new filters)
    built = replace(built, candidates=kind.designs)
    timings.setdefault("design", 0.0)
    timings.setdefault("validation", 0.0)
    filters = filters_document(built)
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
        spec = built.problem.validation
        if spec is None or built.disturbances is None:
            result["quantisation"]["closed_loop_note"] = "no [validation]: the quantised loops are not simulated"
        elif isinstance(built.disturbances, SampledDataModel):
            result["quantisation"]["closed_loop_note"] = (
                "the sampled-data protocol's disturbances (their PES-rate part depends on each case's VCM) are not "
                "one PES-rate realisation: the quantised loops are not simulated")
        else:
            t = time.perf_counter()
            period = built.problem.timing.sectors
            dist = make_disturbances(built.disturbances, min(spec.revolutions, QUANTISED_REVOLUTIONS), built.dt, period)
            result["quantisation"]["closed_loop"] = quantised_closed_loops(
                built.candidates, filters, built.cases, dist,
                period=period, stroke_limit_track=spec.stroke_limit_track, saturate=spec.saturate)
            timings["quantisation_closed_loop"] = time.perf_counter() - t
        html_text = with_quantisation(html_text, result["quantisation"])
    timings["total"] = time.perf_counter() - t0
    failed = any(not c["satisfied"] for cand in result["candidates"] for c in cand["constraints"])
    failed |= any(not c["pass"] for c in result.get("seed_checks", []))
    doc = {
        "schema": 1,
        "problem": name,
        "drive": built.problem.drive.name,
        "track_pitch_nm": built.problem.drive.track_pitch_nm,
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
    status = 1 if failed else 0
    files[MARKER] = marker_bytes(digest, status, summary)
    _ensure_plotly(out_dir)
    write_set(out_dir / name, files)
    return Outcome(str(path), name, status, [], summary)


# How long a problem of each kind runs a candidate, relative to the others, for the
# order of a parallel run when no earlier result.json says (the redesigns are the long
# ones).
_KIND_WEIGHT = {"redesign": 3.0, "feedback": 2.0}


def _expected_seconds(path: Path, out_dir: Path) -> float:
    """The problem's total time in the result.json an earlier run left in ``out_dir``,
    or a weight by its kind and number of candidates (a file that does not load first:
    it fails at once)."""
    try:
        timings = json.loads((out_dir / path.stem / "result.json").read_text())["timings_s"]
        return float(timings["total"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    try:
        data = read_problem_data(path)
        return _KIND_WEIGHT.get(str(data.get("kind")), 1.0) * max(1, len(data.get("candidates", [])))
    except ProblemError:
        return float("inf")


def _run_in_worker(path: Path, out_dir: Path, jobs: int, force: bool, cache_folder: str) -> Outcome:
    from dualservo.validation.cache import RunCache

    return run_problem(path, out_dir, jobs=jobs, progress=False, cache=RunCache(cache_folder), force=force)


def run_problems(paths: list[Path], out_dir: Path, *, jobs: int = 1, side_by_side: bool = False,
                 progress: bool = False, force: bool = False,
                 started: Callable[[Path], None] | None = None) -> Iterator[Outcome]:
    """Run the problem files, yielding each :class:`Outcome` as it finishes.

    One after the other in this process, in the order given, sharing one
    :class:`validation.cache.RunCache` (``started`` is told of each as it starts); or,
    ``side_by_side``, up to ``jobs`` at once, each in a process of its own (longest
    first, by an earlier run's time or the problem's kind), its sweeps in that process,
    sharing the cache through a temporary folder, so that the eigenvalues, margins,
    evaluations and quantisation analysis two problems share are computed once (one
    process claims a result, the others wait for it); a problem whose outputs an
    earlier run left with the same inputs is kept without a process. Either way every
    problem's outputs are those a run of it alone writes."""
    from dualservo.validation.cache import RunCache

    if side_by_side and not force:  # what an earlier run left as it is needs no process
        todo = []
        for path in paths:
            kept = _kept(path, out_dir, _digest(Path(path), True))
            if kept is None:
                todo.append(path)
            else:
                yield kept
        paths = todo
    if not side_by_side or jobs <= 1 or len(paths) <= 1:
        cache = RunCache()
        for path in paths:
            if started is not None:
                started(path)
            yield run_problem(path, out_dir, jobs=jobs, progress=progress, cache=cache, force=force)
        return
    order = sorted(paths, key=lambda p: -_expected_seconds(p, out_dir))
    with tempfile.TemporaryDirectory(prefix="dualservo-cache-") as folder:
        pool = ProcessPoolExecutor(max_workers=min(jobs, len(paths)), mp_context=_spawn(),
                                   initializer=_worker_start)
        try:
            # Each problem's sweeps run in its own process, one at a time: the other cores have
            # the other problems (two sweep workers a problem kept four processes busy on two
            # cores, and the 13 problems took 213 s against 182 s so, warm, from no results).
            futures = [pool.submit(_run_in_worker, p, out_dir, 1, force, folder) for p in order]
            for future in as_completed(futures):
                yield future.result()
        finally:  # a failure or an interrupt does not wait for the problems not yet begun
            pool.shutdown(wait=True, cancel_futures=True)


def _worker_start() -> None:
    """A problem worker's BLAS on one thread (its neighbours have the other cores:
    OpenBLAS's threads spin on a busy machine, and plant_set_checks took 4x longer with
    them). Its sweeps run in it (``jobs`` 1), so it starts no joblib workers to stop."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(1, user_api="blas")


def _spawn():
    """A fresh interpreter for each worker (no fork of a process that holds BLAS and
    numba threads)."""
    import multiprocessing

    return multiprocessing.get_context("spawn")


def _ensure_plotly(out_dir: Path) -> None:
    target = out_dir / "plotly.min.js"
    src = plotly_js_path()
    if not target.exists() or target.stat().st_size != src.stat().st_size:
        atomic_write_bytes(target, src.read_bytes())  # problems run side by side may both write it


def write_index(out_dir: Path, reused: frozenset[str] = frozenset()) -> None:
    """reports/index.html linking every problem report present in ``out_dir``; the
    problems in ``reused`` are marked as kept from an earlier run with the same inputs."""
    import html as _html
    import json

    from dualservo.validation.report import Page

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
                     r.get("timings_s", {}).get("total"),
                     "reused (inputs unchanged)" if prob in reused else "computed"])
    page.text("Every problem's report; result.json, closed_loops.npz and filters.json sit beside each report. "
              "A problem whose inputs (the file, what it extends and names, the package source, the libraries' "
              "versions) are those of its outputs' run is reused, not recomputed; its total time is that run's.")
    page.table(["problem", "status", "candidates", "seed checks passing", "total time [s]", "this run"], rows)
    _ensure_plotly(out_dir)
    atomic_write_bytes(out_dir / "index.html", page.render().encode())
