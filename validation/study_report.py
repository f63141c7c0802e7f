"""report.html of a validation problem: metric tables, PES spectra in the seed's
figure pairs (Figs. 17, 18), PZT stroke, and the report's claims checked in words."""

from __future__ import annotations

import html
from collections.abc import Callable, Sequence

import numpy as np

from dualservo.validation import plots
from dualservo.validation.metrics import METRIC_KEYS, SUBSTEP_KEYS
from dualservo.validation.report import Page
from dualservo.validation.sampled_data import PROTOCOL
from dualservo.validation.study import CandidateEvaluation

__all__ = ["render_validation_report", "claims", "FIGURE_PAIRS"]

# The seed's Figs. 17 (RRO only) and 18 (all disturbances): which candidates it overlays.
FIGURE_PAIRS: dict[str, list[tuple[str, tuple[str, ...]]]] = {
    "rro": [
        ("Fig. 17(a): single stage, with and without RDOB", ("single_stage", "single_stage_rdob")),
        ("Fig. 17(b): single stage against dual stage, no RDOB", ("single_stage", "dual_stage")),
        ("Fig. 17(c): single stage against dual stage, with RDOB", ("single_stage_rdob", "dual_stage_rdob")),
        ("Fig. 17(d): the three cases", ("single_stage", "dual_stage", "dual_stage_rdob")),
    ],
    "all": [
        ("Fig. 18(a): single stage against dual stage, no RDOB", ("single_stage", "dual_stage")),
        ("Fig. 18(b): single stage without RDOB against dual stage with RDOB", ("single_stage", "dual_stage_rdob")),
    ],
}

_LABELS = {
    "nrpe_3sigma_pct": "NRPE 3σ [%TP]", "rpe_pp_pct": "RPEpp [%TP]", "tpe_pp_pct": "TPEpp [%TP]",
    "pes_3sigma_pct": "PES 3σ [%TP]", "pzt_stroke_peak_pct": "PZT peak [%TP]",
    "pzt_stroke_3sigma_pct": "PZT 3σ [%TP]", "pzt_saturated_samples": "saturated samples",
    "head_position_3sigma_pct": "head position 3σ [%TP]", "head_position_3sigma_nm": "head position 3σ [nm]",
    "pzt_stroke_peak_nm": "PZT peak [nm]", "pzt_stroke_3sigma_nm": "PZT 3σ [nm]",
    "head_position_3sigma_pes_instants_pct": "head position 3σ at the PES instants [%TP]",
    "pzt_stroke_peak_pes_instants_nm": "PZT peak at the PES instants [nm]",
}
# the sampled-data protocol's columns: its figure of merit first
_SAMPLED_KEYS = (*SUBSTEP_KEYS, "pes_3sigma_pct", "nrpe_3sigma_pct", "rpe_pp_pct", "pzt_stroke_peak_pct",
                 "pzt_saturated_samples")


def claims(evals: dict[str, CandidateEvaluation], baseline: str) -> list[tuple[str, bool | None, str]]:
    """The seed's section-5 claims against what was measured."""
    out: list[tuple[str, bool | None, str]] = []
    base = evals.get(baseline)
    others = {k: v for k, v in evals.items() if k != baseline and v.nominal is not None}
    if base is None or base.nominal is None or not others:
        return [("'When dual stage and all the RDOBs are turned on, the performance is the best'", None,
                 "not measurable: the baseline or every other candidate has no nominal simulation")]
    for key, label in (("pes_3sigma_pct", "PES 3σ"), ("rpe_pp_pct", "RPEpp"), ("nrpe_3sigma_pct", "NRPE 3σ")):
        best = min(others.items(), key=lambda kv: getattr(kv[1].nominal, key))
        b = getattr(base.nominal, key)
        holds = b <= getattr(best[1].nominal, key)
        out.append((
            f"'When dual stage and all the RDOBs are turned on, the performance is the best' ({label}, nominal plant)",
            holds,
            f"{baseline}: {b:.3f} %TP; best other: {best[0]} {getattr(best[1].nominal, key):.3f} %TP",
        ))
    if "dual_stage" in evals and evals["dual_stage"].nominal is not None:
        a, b = base.nominal.nrpe_3sigma_pct, evals["dual_stage"].nominal.nrpe_3sigma_pct
        ratio = a / b
        out.append((
            "'The enhanced RDOB compensates the repetitive disturbance without sacrificing the performance in "
            "non-repetitive frequencies' (NRPE 3σ with both RDOBs against dual stage without)",
            ratio <= 1.05,
            f"{a:.3f} against {b:.3f} %TP, ratio {ratio:.3f} (held if within +5 %)",
        ))
    return out


def _metric_rows(evals: dict[str, CandidateEvaluation], which: str, keys: Sequence[str]) -> list[list]:
    rows = []
    for name, ev in evals.items():
        m = getattr(ev, which)
        rows.append([name] + ([getattr(m, k) for k in keys] if m is not None else ["-"] * len(keys)))
    return rows


def _case_table(page: Page, evals: dict[str, CandidateEvaluation]) -> None:
    """Every case of every candidate by the sampled-data protocol."""
    page.heading("Every case by the benchmark's protocol")
    keys = ("head_position_3sigma_pct", "head_position_3sigma_nm", "pzt_stroke_peak_nm",
            "head_position_3sigma_pes_instants_pct", "pzt_stroke_peak_pes_instants_nm", "pes_3sigma_pct")
    rows = []
    for name, ev in evals.items():
        for i, st in enumerate(ev.stability, start=1):
            m = ev.metrics.get(st.label)
            rows.append([name, i, st.label, st.spectral_radius]
                        + ([getattr(m, k) for k in keys] if m is not None else ["-"] * len(keys)))
    page.table(["candidate", "case", "label", "spectral radius"] + [_LABELS[k] for k in keys], rows, left=3)


def render_validation_report(
    title: str,
    description: str,
    evals: dict[str, CandidateEvaluation],
    baseline: str,
    *,
    constraints: dict[str, list[dict]],
    margins: dict[str, dict],
    spectrum_max_hz: float,
    figure_set: str,
    timings: dict,
    stroke_limit_track: float,
    seed_claims: bool = False,
    published: Sequence[dict] = (),
    extra_sections: Sequence[Callable[[Page], None]] = (),
) -> str:
    """report.html of a problem that simulates its candidates.

    ``figure_set`` picks the seed's figure pairs (``"rro"``: Fig. 17, ``"all"``: Fig. 18)
    where those candidates are present; otherwise each candidate's PES spectra are
    shown against the baseline's. ``seed_claims``: check the seed's section-5 claims
    (for the seed's own configurations only). ``extra_sections`` are called with the
    page after the stroke figures.
    """
    page = Page(title)
    page.text(description)
    sampled = any(ev.protocol == "sampled_data" for ev in evals.values())
    keys = _SAMPLED_KEYS if sampled else METRIC_KEYS
    if sampled:
        page.text("Protocol: " + PROTOCOL)
    page.heading("Stability on every plant and loop gain")
    rows = []
    for name, ev in evals.items():
        rows.append([name, "yes" if ev.stable else "NO", f"{sum(s.stable for s in ev.stability)}/{len(ev.stability)}",
                     ev.max_spectral_radius, html.escape(", ".join(ev.unstable_cases) or "-")])
    page.table(["candidate", "stable everywhere", "stable cases", "max spectral radius", "unstable cases"], rows)

    page.heading("Metrics on the nominal plant (benchmark protocol)")
    page.table(["candidate"] + [_LABELS[k] for k in keys], _metric_rows(evals, "nominal", keys))
    page.heading("Worst case over the plant set")
    page.table(["candidate"] + [_LABELS[k] for k in keys], _metric_rows(evals, "worst", keys))
    if sampled:
        _case_table(page, evals)

    if published:
        page.heading("Published figures beside ours")
        page.table(["publication", "their controller", "metric", "published [%TP, nm]", "ours", "our figure",
                    "ours / published", "set-up differences"],
                   [[html.escape(x["source"]), html.escape(x["configuration"]), x["metric"], x["published"],
                     f"{x['candidate']} ({x['where'].replace('_', ' ')})", x["ours"], x["ratio"],
                     html.escape(x["differences"])] for x in published], left=2)

    page.heading("Margins on the nominal plant (RDOBs in the controllers)")
    rows = []
    for name, m in margins.items():
        v, p = m.get("vcm", {}), m.get("pzt", {})
        rows.append([name, v.get("gain_margin_db"), v.get("gain_margin_hz"), v.get("phase_margin_deg"),
                     v.get("phase_margin_hz"), p.get("gain_margin_db"), p.get("gain_margin_hz"),
                     p.get("phase_margin_deg"), p.get("phase_margin_hz")])
    page.table(["candidate", "VCM GM [dB]", "at [Hz]", "VCM PM [deg]", "at [Hz]", "PZT GM [dB]", "at [Hz]",
                "PZT PM [deg]", "at [Hz]"], rows)

    page.heading("Constraints")
    rows, cls = [], []
    for name, cons in constraints.items():
        for c in cons:
            rows.append([name, c["name"], c["value"], c["limit"], c["satisfied"]])
            cls.append("pass" if c["satisfied"] else "fail")
    page.table(["candidate", "constraint", "value", "limit", "satisfied"], rows, left=2, row_class=cls)

    if seed_claims:
        page.heading("The report's claims, checked")
        rows, cls = [], []
        for text, held, detail in claims(evals, baseline):
            verdict = "not measurable" if held is None else ("holds" if held else "does NOT hold")
            rows.append([html.escape(text), verdict, html.escape(detail)])
            cls.append("" if held is None else ("pass" if held else "fail"))
        page.table(["claim", "verdict", "measured"], rows, left=3, row_class=cls)

    spectra = {n: ev.spectra for n, ev in evals.items() if ev.spectra is not None}
    pairs = [(caption, present) for caption, names in FIGURE_PAIRS[figure_set]
             if len(present := [n for n in names if n in spectra]) >= 2]
    if not pairs and baseline in spectra:
        # not the seed's configurations: every candidate against the baseline
        pairs = [(f"{baseline} against {n}", [baseline, n]) for n in spectra if n != baseline]
    if pairs:
        page.heading("PES spectra, nominal plant")
    for caption, present in pairs:
        sp = spectra[present[0]]
        sel = sp.f_hz <= spectrum_max_hz
        curves = {}
        for n in present:
            s = spectra[n]
            curves[f"{n} PES"] = s.pes[sel]
        fig = plots.lines(sp.f_hz[sel], curves, caption, x_title="frequency [Hz]", y_title="amplitude [%TP rms]")
        page.figure(fig, f"{caption}. Averaged amplitude spectra of the PES (block length a multiple of the period, "
                         "so each harmonic of 120 Hz is one bin).")
        curves = {}
        for n in present:
            s = spectra[n]
            curves[f"{n} RPE"] = s.rpe[sel]
            curves[f"{n} NRPE"] = s.nrpe[sel]
        fig = plots.lines(sp.f_hz[sel], curves, caption + " — RPE and NRPE apart", x_title="frequency [Hz]",
                          y_title="amplitude [%TP rms]")
        page.figure(fig, "The same PES split into its repeatable and non-repeatable parts.")

    stroke = {n: 100 * ev.recorded["pzt"][0] for n, ev in evals.items()
              if ev.recorded and np.any(ev.recorded["pzt"][0])}
    if stroke:
        page.heading("PZT stroke on the nominal plant")
        page.figure(plots.histogram(stroke, "PZT displacement", x_title="PZT displacement [%TP]",
                                    limit=100 * stroke_limit_track),
                    "Histogram of the PZT displacement with the stroke limit.")
        n_show = min(2200, min(v.size for v in stroke.values()))
        t = np.arange(n_show) * 1.0
        page.figure(plots.lines(t, {k: v[:n_show] for k, v in stroke.items()}, "PZT displacement, first 10 revolutions",
                                x_title="sample [-]", y_title="displacement [%TP]"), "PZT stroke trace.")
    for section in extra_sections:
        section(page)
    page.heading("Timings")
    page.table(["step", "seconds"], [[k, v] for k, v in timings.items()])
    return page.render()
