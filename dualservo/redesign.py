"""Problem kind ``redesign``: the RDOB numerators (VCM-loop Q, PZT band shaping) posed
as convex frequency-sampled problems around the report's design, optionally refined
by CasADi/IPOPT to low-order IIR filters, then every candidate judged in the time
domain against the baseline on the whole plant set.

The joint redesign of both loops is not jointly convex (the sensitivity is the
product of the two loops' factors); it is solved by block-coordinate passes, each
loop's problem convex with the other loop fixed (``redesign.sweeps``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from design.convex import ConvexResult, RdobDesignProblem, cosine_basis, evaluate_h, solve_rdob_q
from design.dualstage import DualStageDesign
from design.errors import InfeasibleError, SolverError
from design.lti import freqresp, resolve_peaks
from design.plants import discretize
from design.redesign import LoopResponses, harmonic_grid, rdob_problem, with_numerator
from dualservo.build import Built
from dualservo.problem import ProblemError
from dualservo.progress import steps as progress_steps
from dualservo.studies import _margins, candidate_constraints, result_candidate, summary_rows, sweep_seeds
from validation.bounds import nrro_h2_limit
from validation.disturbances import DisturbanceModel, nss_rro_sequence
from validation.spectral import flutter_psd, variance_grid
from validation.stability import design_digest
from validation.study import CandidateEvaluation, disturbance_model, evaluate_candidate, make_disturbances

__all__ = ["run_redesign", "prepare", "Prepared", "rro_harmonic_power", "nrro_weight", "convex_redesign"]

BACK_OFF_DB = 0.01
BACK_OFF_REL = 1e-3


def rro_harmonic_power(model: DisturbanceModel, period: int) -> tuple[np.ndarray, np.ndarray]:
    """Harmonic numbers ``k = 1 .. N/2 - 1`` and the RRO power at each [track^2]: the
    three sinusoids (``A^2 / 2``) plus the NSS sequence (``2 |X_k|^2``, ``X = fft / N``);
    their random relative phases make the powers add in expectation."""
    k = np.arange(1, (period + 1) // 2)
    p = np.zeros(k.size)
    if "rro" not in model.sources:
        return k, p
    for h, a in zip(model.rro_harmonics, model.rro_amplitudes_track):
        if 1 <= h < (period + 1) // 2:
            p[h - 1] += a * a / 2
    if model.rro_sequence_scale:
        X = np.fft.fft(model.rro_sequence_scale * nss_rro_sequence()) / period
        p += 2 * np.abs(X[k]) ** 2
    return k, p


def nrro_weight(f_hz: np.ndarray, pv_response: np.ndarray, model: DisturbanceModel, dt: float) -> np.ndarray:
    """Quadrature weights ``(1/pi) dw_i Phi_i`` [track^2 per unit |S|^2] of the NRRO at the
    PES: flutter, sensor noise and the force through ``P_v``, all output-additive, so
    the PES variance is ``sum_i w_i |S_i|^2``."""
    on = set(model.sources)
    w = 2 * np.pi * np.asarray(f_hz) * dt
    phi = np.zeros(w.size)
    if "flutter" in on:
        phi += flutter_psd(model, f_hz, dt)
    if "sensor_noise" in on:
        phi += model.sensor_noise_sigma_track**2
    if "force" in on:
        phi += model.force_sigma**2 * np.abs(pv_response) ** 2
    dw = np.zeros(w.size)
    dw[1:] += 0.5 * np.diff(w)
    dw[:-1] += 0.5 * np.diff(w)
    return dw * phi / np.pi


@dataclass
class Prepared:
    """Grids, plants, disturbance data and limits of a redesign problem."""

    f: np.ndarray
    f_harm: np.ndarray
    rro_power: np.ndarray
    weight: np.ndarray
    pv: object
    pm: object
    plants: list[tuple[object, object]]
    model: DisturbanceModel
    limits: dict[str, float | None]
    gamma: float
    vcm_gamma: float | None = None  # a tighter design bound for the VCM loop's mismatch term
    plant_responses: list[tuple[np.ndarray, np.ndarray | None]] = field(default_factory=list)  # (P_v, P_m) on f
    plant_weights: list[np.ndarray] = field(default_factory=list)  # NRRO weight on f, plant by plant

    def gamma_for(self, loop: str) -> float:
        return self.vcm_gamma if (loop == "vcm" and self.vcm_gamma is not None) else self.gamma


def prepare(built: Built) -> Prepared:
    p, r = built.problem, built.problem.redesign
    dt, N = built.dt, p.timing.sectors
    f = harmonic_grid(dt, N, n_log=r.grid_log_points, per_harmonic=r.grid_points_per_harmonic,
                      halfwidth_hz=r.grid_halfwidth_hz)
    model = disturbance_model(p.validation)
    k, power = rro_harmonic_power(model, N)
    pv = discretize(built.vcm_plant, dt)
    pm = discretize(built.pzt_plant, dt) if built.pzt_plant is not None else None
    plants = [(discretize(c.vcm, dt), None if c.pzt is None else discretize(c.pzt, dt)) for c in built.cases]
    lim = {c.name: c.limit for c in p.constraints}

    def backed_off(name: str, scale: float = 1.0, db: bool = False) -> float | None:
        # Solved a hair inside each limit (BACK_OFF_DB, BACK_OFF_REL) so that the point
        # the solver returns, within its tolerances, satisfies the limit as checked.
        if name not in lim:
            return None
        return lim[name] - BACK_OFF_DB if db else lim[name] * scale * (1 - BACK_OFF_REL)

    limits = {
        "waterbed_db": backed_off("waterbed_amplification_db", db=True),
        "peak_sensitivity_db": backed_off("peak_sensitivity_db", db=True),
        "stroke_3sigma_track": backed_off("pzt_stroke_3sigma_pct", 0.01),
        "stroke_peak_track": backed_off("pzt_stroke_peak_pct", 0.01),
        "low_band_share": backed_off("pzt_low_band_share"),
    }
    # The plant set's responses on the grid, once: every loop problem and check reuses them.
    responses = [(freqresp(a, f), None if b is None else freqresp(b, f)) for a, b in plants]
    extra = _peak_points(built.candidates[built.baseline_name], pv, pm, plants, responses, f)
    if extra.size:
        f_all = np.unique(np.concatenate([f, extra]))
        new = ~np.isin(f_all, f)  # only the added points are evaluated

        def merged(sys, on_f):
            out = np.empty(f_all.size, complex)
            out[~new], out[new] = on_f, freqresp(sys, f_all[new])
            return out
        responses = [(merged(a, ra), None if b is None else merged(b, rb))
                     for (a, b), (ra, rb) in zip(plants, responses)]
        f = f_all
    return Prepared(f, k / (N * dt), power, nrro_weight(f, freqresp(pv, f), model, dt), pv, pm, plants, model,
                    limits, lim.get("mismatch_bound", r.mismatch_gamma) * (1 - BACK_OFF_REL),
                    None if r.vcm_mismatch_gamma is None else r.vcm_mismatch_gamma * (1 - BACK_OFF_REL),
                    responses, [nrro_weight(f, pv_f, model, dt) for pv_f, _ in responses])


PEAK_OFFSETS_HZ = np.array([0.0, 0.05, 0.1, 0.2, 0.4, 0.8, 1.6, 3.2, 6.4])


def _resolved_peak(design: DualStageDesign, r: LoopResponses):
    """The largest |S| peaks of ``design`` on ``r``'s plant, refined off the grid."""
    pv, pm = r.pv_sys, r.pm_sys
    return resolve_peaks(lambda x: np.abs(LoopResponses(design, pv, pm, x).sensitivity()), r.f,
                         values=np.abs(r.sensitivity()), top=2)


def _peak_points(design: DualStageDesign, pv, pm, plants, responses, f: np.ndarray) -> np.ndarray:
    """Grid points around every sensitivity peak of ``design`` on the plant set that the
    grid does not resolve (refined more than 0.1 dB above its grid value): the lightly
    damped closed loops of the thin-margin plants peak within a hertz."""
    nominal = LoopResponses(design, pv, pm if design.dual_stage else None, f)
    nyq = 0.5 / design.dt
    out = []
    for (a, b), resp in zip(plants, responses):
        ps = _resolved_peak(design, nominal.for_plant(a, b if design.dual_stage else None, resp))
        for fp, mp, mg in zip(ps.f_hz, ps.magnitude, ps.grid_magnitude):
            if mp > mg * 10 ** (0.1 / 20):
                out.append(fp + np.concatenate([-PEAK_OFFSETS_HZ[:0:-1], PEAK_OFFSETS_HZ]))
    if not out:
        return np.zeros(0)
    x = np.concatenate(out)
    return x[(x > 0) & (x < nyq)]


def _plant_set(prep: Prepared, nominal: LoopResponses) -> list[LoopResponses]:
    """``nominal``'s design on every plant of the set (the cached plant responses)."""
    dual = nominal.dual
    return [nominal.for_plant(pv, pm if dual else None, resp)
            for (pv, pm), resp in zip(prep.plants, prep.plant_responses)]


def loop_problem(built: Built, prep: Prepared, design: DualStageDesign, loop: str,
                 reference: DualStageDesign | None = None, *, robust: bool = True) -> RdobDesignProblem:
    """The convex problem of ``loop``'s numerator with the rest of ``design`` fixed,
    its waterbed and low-band limits measured against ``reference`` (the baseline);
    ``robust`` False skips choosing the robust objective's plants (not needed to check)."""
    r = built.problem.redesign
    nominal = LoopResponses(design, prep.pv, prep.pm if design.dual_stage else None, prep.f)
    plants = _plant_set(prep, nominal)
    chosen = None
    # The robust plants: for the robust objective, and for the peak |S| limit on the
    # plants whose sensitivity peaks far above the nominal's.
    if robust and (r.objective == "pes_variance_worst" or prep.limits["peak_sensitivity_db"] is not None):
        # The plants with the largest predicted NRRO variance under the reference design.
        ref = reference or design
        ref_set = _plant_set(prep, LoopResponses(ref, prep.pv, prep.pm if ref.dual_stage else None, prep.f))
        var = [float(np.sum(w * np.abs(x.sensitivity()) ** 2)) for w, x in zip(prep.plant_weights, ref_set)]
        order = np.argsort(var)[::-1][: r.worst_plants]
        chosen = [(int(i), prep.plant_weights[i]) for i in order]
    return rdob_problem(
        design, loop, nominal, plants, weight=prep.weight, harmonics_hz=prep.f_harm, rro_power=prep.rro_power,
        n_taps=getattr(r, f"{loop}_half_taps"), gamma=prep.gamma_for(loop),
        low_band_hz=r.low_band_hz if design.dual_stage else None, reference=reference, objective_plants=chosen,
    )


@dataclass
class LoopStep:
    """One loop's solve: the problem it was posed on and what came back."""

    loop: str
    sweep: int
    problem: RdobDesignProblem
    result: ConvexResult
    exact: dict[str, float] = field(default_factory=dict)
    baseline: dict[str, float] = field(default_factory=dict)
    passes: int = 1
    approx: dict[str, float] | None = None
    note: str = ""


def _baseline_values(pb: RdobDesignProblem, design: DualStageDesign, loop: str) -> dict[str, float]:
    """The specifications at the design's current numerator (the starting point)."""
    dob = design.vcm_dob if loop == "vcm" else design.pzt_dob
    q = dob.q_filter
    vals = [np.real(q.h_response(f, design.dt)) for f in (pb.f_hz, pb.f_harm, pb.f_mid)]
    return evaluate_h(pb, *vals, exact=True)


def _violations(values: dict[str, float], limits: dict[str, float | None], loop: str, tol: float = 1e-3) -> list[str]:
    """Names of the constraints ``values`` (exact) break, beyond ``tol`` (relative)."""
    checks = (("waterbed_db", "waterbed_amplification_db", lambda v: v), ("peak_sensitivity_db", "peak_sensitivity_db",
              lambda v: v), ("stroke_3sigma_track", "pzt_stroke_3sigma_track", lambda v: v),
              ("stroke_peak_track", "pzt_stroke_peak_track", lambda v: v))
    out = [name for key, name, _ in checks
           if limits.get(key) is not None and name in values and values[name] > limits[key] + tol * max(1.0, abs(limits[key]))]
    if loop == "pzt" and limits.get("low_band_share") is not None and values.get("pzt_low_band_share", 0) > \
            limits["low_band_share"] * (1 + tol):
        out.append("pzt_low_band_share")
    if values.get("max_h_over_bound", 0.0) > 1 + tol:
        out.append("mismatch_bound")
    return out


def _numerator_values(pb: RdobDesignProblem, c: np.ndarray, dt: float) -> tuple[np.ndarray, ...]:
    return tuple(cosine_basis(f, dt, pb.n_taps) @ c for f in (pb.f_hz, pb.f_harm, pb.f_mid))


def convex_redesign(built: Built, prep: Prepared, start: DualStageDesign, name: str) -> tuple[DualStageDesign, list[LoopStep]]:
    """Block-coordinate convex passes over ``redesign.loops``.

    Each loop's problem is first solved under approximation (31) (reported, not
    used), then on the exact sensitivity (30) by sequential convex passes: linearised
    at the current numerator (the design's own at the first pass), with the peak,
    waterbed and low-band cones inner approximations, so every pass is feasible for
    the exact constraints; passes stop when the exact objective improves by less than
    ``PASS_TOLERANCE`` or after ``MAX_PASSES``. Raises ProblemError when a problem is infeasible
    (naming the constraints), a solve is not optimal, or a pass breaks a limit.
    """
    r = built.problem.redesign
    design, steps = start, []
    full = prep.limits["waterbed_db"]
    for sweep in range(r.sweeps):
        for i, loop in enumerate(r.loops):
            pb0 = loop_problem(built, prep, design, loop, reference=start)
            if full is not None and sweep == 0:
                # The waterbed budget (against the baseline) is shared out over the first
                # pass: loop i may use (i + 1) / n of it, so a later loop is not left with
                # an empty feasible set where an earlier one used it all.
                prep = replace(prep, limits={**prep.limits, "waterbed_db": full * (i + 1) / len(r.loops)})
            baseline = _baseline_values(pb0, design, loop)
            dob = design.vcm_dob if loop == "vcm" else design.pzt_dob
            point = tuple(np.real(dob.q_filter.h_response(f, built.dt)) for f in (pb0.f_hz, pb0.f_harm, pb0.f_mid))
            approx = None
            if r.solve_approximation:
                try:
                    approx = _solve(pb0, prep, loop, r)
                except ProblemError:
                    pass
            key = OBJECTIVE_KEY[r.objective]
            best, best_obj, k = None, baseline.get(key, np.inf) if key != "harmonic_max_abs_s" else np.inf, 0
            stopped = ""
            for k in range(MAX_PASSES):
                pb = pb0.linearised_at(*point)
                try:
                    res = _solve(pb, prep, loop, r)
                except ProblemError:
                    if best is None:
                        raise
                    # A later pass that ends inaccurate is not used: the last accurate
                    # pass stands, and the record says why the passes stopped.
                    stopped = f"pass {k + 1} ended inaccurate; pass {k} kept"
                    break
                point = _numerator_values(pb0, res.coefficients, built.dt)
                exact = evaluate_h(pb0, *point, exact=True)
                broken = _violations(exact, prep.limits, loop)
                if broken:
                    raise ProblemError("", [("constraints", f"{loop} loop, pass {k + 1}: the exact sensitivity (30) "
                                             f"breaks {', '.join(broken)}")])
                obj = exact[key]
                if res.status != "optimal":
                    stopped = (stopped + "; " if stopped else "") + (
                        f"pass {k + 1} ended {res.status}: its point was checked against every limit "
                        "on the exact sensitivity (30)")
                improved = best is None or obj < best_obj * (1 - PASS_TOLERANCE)
                if best is None or obj < best_obj:
                    best, best_obj, best_exact = res, obj, exact
                if not improved:
                    break
            step = LoopStep(loop, sweep, pb0, best, exact=best_exact, baseline=baseline, passes=k + 1,
                            approx=None if approx is None else approx.achieved, note=stopped)
            design = with_numerator(design, loop, best.coefficients, name)
            steps.append(step)
            prep = replace(prep, limits={**prep.limits, "waterbed_db": full})
    return design, steps


MAX_PASSES = 6
# relative improvement of the exact objective below which the passes stop (0.5 % of the
# variance is 0.25 % of the 3 sigma; on the joint problem a third pass gained 0.001 %)
PASS_TOLERANCE = 5e-3
OBJECTIVE_KEY = {"pes_variance": "pes_variance", "pes_variance_worst": "pes_variance_worst",
                 "harmonic_attenuation": "harmonic_max_abs_s"}


def _solve(pb: RdobDesignProblem, prep: Prepared, loop: str, r) -> ConvexResult:
    try:
        return solve_rdob_q(
            pb, objective=r.objective, waterbed_db=prep.limits["waterbed_db"],
            peak_sensitivity_db=prep.limits["peak_sensitivity_db"], mismatch=True,
            stroke_3sigma_track=prep.limits["stroke_3sigma_track"], stroke_peak_track=prep.limits["stroke_peak_track"],
            low_band_share=prep.limits["low_band_share"] if loop == "pzt" else None, solver=r.solver,
            allow_inaccurate=True,  # then verified: convex_redesign checks every exact limit and records it
        )
    except InfeasibleError as exc:
        raise ProblemError("", [("constraints", f"the {loop}-loop Q-filter problem is infeasible; "
                                 f"constraints involved: {', '.join(exc.constraints)}")]) from None
    except SolverError as exc:
        raise ProblemError("", [("redesign.solver", f"{loop} loop: {exc} (status {exc.status})")]) from None


def refine_design(built: Built, prep: Prepared, start: DualStageDesign, name: str) -> tuple[DualStageDesign, list]:
    """CasADi refinement of each redesigned loop's numerator, from ``start`` (convex)."""
    from design.filters import zero_phase_from_causal
    from design.refine import refine_numerator

    r = built.problem.redesign
    design, out = start, []
    baseline = built.candidates[built.baseline_name]
    for loop in (r.loops if r.refine_loops is None else [x for x in r.loops if x in r.refine_loops]):
        pb = loop_problem(built, prep, design, loop, reference=baseline)
        dob = design.vcm_dob if loop == "vcm" else design.pzt_dob
        point = tuple(np.real(dob.q_filter.h_response(f, built.dt)) for f in (pb.f_hz, pb.f_harm, pb.f_mid))
        res = refine_numerator(
            pb, point, order=r.refine_order, r_max=r.refine_pole_radius,
            objective=r.objective,
            waterbed_db=prep.limits["waterbed_db"], peak_sensitivity_db=prep.limits["peak_sensitivity_db"],
            stroke_3sigma_track=prep.limits["stroke_3sigma_track"], stroke_peak_track=prep.limits["stroke_peak_track"],
            low_band_share=prep.limits["low_band_share"] if loop == "pzt" else None, max_iter=r.refine_max_iter,
        )
        out.append((loop, res, pb))
        if not res.feasible:
            # Neither IPOPT's point nor its start meets every limit: the loop keeps its
            # convex FIR numerator (feasible by construction); the record says so.
            design = replace(design, name=name)
            continue
        b, a = res.numerator.ba()
        h = zero_phase_from_causal(b, a, max_advance=dob.q_filter.period - dob.q_filter.rel_degree - 1, tol=1e-10,
                                   label=f"refined |G|^2, G of order {r.refine_order}")
        design = with_numerator(design, loop, h, name)
    return design, out


def _db(x):
    return 20 * np.log10(np.maximum(np.abs(x), 1e-300))


def frequency_checks(built: Built, prep: Prepared, design: DualStageDesign, baseline: DualStageDesign) -> dict:
    """The frequency-domain constraints of CONTRACT, exact (no approximation (31)):
    waterbed against the baseline midway between harmonics (nominal), peak |S| over
    every plant, the mismatch term of (30) on every plant, the PZT's low-band share."""
    dt, N = built.dt, built.problem.timing.sectors
    pm = prep.pm if design.dual_stage else None
    f_mid = (np.arange(N // 2) + 0.5) / (N * dt)
    s_mid = LoopResponses(design, prep.pv, pm, f_mid).sensitivity()
    b_mid = LoopResponses(baseline, prep.pv, prep.pm if baseline.dual_stage else None, f_mid).sensitivity()
    nom = LoopResponses(design, prep.pv, pm, prep.f)
    # every plant's peak refined off the grid (the thin-margin plants' peaks are ~1 Hz wide)
    peak = max(float(_db(_resolved_peak(design, x).peak)) for x in _plant_set(prep, nom))
    out = {"waterbed_amplification_db": float(np.max(_db(s_mid) - _db(b_mid))), "peak_sensitivity_db": peak}
    mm = 0.0
    for loop in built.problem.redesign.loops:
        dob = design.vcm_dob if loop == "vcm" else design.pzt_dob
        if dob is None:
            continue
        pb = loop_problem(built, prep, design, loop, robust=False)
        h = np.abs(dob.q_filter.h_response(pb.f_hz, dt))
        mm = max(mm, float(prep.gamma_for(loop) * np.max(h / pb.h_bound)))
    out["mismatch_bound"] = mm
    if design.dual_stage:
        base = LoopResponses(baseline, prep.pv, prep.pm, prep.f)
        sel = prep.f <= built.problem.redesign.low_band_hz
        out["pzt_low_band_share"] = float(np.max(np.abs(nom.pzt_displacement()[sel]) / np.abs(1 - base.sensitivity()[sel])))
    return out


def bode_integral(built: Built, prep: Prepared, design: DualStageDesign, baseline: DualStageDesign,
                  bands_hz: tuple[float, ...]) -> dict:
    """``(1/pi) int_0^pi ln|S| dw`` (0 for a stable loop whose open loop has no poles
    outside the unit circle) and, band by band, the area moved against the baseline."""
    dt, N = built.dt, built.problem.timing.sectors
    f = variance_grid(dt, N)
    f = f[f > 0]
    w = 2 * np.pi * f * dt
    pm = prep.pm if design.dual_stage else None
    ls = np.log(np.abs(LoopResponses(design, prep.pv, pm, f).sensitivity()))
    lb = ls if design is baseline else np.log(np.abs(
        LoopResponses(baseline, prep.pv, prep.pm if baseline.dual_stage else None, f).sensitivity()))
    edges = (0.0,) + tuple(bands_hz) + (0.5 / dt,)
    moved = {}
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (f >= lo) & (f <= hi)
        moved[f"{lo:g}-{hi:g} Hz"] = float(np.trapezoid(ls[sel] - lb[sel], w[sel]) / np.pi)
    return {"integral": float(np.trapezoid(ls, w) / np.pi), "moved_vs_baseline": moved}


def _targets(cands: list[dict], baseline: str) -> list[dict]:
    """The issue's acceptance figures against the baseline, measured (not constraints)."""
    base = next(c for c in cands if c["name"] == baseline)
    out = []
    for c in cands:
        figures = (c["worst_case"]["pes_3sigma_pct"], base["worst_case"]["pes_3sigma_pct"], c["metrics"]["rpe_pp_pct"],
                   base["metrics"]["rpe_pp_pct"])
        if c["name"] == baseline or any(x is None for x in figures):
            continue
        rp = c["worst_case"]["pes_3sigma_pct"] / base["worst_case"]["pes_3sigma_pct"]
        rr = c["metrics"]["rpe_pp_pct"] / base["metrics"]["rpe_pp_pct"]
        stable = c["closed_loop_stable"]  # a worst case over the stable plants only is no worst case
        out.append({"candidate": c["name"], "worst_pes_3sigma_ratio": rp, "worst_pes_3sigma_target": 0.9,
                    "met_pes": stable and rp <= 0.9, "rpe_pp_ratio": rr, "rpe_pp_target": 1.0,
                    "met_rpe": stable and rr <= 1.0, "stable_on_every_plant": stable})
    return out


def run_redesign(built: Built, path: str, timings: dict, *, jobs: int = 1, progress: bool = False, cache=None):
    from dualservo.redesign_report import redesign_sections
    from validation.study_report import render_validation_report

    p, r = built.problem, built.problem.redesign
    t0 = time.perf_counter()
    prep = prepare(built)
    base_name = built.baseline_name
    base = built.candidates[base_name]
    h2 = nrro_h2_limit(prep.pv, prep.pm if base.dual_stage else None, prep.model)
    convex_names = [c.name for c in p.candidates if c.source == "convex"]
    refined_names = [c.name for c in p.candidates if c.source == "refined"]
    try:
        convex, steps = convex_redesign(built, prep, base, convex_names[0] if convex_names else "convex")
    except ProblemError as exc:
        raise ProblemError(path, exc.errors) from None
    t_convex = time.perf_counter() - t0
    refined, refinements = None, []
    if r.refine:
        t = time.perf_counter()
        refined, refinements = refine_design(built, prep, convex, refined_names[0] if refined_names else "refined")
        timings["refinement"] = time.perf_counter() - t
    designs = {}
    for c in p.candidates:
        src = {"design": built.candidates[c.name], "convex": convex, "refined": refined}[c.source]
        designs[c.name] = src
        built.candidates[c.name] = src  # exports (filters.json, closed_loops.npz) see the redesigned filters
    # once a distinct design (a refined loop that fell back to its convex FIR is the
    # convex design again)
    digests = {name: design_digest(d) for name, d in designs.items()}
    checks: dict[str, tuple[dict, dict]] = {}
    for name, d in designs.items():
        if digests[name] not in checks:
            checks[digests[name]] = (frequency_checks(built, prep, d, base),
                                     bode_integral(built, prep, d, base, (r.low_band_hz, 3600.0)))
    freq = {name: checks[key][0] for name, key in digests.items()}
    bode = {name: checks[key][1] for name, key in digests.items()}
    timings["design"] = time.perf_counter() - t0
    timings["convex"] = t_convex
    t = time.perf_counter()
    margins = _margins(built, cache)  # Table 2's figures for the report, not a design step
    timings["margins"] = time.perf_counter() - t
    dist = make_disturbances(p.validation, built.dt, p.timing.sectors)
    t = time.perf_counter()
    evals: dict[str, CandidateEvaluation] = {}
    for c in progress_steps(p.candidates, "validation (candidates x plants)", enabled=progress):
        evals[c.name] = evaluate_candidate(
            c.name, designs[c.name], built.cases, dist, period=p.timing.sectors,
            stroke_limit_track=p.validation.stroke_limit_track, saturate=p.validation.saturate, jobs=jobs, cache=cache,
        )
    timings["validation"] = time.perf_counter() - t
    constraints = {name: candidate_constraints(built, ev, freq[name]) for name, ev in evals.items()}
    candidates = [result_candidate(c.name, c.role, evals[c.name], margins[c.name], constraints[c.name])
                  for c in p.candidates]
    for cand in candidates:
        nrpe = cand["metrics"]["nrpe_3sigma_pct"]
        cand["gap_to_h2_limit_pct"] = None if nrpe is None else nrpe - h2.three_sigma_pct
        cand["bode_integral"] = bode[cand["name"]]
    record = {
        "h2_limit": {"nrpe_3sigma_pct": h2.three_sigma_pct, "rho": h2.rho,
                     "plant": "dual stage" if base.dual_stage else "VCM alone"},
        "convex": [_step_record(s) for s in steps],
        "refined": [_refine_record(loop, res) for loop, res, _ in refinements],
        "grid_points": int(prep.f.size),
        "targets": _targets(candidates, base_name),
    }
    nrpe = {c["name"]: c["metrics"]["nrpe_3sigma_pct"] for c in candidates}
    sections = redesign_sections(built, prep, designs, base_name, steps, refinements, bode, h2, record, nrpe)
    html_text = render_validation_report(
        p.title, p.description, evals, base_name, constraints=constraints, margins=margins,
        spectrum_max_hz=p.validation.spectrum_max_hz, figure_set="all", timings=timings,
        stroke_limit_track=p.validation.stroke_limit_track, extra_sections=sections,
    )
    summary = summary_rows(candidates)
    result = {"candidates": candidates, "plants": len(built.cases), "bounds": {"nrpe_3sigma_pct": h2.three_sigma_pct},
              "redesign": record, "samples_simulated": sum(ev.samples for ev in evals.values())}
    sweep = sweep_seeds(built, evals, jobs=jobs, timings=timings)
    if sweep:
        result["seed_sweep"] = sweep
    return result, html_text, summary


def _pct3(var: float) -> float:
    return float(300 * np.sqrt(max(var, 0.0)))


def _step_record(s: LoopStep) -> dict:
    res = s.result
    return {
        "loop": s.loop, "sweep": s.sweep, "status": res.status, "solver": res.solver, "solve_time_s": res.solve_time_s,
        "iterations": res.iterations, "passes": s.passes, "note": s.note, "taps": int(res.taps.size),
        "predicted_pes_3sigma_pct": _pct3(s.exact["pes_variance"]),
        "predicted_worst_pes_3sigma_pct": _pct3(s.exact["pes_variance_worst"]) if "pes_variance_worst" in s.exact else None,
        "start_worst_pes_3sigma_pct": _pct3(s.baseline["pes_variance_worst"]) if "pes_variance_worst" in s.baseline
        else None,
        "predicted_pes_3sigma_pct_under_31": None if s.approx is None else _pct3(s.approx["pes_variance"]),
        "start_pes_3sigma_pct": _pct3(s.baseline["pes_variance"]),
        "exact": s.exact, "start": s.baseline,
    }


def _refine_record(loop: str, res) -> dict:
    return {
        "loop": loop, "order": res.numerator.order, "ipopt_status": res.status, "accepted": res.accepted,
        "start_feasible": res.start_feasible,
        "numerator_used": "refined IIR" if res.feasible else "convex FIR (no feasible IIR found)",
        "iterations": res.iterations, "solve_time_s": res.solve_time_s, "objective": res.objective,
        "start_objective": res.start_objective, "convex_objective": res.convex_objective,
        "sos": res.numerator.sos.tolist(), "achieved": res.achieved,
    }
