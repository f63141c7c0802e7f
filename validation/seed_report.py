"""report.html of a seed-reproduction problem (plots apart from the computing in
:mod:`validation.seed_study`)."""

from __future__ import annotations

import html
from collections.abc import Sequence

import numpy as np

from dualservo.validation import plots
from dualservo.validation import seed_reference as ref
from dualservo.validation.report import Page
from dualservo.validation.seed_study import SeedStudy

__all__ = ["render_seed_report"]


def _m(m, key):
    return None if m is None else m.as_dict()[key]


def render_seed_report(title: str, description: str, assumptions: Sequence, dt: float, study: SeedStudy,
                       timings: dict) -> str:
    """report.html of a seed-reproduction problem; ``assumptions`` the problem's
    reconstructions (``key``, ``printed``, ``used``, ``reason``), ``dt`` the sample time [s]."""
    page = Page(title)
    page.text(description or "Reproduction of the seed design.")
    n_pass = sum(c.passed for c in study.checks)
    page.text(f"{n_pass} of {len(study.checks)} seed checks pass. Sample time {dt:.6e} s.", note=True)

    page.heading("Table 2: margins, as printed, as written, reconstructed")
    rows = []
    keys = [("gain_margin_db", "GM [dB]"), ("gain_margin_hz", "GM frequency [Hz]"),
            ("phase_margin_deg", "PM [deg]"), ("phase_margin_hz", "PM frequency [Hz]")]
    for loop in ("vcm", "pzt"):
        for key, label in keys:
            printed = ref.TABLE2[loop][key]
            aw = None if study.as_written is None else _m(getattr(study.as_written, loop), key)
            rc = _m(getattr(study.table2, loop), key)
            rows.append([f"{loop.upper()} {label}", printed, aw, rc])
    page.table(["quantity", "report (Table 2)", "as written", "reconstructed"], rows)
    aw_txt = "not computed"
    if study.as_written_stability is not None:
        s = study.as_written_stability
        aw_txt = f"closed-loop spectral radius {s.spectral_radius:.6f} ({'stable' if s.stable else 'UNSTABLE'})"
    page.text(
        "As written: the report's printed recipe read literally (its values in [as_written] of the problem "
        f"file), everything it leaves out taken from the reconstruction; {aw_txt}. {study.as_written_note}"
    )

    page.heading("Every printed number against the computed one (seed_checks)")
    page.table(
        ["check", "report", "computed", "tolerance", "pass", "source", "note"],
        [[c.name, c.seed_value, c.value, c.tolerance, c.passed, html.escape(c.source), html.escape(c.note)]
         for c in study.checks],
        row_class=["pass" if c.passed else "fail" for c in study.checks],
    )

    page.heading("Assumptions of the reconstruction")
    page.table(["key", "report prints", "used", "reason"],
               [[html.escape(a.key), html.escape(a.printed), html.escape(a.used), html.escape(a.reason)]
                for a in assumptions],
               left=4)

    page.heading("Margins with the RDOBs in the controllers and closed-loop stability")
    rows = []
    for name, lm in study.with_rdob.items():
        st = study.stability[name]
        worst = max(st, key=lambda s: s.spectral_radius)
        rows.append([name, _m(lm.vcm, "gain_margin_db"), _m(lm.vcm, "gain_margin_hz"), _m(lm.vcm, "phase_margin_deg"),
                     _m(lm.vcm, "phase_margin_hz"), _m(lm.pzt, "gain_margin_db"), _m(lm.pzt, "gain_margin_hz"),
                     _m(lm.pzt, "phase_margin_deg"), _m(lm.pzt, "phase_margin_hz"), worst.spectral_radius,
                     f"{sum(s.stable for s in st)}/{len(st)}"])
    page.table(["candidate", "VCM GM [dB]", "at [Hz]", "VCM PM [deg]", "at [Hz]", "PZT GM [dB]", "at [Hz]",
                "PZT PM [deg]", "at [Hz]", "max spectral radius", "stable cases"], rows)

    f = study.f_hz
    fg = study.figures
    page.heading("Figure 2: nominal and full-order models")
    curves = {"VCM full (ZOH)": fg["fig2_models"]["vcm_full"],
              "VCM nominal eq. (3)-(4)": fg["fig2_models"]["vcm_nominal"]}
    if "pzt_full" in fg["fig2_models"]:
        curves.update({"PZT full (ZOH, one-sample delay)": fg["fig2_models"]["pzt_full"],
                       "PZT nominal eq. (5)": fg["fig2_models"]["pzt_nominal"]})
    page.figure(plots.bode(f, curves, "Plant models [track/A], [track/V]"),
                "Full-order models eq. (1), (2) discretised by exact ZOH, against the nominal design models.")

    page.heading("Figure 4: LTR loops against their targets")
    f4 = fg["fig4_ltr"]
    curves = {}
    for loop in ("vcm", "pzt"):
        if f"{loop}_lqg_loop" in f4:
            curves[f"{loop.upper()} G_p G_LQG"] = f4[f"{loop}_lqg_loop"]
            curves[f"{loop.upper()} target G_TFL (16)"] = f4[f"{loop}_target"]
            curves[f"{loop.upper()} k G_p G_LQG"] = f4[f"{loop}_lqg_loop"] * f4[f"{loop}_gain"]
    page.figure(plots.bode(f, curves, "LQG/LTR loops on the design plant models"),
                "Theorem 1: G_p G_LQG approaches G_TFL as R -> 0; the final loops carry the gain k.")

    page.heading("Figure 5: individual and overall sensitivities")
    f5 = fg["fig5_sensitivity"]
    names = {"vcm": "S_vcm = 1/(1+C_v P_v)", "pzt": "S_pzt = 1/(1+C_m P_m)",
             "overall_exact": "S overall, eq. (8) exact", "overall_product": "S_vcm S_pzt (approximation of (8))"}
    page.figure(plots.magnitude(f, {names[k]: v for k, v in f5.items()}, "Sensitivity functions (baseline, no RDOB)"),
                "Decoupled sensitivity: the exact DISO sensitivity with P_m_hat and the product approximation.")
    if "overall_exact" in f5:
        gap = 20 * np.log10(np.abs(f5["overall_exact"] / f5["overall_product"]))
        page.figure(plots.lines(f, {"20 log10 |S_exact / S_product|": gap}, "Gap of the approximation (8)",
                                x_title="frequency [Hz]", y_title="gap [dB]", log_x=True),
                    f"Largest gap {np.max(np.abs(gap)):.3f} dB.")

    page.heading("Figure 11: the enhanced RDOB's Q filter for several alpha")
    f11 = fg["fig11_q"]
    page.figure(plots.magnitude(f, {k.replace("one_minus_zmq_alpha_", "|1 - z^-m Q|, alpha = "): v
                                    for k, v in f11.items() if k.startswith("one_minus")},
                                "|1 - z^-m Q| (eq. (28)), N = 220, m = 1", log_x=False, x_range=(0, 1000)),
                "Trenches at every harmonic of 120 Hz; alpha trades their width against the amplification "
                "between them.")
    q_curves = {k.replace("q_alpha_", "|Q|, alpha = "): v for k, v in f11.items() if k.startswith("q_")}
    page.figure(plots.magnitude(f, q_curves,
                                "|Q| (eq. (36), corrected)", log_x=False, x_range=(0, 1000)),
                "Q passes the harmonics and rejects between them.")

    page.heading("Figures 15 and 16: sensitivities with the RDOBs")
    f15 = fg["fig15_rdob_sensitivity"]
    page.figure(plots.magnitude(f, {"without RDOB": f15["without_rdob"], "with both RDOBs": f15["with_rdob"]},
                                "Overall sensitivity with the RDOBs (exact (8))", log_x=False, x_range=(0, 5000)),
                "The RDOBs cut trenches at the harmonics; the VCM RDOB acts below about 1 kHz.")
    if "fig16_pzt_rdob" in fg:
        f16 = fg["fig16_pzt_rdob"]
        pzt_curves = {"PZT loop, no RDOB": f16["pzt_without_rdob"], "PZT loop with RDOB": f16["pzt_with_rdob"]}
        page.figure(plots.magnitude(f, pzt_curves,
                                    "PZT-loop sensitivity (35)", log_x=False, x_range=(0, 6000)),
                    "The band-pass restricts the PZT RDOB's trenches to 720-3600 Hz.")

    page.heading("Timings")
    page.table(["step", "seconds"], [[k, v] for k, v in timings.items()])
    return page.render()

