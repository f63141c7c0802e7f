"""The report's fixed-point section: what Q15 and Q31 coefficients do to each candidate
(result.json ``quantisation``, :mod:`validation.quantisation` and
:mod:`validation.quantised_loops`), as tables."""

from __future__ import annotations

from dualservo.validation.report import Page

__all__ = ["quantisation_parts", "with_quantisation"]

_LABELS = {
    "q15": "Q15 (delta sections near z = 1)",
    "q31": "Q31 (delta sections near z = 1)",
    "q15_df1": "Q15, every section CMSIS DF1",
    "q31_df1": "Q31, every section CMSIS DF1",
}


def _worst_block(entry: dict) -> tuple[str, float]:
    """The block whose quantisation alone moves |S| at 1 Hz most, and by how much [dB]."""
    blocks = entry.get("blocks", {})
    if not blocks:
        return "-", 0.0
    name = max(blocks, key=lambda b: blocks[b].get("sensitivity_change_at_1hz_db", 0.0))
    return name, blocks[name].get("sensitivity_change_at_1hz_db", 0.0)


def quantisation_parts(q: dict) -> list[str]:
    """HTML parts (:class:`validation.report.Page` sections) for result.json's
    ``quantisation`` document ``q``."""
    page = Page("")
    page.heading("Fixed point: Q15 and Q31 coefficients")
    page.text(
        "filters.h holds every filter in CMSIS-DSP's biquad layouts (arm_biquad_cascade_df1 q15/q31/f32, "
        "df2T f32) and, for the sections with a pole or a zero within 0.1 of z = 1, as delta-operator "
        "sections: 'Q15' and 'Q31' below are that recommended form, 'CMSIS DF1' every section in direct "
        "form I. Only the coefficients are quantised (signal round-off depends on the firmware's scaling). "
        "Stability on every case: Rouche's theorem on the frequency grid and at z = 1 (the bound "
        "max|Phi_q/Phi - 1| < 1, Phi = prod(1 - z^-m Q)/S), with no block pole leaving the unit circle."
    )
    low = q.get("low_frequency_hz", 1.0)
    rows, classes = [], []
    for cand, res in q.get("candidates", {}).items():
        for key, label in _LABELS.items():
            e = res.get(key)
            if e is None:
                continue
            block, by = _worst_block(e)
            kept = e.get("stability_kept_all_plants")
            on_grid = e.get("characteristic_change_all_plants") or e.get("characteristic_change_bound_all_plants")
            rows.append([
                cand, label, e.get("sensitivity_change_at_1hz_db"), e.get("sensitivity_change_at_1hz_db_all_plants"),
                f"{block} ({by:.3g} dB)", e.get("sensitivity_max_change_db"), e.get("sensitivity_max_change_at_hz"),
                res["float"].get("peak_sensitivity_db_all_plants"), e.get("peak_sensitivity_db_all_plants"),
                max(on_grid or 0.0, e.get("characteristic_change_at_dc") or 0.0),
                kept, len(e.get("unstable_sections", [])),
            ])
            small = (e.get("sensitivity_change_at_1hz_db_all_plants") or 0.0) < 0.1
            classes.append("pass" if kept and small else "fail")
    page.table(
        ["candidate", "coefficients", f"|S| change at {low:g} Hz, nominal [dB]", f"at {low:g} Hz, all plants [dB]",
         f"block moving it most at {low:g} Hz", "largest |S| change [dB]", "at [Hz]",
         "peak |S|, all plants, float [dB]", "quantised [dB]", "Rouche bound (< 1 proves stability)",
         "stable on every case", "sections leaving the unit circle"],
        rows, left=2, row_class=classes,
    )
    margins_rows = []
    for cand, res in q.get("candidates", {}).items():
        for key in ("q15", "q31"):
            for loop, ch in res.get(key, {}).get("margin_changes", {}).items():
                margins_rows.append([cand, _LABELS[key], loop, ch["gain_margin_db"], ch["phase_margin_deg"]])
    if margins_rows:
        page.text("Margin changes on the nominal full-order plant (quantised minus float).")
        page.table(["candidate", "coefficients", "loop", "gain margin change [dB]", "phase margin change [deg]"],
                   margins_rows, left=3)
    cl = q.get("closed_loop")
    if cl:
        page.text(
            f"Closed loop: every candidate rebuilt from its exported blocks with filters.h's coefficients, "
            f"simulated on every plant case over {cl['revolutions']} revolutions beside the float design on the same "
            f"disturbance realisation. Cost: the largest per-case increase of PES 3 sigma over float; limits "
            + ", ".join(f"{k.upper()} < {v:g} %" for k, v in cl["cost_limits_pct"].items()) + "."
        )
        rows, classes = [], []
        for cand, res in cl["candidates"].items():
            fl = res["float"].get("worst_case", {})
            for fmt in cl["cost_limits_pct"]:
                e = res.get(fmt, {})
                wc = e.get("worst_case", {})
                rows.append([
                    cand, fmt.upper(), fl.get("pes_3sigma_pct"), wc.get("pes_3sigma_pct"), e.get("pes_3sigma_cost_pct"),
                    fl.get("pzt_stroke_peak_pct"), wc.get("pzt_stroke_peak_pct"), e.get("pzt_stroke_peak_cost_pct"),
                    e.get("diverged_cases"), e.get("within_limit"), e.get("breaking_block", e.get("error", "-")),
                ])
                classes.append("pass" if e.get("within_limit") else "fail")
        page.table(
            ["candidate", "format", "worst PES 3σ, float [%TP]", "quantised [%TP]", "cost [%]",
             "worst stroke peak, float [%TP]", "quantised [%TP]", "cost [%]", "diverged cases", "within the limit",
             "block that breaks it"],
            rows, left=2, row_class=classes,
        )
    elif "closed_loop_note" in q:
        page.text(q["closed_loop_note"], note=True)
    return page.parts


def with_quantisation(html: str, q: dict) -> str:
    """``html`` (a :meth:`validation.report.Page.render` page) with the fixed-point
    section at its end."""
    section = "\n".join(quantisation_parts(q))
    head, sep, tail = html.rpartition("</body>")
    return head + section + sep + tail if sep else html + section
