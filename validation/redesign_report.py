"""Report sections of a redesign problem: |S| with the constraint envelopes, the
numerators and Q filters, the solver record, the Bode-integral accounting and the gap
to the H2 limit."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dualservo.design.dualstage import DualStageDesign
from dualservo.design.grids import midway_grid
from dualservo.design.lti import db
from dualservo.design.passes import RedesignData, RedesignSettings
from dualservo.design.redesign import dob_to_redesign
from dualservo.validation import plots
from dualservo.validation.bounds import NrroH2Limit
from dualservo.validation.report import Page

__all__ = ["redesign_sections"]


def redesign_sections(data: RedesignData, settings: RedesignSettings, designs: dict[str, DualStageDesign],
                      baseline: str, bode: dict, h2: NrroH2Limit, record: dict,
                      nrpe: dict[str, float | None]) -> list[Callable[[Page], None]]:
    """The report sections of a redesign, each a function of the page."""
    dt = designs[baseline].dt
    period = dob_to_redesign(designs[baseline], settings.loops[0]).q_filter.period

    def sensitivity(page: Page) -> None:
        page.heading("Sensitivity of the baseline and the candidates, nominal plant")
        f = data.f
        curves = {name: data.nominal(d).sensitivity() for name, d in designs.items()}
        env = {}
        f_mid = midway_grid(dt, period)
        sb = data.nominal(designs[baseline], f_mid).sensitivity()
        # the limits as stated (the convex problems solve them a hair inside)
        waterbed, peak = data.limits.waterbed_amplification_db, data.limits.peak_sensitivity_db
        if waterbed is not None:
            env["waterbed envelope (baseline + limit, midway between harmonics)"] = (f_mid, db(sb) + waterbed)
        if peak is not None:
            env["peak-sensitivity limit"] = (f[[0, -1]], np.full(2, peak))
        page.figure(plots.magnitude(f, curves, "|S|, exact (30), nominal plant", envelopes=env),
                    "Sensitivity magnitude [dB] of each candidate on the design grid with the waterbed envelope "
                    "(dashed, points midway between RRO harmonics) and the peak limit.")

    def filters(page: Page) -> None:
        page.heading("Q-filter numerators and Q filters")
        f = data.f
        for loop in settings.loops:
            hs, qs = {}, {}
            for name, d in designs.items():
                dob = d.dob(loop)
                if dob is None:
                    continue
                hs[name] = np.abs(dob.q_filter.h_response(f, dt))
                qs[name] = dob.q_filter.response(f, dt)
            page.figure(plots.magnitude(f, hs, f"{loop.upper()} loop: numerator h(w)"),
                        f"|h| of the {loop} loop's Q filter, eq. (36) with h in place of q in its numerator; "
                        "the baseline's h is its q, eq. (37)/(38).")
            page.figure(plots.magnitude(f, qs, f"{loop.upper()} loop: |Q|"), f"|Q| of the {loop} loop's RDOB.")

    def solver(page: Page) -> None:
        page.heading("Convex solves and refinement")
        rows = [[s["loop"], s["sweep"], s["solver"], s["status"], s["passes"], s["iterations"], s["solve_time_s"],
                 s["taps"], s["start_pes_3sigma_pct"], s["predicted_pes_3sigma_pct_under_31"],
                 s["predicted_pes_3sigma_pct"]] for s in record["convex"]]
        page.table(["loop", "sweep", "solver", "status", "passes", "iterations (last)", "solve time [s] (last)",
                    "FIR taps", "start PES3σ [%TP]", "convex under (31) [%TP]", "convex, exact (30) [%TP]"], rows)
        page.text("Predicted PES3σ from the frequency responses and the benchmark spectra (NRRO) plus the RRO power "
                  "at every harmonic, on the nominal plant. The exact figures use the sensitivity (30); the "
                  "sequential-convex passes keep every exact constraint satisfied, and each minimises a majoriser "
                  "of the exact objective that touches it where the pass starts, so no pass loses.")
        if record["refined"]:
            rows = [[x["loop"], x["order"], x["ipopt_status"], x["accepted"], x["start_feasible"],
                     x["numerator_used"], x["iterations"], x["solve_time_s"], 300 * np.sqrt(x["start_objective"]),
                     300 * np.sqrt(x["objective"]), 300 * np.sqrt(x["convex_objective"])] for x in record["refined"]]
            page.table(["loop", "order of G", "IPOPT status", "IPOPT point kept", "start feasible", "numerator used",
                        "iterations", "time [s]", "start (fit) [%TP]", "refined [%TP]", "convex FIR [%TP]"], rows)
            page.text("The refinement starts from a least-squares fit of |G|^2 to the convex numerator, scaled under "
                      "the mismatch cap; IPOPT's point is kept only when feasible and no worse than that start. When "
                      "neither meets every limit, the loop keeps its convex FIR numerator. Under the objective "
                      "pes_variance_worst the three PES3σ columns are of the mean predicted variance over the nominal "
                      "and the robust plants.")

    def accounting(page: Page) -> None:
        page.heading("Waterbed accounting (Bode sensitivity integral)")
        bands = list(next(iter(bode.values()))["moved_vs_baseline"])
        rows = [[n, b["integral"]] + [b["moved_vs_baseline"][k] for k in bands] for n, b in bode.items()]
        page.table(["candidate", "(1/π)∫ ln|S| dω"] + [f"moved vs baseline, {k}" for k in bands], rows)
        page.text("For a stable loop whose open loop has no poles outside the unit circle the integral is 0: what "
                  "the RDOBs take out at the harmonics comes back between them. The band columns show where the area "
                  "moved relative to the baseline (negative: less sensitivity there).")

    def bound(page: Page) -> None:
        page.heading("Gap to the H2 limit")
        page.text(f"The least NRPE3σ any LTI controller reaches on the nominal {record['h2_limit']['plant']} plant "
                  f"under the drive's NRRO models (LQG with vanishing control weight, exact Lyapunov variance): "
                  f"{h2.three_sigma_pct:.3f} %TP ({h2.note}). Each candidate's measured NRPE3σ (time domain, "
                  "nominal plant) and its gap to that limit:")
        page.table(["candidate", "NRPE3σ [%TP]", "H2 limit [%TP]", "gap [%TP]"],
                   [[n, v, h2.three_sigma_pct, None if v is None else v - h2.three_sigma_pct] for n, v in nrpe.items()])
        rows = [[t["candidate"], t["worst_pes_3sigma_ratio"], "yes" if t["met_pes"] else "no", t["rpe_pp_ratio"],
                 "yes" if t["met_rpe"] else "no"] for t in record["targets"]]
        if rows:
            t0 = record["targets"][0]
            page.heading(f"Against the baseline (targets: worst-case PES3σ ≤ {t0['worst_pes_3sigma_target']:g} ×, "
                         f"RPEpp ≤ {t0['rpe_pp_target']:g} ×)")
            page.table(["candidate", "worst PES3σ / baseline", "met", "RPEpp / baseline", "met"], rows)

    return [sensitivity, filters, solver, accounting, bound]
