"""Judging candidates: the CONTRACT constraints (frequency- and time-domain), the loop
margins, the Bode-integral accounting, and the candidate records of result.json.

Everything here takes design objects and plain values; the problem schema stays in
the shell, which passes the constraint ``(name, limit)`` pairs it states.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dualservo.design.dualstage import DualStageDesign
from dualservo.design.grids import midway_grid, variance_grid
from dualservo.design.lti import db
from dualservo.design.margins import Margins
from dualservo.design.passes import RedesignData, RedesignSettings, resolved_peak
from dualservo.design.plants import ModalPlant, discretize
from dualservo.design.redesign import mismatch_term
from dualservo.validation.cache import RunCache
from dualservo.validation.metrics import METRIC_KEYS, PesMetrics
from dualservo.validation.stability import design_digest
from dualservo.validation.study import CandidateEvaluation

__all__ = [
    "LoopMargins",
    "candidate_margins",
    "frequency_checks",
    "bode_integral",
    "candidate_constraints",
    "candidate_record",
    "case_metrics",
    "summary_rows",
    "published_comparison",
    "baseline_ratios",
]


@dataclass(frozen=True)
class LoopMargins:
    """The margins of ``C_v P_v`` and ``C_m P_m`` (``pzt`` None for single stage)."""

    vcm: Margins
    pzt: Margins | None

    def as_dict(self) -> dict[str, dict]:
        """result.json ``margins``: ``{"vcm": M}`` and, for dual stage, ``"pzt": M``."""
        return {"vcm": self.vcm.as_dict(), **({"pzt": self.pzt.as_dict()} if self.pzt is not None else {})}


def candidate_margins(designs: dict[str, DualStageDesign], vcm_plant: ModalPlant, pzt_plant: ModalPlant | None,
                      dt: float, cache: RunCache | None = None) -> dict[str, LoopMargins]:
    """Each design's loop margins on the nominal full-order plants (RDOBs included in the
    controllers, Table 2's measurement), computed once a distinct design and plant.

    Parameters
    ----------
    designs : dict of str to DualStageDesign
        The candidates by name.
    vcm_plant, pzt_plant : ModalPlant
        The nominal full-order plants (``pzt_plant`` None for a single-stage problem).
    dt : float
        PES sample time [s].
    cache : RunCache, optional
        Shares the results between problems of one run.
    """
    pv = discretize(vcm_plant, dt)
    pm = discretize(pzt_plant, dt) if pzt_plant is not None else None
    out = {}
    for name, d in designs.items():
        def compute(d: DualStageDesign = d) -> LoopMargins:
            return LoopMargins(*d.margins(pv, pm if d.dual_stage else None))

        key = ("margins", design_digest(d), vcm_plant, pzt_plant if d.dual_stage else None, dt)
        out[name] = compute() if cache is None else cache.get_or_compute(key, compute)
    return out


def frequency_checks(data: RedesignData, settings: RedesignSettings, design: DualStageDesign,
                     baseline: DualStageDesign, *, period: int) -> dict[str, float]:
    """The frequency-domain constraints of CONTRACT, on the exact sensitivity (no
    approximation (31)).

    The problems impose their limits at the design grid's points (``data.f``); a long
    FIR numerator bounded there can break them between its points. So every limit
    but the waterbed is checked on :func:`design.grids.check_grid`: the design grid
    and :data:`design.grids.CHECK_POINTS` uniform points up to Nyquist.

    ``waterbed_amplification_db`` against ``baseline`` midway between harmonics (nominal
    plant, as CONTRACT defines it); ``peak_sensitivity_db`` over every plant, each peak
    refined off the check grid (the thin-margin plants' peaks are ~1 Hz wide);
    ``mismatch_bound``, the largest mismatch term of (30) over the plant set for the
    redesigned loops; ``pzt_low_band_share``, ``max |T_ym| / |1 - S_base|`` below
    ``settings.low_band_hz`` (dual stage).
    """
    dt = design.dt
    f_mid = midway_grid(dt, period)
    s_mid = data.nominal(design, f_mid).sensitivity()
    b_mid = data.nominal(baseline, f_mid).sensitivity()
    f = data.check_f
    nom = data.nominal(design, f)
    plants = data.on_check_grid(design)
    peak = max(float(db(resolved_peak(design, x).peak)) for x in plants)
    out = {"waterbed_amplification_db": float(np.max(db(s_mid) - db(b_mid))), "peak_sensitivity_db": peak}
    loops = [loop for loop in settings.loops if design.dob(loop) is not None]
    out["mismatch_bound"] = max((float(np.max(mismatch_term(design, loop, plants))) for loop in loops), default=0.0)
    if design.dual_stage:
        base = data.nominal(baseline, f)
        sel = f <= settings.low_band_hz
        out["pzt_low_band_share"] = float(np.max(np.abs(nom.pzt_displacement()[sel])
                                                 / np.abs(1 - base.sensitivity()[sel])))
    return out


def bode_integral(data: RedesignData, design: DualStageDesign, baseline: DualStageDesign,
                  bands_hz: Sequence[float], *, period: int) -> dict:
    """Bode's sensitivity integral ``(1/pi) int_0^pi ln|S| dw`` on the nominal plant (0
    for a stable loop whose open loop has no poles outside the unit circle) and, band by
    band (edges ``bands_hz`` [Hz], from 0 to Nyquist), the area moved against ``baseline``."""
    dt = design.dt
    f = variance_grid(dt, period)
    f = f[f > 0]
    w = 2 * np.pi * f * dt
    ls = np.log(np.abs(data.nominal(design, f).sensitivity()))
    lb = ls if design is baseline else np.log(np.abs(data.nominal(baseline, f).sensitivity()))
    edges = (0.0, *bands_hz, 0.5 / dt)
    moved = {}
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (f >= lo) & (f <= hi)
        moved[f"{lo:g}-{hi:g} Hz"] = float(np.trapezoid(ls[sel] - lb[sel], w[sel]) / np.pi)
    return {"integral": float(np.trapezoid(ls, w) / np.pi), "moved_vs_baseline": moved}


def candidate_constraints(constraints: Sequence[tuple[str, float]], ev: CandidateEvaluation,
                          extra: dict[str, float] | None = None) -> list[dict]:
    """result.json ``constraints`` of one candidate: the problem's ``(name, limit)``
    pairs evaluated (the time-domain values from ``ev``, the frequency-domain ones passed
    in ``extra``), ``robust_stability`` always (limit 1, satisfied below it)."""
    values: dict[str, float | None] = {"robust_stability": ev.max_spectral_radius}
    if ev.worst is not None:
        values["pzt_stroke_peak_pct"] = ev.worst.pzt_stroke_peak_pct
        values["pzt_stroke_3sigma_pct"] = ev.worst.pzt_stroke_3sigma_pct
    values.update(extra or {})
    out = []
    if "robust_stability" not in [name for name, _ in constraints]:
        out.append(_constraint("robust_stability", values["robust_stability"], 1.0))
    for name, limit in constraints:
        out.append(_constraint(name, values.get(name), limit))
    return out


def _constraint(name: str, value: float | None, limit: float) -> dict:
    if value is None:
        return {"name": name, "value": None, "limit": limit, "satisfied": False,
                "note": "not evaluated: no stable simulation"}
    ok = value < limit if name == "robust_stability" else value <= limit
    return {"name": name, "value": value, "limit": limit, "satisfied": bool(ok)}


def _metrics(m: PesMetrics | None) -> dict:
    return dict.fromkeys(METRIC_KEYS) if m is None else m.as_dict()


def case_metrics(ev: CandidateEvaluation) -> list[dict]:
    """Every case's metrics in plant-set order: ``case`` (1-based), ``label``, the
    metrics (None where the case was not simulated: unstable or diverged)."""
    return [{"case": i, "label": s.label, **_metrics(ev.metrics.get(s.label))}
            for i, s in enumerate(ev.stability, start=1)]


def candidate_record(name: str, role: str, ev: CandidateEvaluation, margins: LoopMargins,
                     constraints: list[dict], *, worst_margins: dict | None = None,
                     flags: list[str] | None = None) -> dict:
    """One candidate of result.json (schema 1) from its evaluation, margins and
    constraints; ``worst_margins`` and ``flags`` as :mod:`validation.margin_checks`
    gives them; a sampled-data evaluation adds every case's metrics (``case_metrics``)."""
    record = {
        "name": name,
        "role": role,
        "closed_loop_stable": ev.stable,
        "margins": margins.as_dict(),
        "metrics": _metrics(ev.nominal),
        "worst_case": _metrics(ev.worst),
        "plants": len(ev.stability),
        "worst_margins": worst_margins or {},
        "flags": flags or [],
        "constraints": constraints,
        "unstable_cases": ev.unstable_cases,
    }
    if ev.protocol == "sampled_data":
        record["case_metrics"] = case_metrics(ev)
    return record


def published_comparison(published: Sequence, candidates: list[dict],
                         evals: dict[str, CandidateEvaluation] | None = None) -> list[dict]:
    """Each published figure beside ours: ``published`` items have ``source``,
    ``configuration``, ``metric``, ``value``, ``candidate``, ``where`` (``"nominal"`` or
    ``"worst_case"``), ``case`` (None, or a 1-based case of the plant set, read from
    ``evals``) and ``differences``; ``ours`` is None where not measured."""
    by_name = {c["name"]: c for c in candidates}
    out = []
    for fig in published:
        c = by_name[fig.candidate]
        case = getattr(fig, "case", None)
        if case is not None:
            ev = (evals or {}).get(fig.candidate)
            m = ev.metrics.get(ev.stability[case - 1].label) if ev is not None and case <= len(ev.stability) else None
            ours = getattr(m, fig.metric, None)
            where = f"case {case}"
        else:
            ours = c["metrics" if fig.where == "nominal" else "worst_case"].get(fig.metric)
            where = fig.where
        out.append({"source": fig.source, "configuration": fig.configuration, "metric": fig.metric,
                    "published": fig.value, "candidate": fig.candidate, "where": where, "ours": ours,
                    "ratio": None if ours is None else ours / fig.value, "differences": fig.differences})
    return out


def summary_rows(candidates: list[dict]) -> list[dict]:
    """The CLI's summary table rows: each candidate's worst case and whether its constraints
    hold; the sampled-data protocol's figure of merit too where it was measured."""
    rows = []
    for c in candidates:
        w = c["worst_case"]
        row = {"candidate": c["name"], "pes_3sigma_pct": w["pes_3sigma_pct"], "rpe_pp_pct": w["rpe_pp_pct"],
               "pzt_stroke_peak_pct": w["pzt_stroke_peak_pct"],
               "constraints_held": all(x["satisfied"] for x in c["constraints"])}
        if "case_metrics" in c:
            row["head_position_3sigma_pct"] = w.get("head_position_3sigma_pct")
        rows.append(row)
    return rows


def baseline_ratios(candidates: list[dict], baseline: str, *, worst_pes_3sigma_ratio: float,
                    rpe_pp_ratio: float) -> list[dict]:
    """Each candidate's worst-case PES3σ and nominal RPEpp against the baseline's, with
    the targets ``worst_pes_3sigma_ratio`` and ``rpe_pp_ratio`` [-] (measured figures, not
    constraints); a candidate unstable on some plant meets none (a worst case over the
    stable plants only is no worst case)."""
    pes_target, rpe_target = worst_pes_3sigma_ratio, rpe_pp_ratio
    base = next(c for c in candidates if c["name"] == baseline)
    out = []
    for c in candidates:
        figures = (c["worst_case"]["pes_3sigma_pct"], base["worst_case"]["pes_3sigma_pct"], c["metrics"]["rpe_pp_pct"],
                   base["metrics"]["rpe_pp_pct"])
        if c["name"] == baseline or any(x is None for x in figures):
            continue
        rp = figures[0] / figures[1]
        rr = figures[2] / figures[3]
        stable = c["closed_loop_stable"]
        out.append({"candidate": c["name"], "worst_pes_3sigma_ratio": rp, "worst_pes_3sigma_target": pes_target,
                    "met_pes": stable and rp <= pes_target, "rpe_pp_ratio": rr, "rpe_pp_target": rpe_target,
                    "met_rpe": stable and rr <= rpe_target, "stable_on_every_plant": stable})
    return out
