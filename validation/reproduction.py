"""Reproduction of the seed design: every number the report prints against what the
code computes (``seed_checks``), and the data of its figures 2, 4, 5, 11, 15, 16."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dualservo.design.dualstage import DualStageDesign, LoopController
from dualservo.design.filters import butterworth_bandpass, zero_phase_bandpass, zero_phase_lowpass
from dualservo.design.grids import midway_grid
from dualservo.design.loop import decoupled_sensitivity, sensitivity
from dualservo.design.lti import freqresp, series
from dualservo.design.margins import Margins
from dualservo.design.plants import ModalPlant, discretize
from dualservo.design.rdob import rdob_q_filter
from dualservo.validation import seed_reference as ref

__all__ = ["SeedCheck", "seed_checks", "table2_margins", "figure_data"]


@dataclass(frozen=True)
class SeedCheck:
    """One printed number against the computed one."""

    name: str
    seed_value: float
    value: float
    tolerance: float
    source: str
    note: str = ""

    @property
    def passed(self) -> bool:
        return bool(np.isfinite(self.value) and abs(self.value - self.seed_value) <= self.tolerance)

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "seed_value": self.seed_value,
            "value": self.value,
            "tolerance": self.tolerance,
            "pass": self.passed,
            "source": self.source,
            "note": self.note,
        }


def table2_margins(
    design: DualStageDesign, vcm_plant: ModalPlant, pzt_plant: ModalPlant | None
) -> tuple[Margins, Margins | None]:
    """Margins of ``C_v P_v`` and ``C_m P_m`` without RDOBs on the full-order plants,
    the measurement of Table 2 (section 3.3 precedes the RDOB of section 4)."""
    bare = DualStageDesign(design.dt, design.vcm, design.pzt, design.pm_hat, name=design.name + "_bare")
    pv = discretize(vcm_plant, design.dt)
    pm = None if pzt_plant is None or not bare.dual_stage else discretize(pzt_plant, design.dt)
    return bare.margins(pv, pm)


def _margin_checks(name: str, m: Margins | None, seed: dict) -> list[SeedCheck]:
    tol = ref.TABLE2_TOLERANCE
    src = "Table 2"
    if m is None:
        vals = dict.fromkeys(seed, float("nan"))
    else:
        vals = m.as_dict()
    note = "C P on the full-order plant, before the RDOB (section 3.3)"
    return [
        SeedCheck(f"table2.{name}.gain_margin_db", seed["gain_margin_db"], vals["gain_margin_db"],
                  tol["gain_margin_db"], src, note),
        SeedCheck(f"table2.{name}.gain_margin_hz", seed["gain_margin_hz"], vals["gain_margin_hz"],
                  tol["relative_frequency"] * seed["gain_margin_hz"], src, note),
        SeedCheck(f"table2.{name}.phase_margin_deg", seed["phase_margin_deg"], vals["phase_margin_deg"],
                  tol["phase_margin_deg"], src, note),
        SeedCheck(f"table2.{name}.phase_margin_hz", seed["phase_margin_hz"], vals["phase_margin_hz"],
                  tol["relative_frequency"] * seed["phase_margin_hz"], src, note),
    ]


def seed_checks(
    dt: float,
    rpm: float,
    sectors: int,
    vcm_margins: Margins,
    pzt_margins: Margins | None,
    *,
    alpha: float,
    vcm_ltr_recovery: float,
    pzt_ltr_recovery: float | None = None,
    pzt_control_weight: float | None = None,
) -> list[SeedCheck]:
    """All printed numbers of the seed report that the code recomputes."""
    checks: list[SeedCheck] = []
    t_exact = 60.0 / (rpm * sectors)
    checks.append(SeedCheck("sample_time_s", ref.SAMPLE_TIME_S, t_exact, 5e-10, "section 2",
                            "60/(rpm*sectors); the report rounds to 5 digits"))
    checks.append(SeedCheck("sampling_frequency_hz", ref.SAMPLING_FREQUENCY_HZ, 1.0 / t_exact, 0.5, "section 5"))
    checks.append(SeedCheck("period_samples", ref.PERIOD_SAMPLES, 60.0 * (1.0 / t_exact) / rpm, 0.0, "section 5",
                            "N = 60 f_s / RPM"))
    b, a = butterworth_bandpass(2, ref.BAND_HZ[0], ref.BAND_HZ[1], 1.0 / ref.SAMPLING_FREQUENCY_HZ)
    for i, (printed, computed) in enumerate(zip(ref.BP_SIM_B, b)):
        if printed == 0.0:
            continue
        checks.append(SeedCheck(f"bp_sim.b{i}", printed, float(computed), _half_ulp(printed), "section 4.3, bp_sim",
                                "2nd-order Butterworth 720-3600 Hz at 26.4 kHz"))
    for i, (printed, computed) in enumerate(zip(ref.BP_SIM_A, a)):
        if i == 0:
            continue
        checks.append(SeedCheck(f"bp_sim.a{i}", printed, float(computed), _half_ulp(printed), "section 4.3, bp_sim"))
    checks += _margin_checks("vcm", vcm_margins, ref.TABLE2["vcm"])
    if pzt_margins is not None:
        checks += _margin_checks("pzt", pzt_margins, ref.TABLE2["pzt"])

    f = np.linspace(1.0, 0.5 / dt, 20001)
    w = 2 * np.pi * f * dt
    N, m = sectors, 1
    q1 = rdob_q_filter(alpha, N, m)
    rhs = (1 - np.exp(-1j * w * N)) / (1 - alpha**N * np.exp(-1j * w * N))
    checks.append(SeedCheck("identity_28_residual", 0.0, float(np.max(np.abs(q1.one_minus_zmq(f, dt) - rhs))), 1e-9,
                            "eq. (28), (36)", "Q of (36) with the numerator that satisfies (28); see the report"))
    q0 = zero_phase_lowpass(8)
    r0 = q0.response(f, dt)
    checks.append(SeedCheck("q0_zero_phase_max_imag", 0.0, float(np.max(np.abs(r0.imag))), 1e-12, "eq. (37)",
                            "q0 with n0 = 8; cos(w/2)^(2 n0)"))
    bp = zero_phase_bandpass(2, ref.BAND_HZ[0], ref.BAND_HZ[1], dt, max_advance=N - m - 1)
    rb = bp.response(f, dt)
    checks.append(SeedCheck("bp_zero_phase_max_imag", 0.0, float(np.max(np.abs(rb.imag))), 1e-6, "eq. (38)",
                            f"anti-causal part truncated to {bp.advance + 1} taps"))
    checks.append(SeedCheck("ltr_recovery_vcm", 0.0, vcm_ltr_recovery, 1e-3, "Theorem 1, eq. (9)",
                            "max |G_p G_LQG - G_TFL| / |G_TFL| with the report's R = 1e-13"))
    if pzt_ltr_recovery is not None:
        checks.append(SeedCheck("ltr_recovery_pzt", 0.0, pzt_ltr_recovery, 1e-3, "Theorem 1, eq. (9)",
                                f"max |G_p G_LQG - G_TFL| / |G_TFL| with the report's R = {pzt_control_weight:g}"))
    ct = rdob_q_filter(ref.CHEN_TOMIZUKA_ALPHA, N, m)
    mid = midway_grid(dt, N)
    amp = float(np.max(20 * np.log10(np.abs(ct.one_minus_zmq(mid, dt)))))
    checks.append(SeedCheck("chen_tomizuka_amplification_db", ref.CHEN_TOMIZUKA_AMPLIFICATION_DB, amp, 0.005,
                            "hdd_benchmark.md: Chen & Tomizuka 2014, Theorem 1",
                            "max over inter-harmonic frequencies of |1 - z^-m Q|, alpha = 0.999, N = 220"))
    return checks


def _half_ulp(printed: float) -> float:
    """Half a unit in the last printed digit of a 4-significant-digit number."""
    s = f"{abs(printed):.4g}"
    decimals = len(s.split(".")[1]) if "." in s else 0
    return 0.5 * 10.0 ** (-decimals)


def figure_data(
    design: DualStageDesign,
    vcm_plant: ModalPlant,
    pzt_plant: ModalPlant | None,
    vcm_nominal,
    *,
    f_hz: np.ndarray,
    alphas: tuple[float, ...] = (0.0, 0.9, 0.99, 0.999),
    period: int = 220,
) -> dict[str, dict[str, np.ndarray]]:
    """Frequency responses behind the seed's figures (complex arrays on ``f_hz``)."""
    dt = design.dt
    out: dict[str, dict[str, np.ndarray]] = {}
    pv = discretize(vcm_plant, dt)
    pv_f = freqresp(pv, f_hz)
    fig2 = {"vcm_full": pv_f, "vcm_nominal": freqresp(vcm_nominal, f_hz),
            "vcm_full_continuous": vcm_plant.response_s(f_hz)}
    if design.dual_stage and pzt_plant is not None:
        pm = discretize(pzt_plant, dt)
        pm_f = freqresp(pm, f_hz)
        fig2["pzt_full"] = pm_f
        fig2["pzt_nominal"] = freqresp(design.pm_hat, f_hz)
    out["fig2_models"] = fig2

    fig4 = {}
    for name, ctl in (("vcm", design.vcm), ("pzt", design.pzt)):
        if not isinstance(ctl, LoopController):
            continue  # none, or a given controller: no LQG/LTR loop to show
        ltr = ctl.ltr
        fig4[f"{name}_lqg_loop"] = freqresp(series(ltr.controller, ltr.dpm), f_hz)
        fig4[f"{name}_target"] = freqresp(ltr.target_loop, f_hz)
        fig4[f"{name}_gain"] = np.full(f_hz.shape, ctl.loop_gain, dtype=complex)
    out["fig4_ltr"] = fig4

    r = design.responses(f_hz)
    if design.dual_stage and pzt_plant is not None:
        ds0 = decoupled_sensitivity(f_hz, r["cv0"], pv_f, r["cm0"], pm_f, r["pm_hat"])
        out["fig5_sensitivity"] = {"vcm": ds0.vcm, "pzt": ds0.pzt, "overall_exact": ds0.exact,
                                   "overall_product": ds0.product}
        ds = decoupled_sensitivity(f_hz, r["cv"], pv_f, r["cm"], pm_f, r["pm_hat"])
        out["fig15_rdob_sensitivity"] = {"without_rdob": ds0.exact, "with_rdob": ds.exact,
                                         "product_with_rdob": ds.product}
        out["fig16_pzt_rdob"] = {"pzt_without_rdob": ds0.pzt, "pzt_with_rdob": ds.pzt}
    else:
        s0 = sensitivity(r["cv0"], pv_f)
        out["fig5_sensitivity"] = {"vcm": s0}
        out["fig15_rdob_sensitivity"] = {"without_rdob": s0, "with_rdob": sensitivity(r["cv"], pv_f)}

    fig11 = {}
    for a in alphas:
        q = rdob_q_filter(a, period, 1)
        fig11[f"one_minus_zmq_alpha_{a:g}"] = q.one_minus_zmq(f_hz, dt)
        fig11[f"q_alpha_{a:g}"] = q.response(f_hz, dt)
    out["fig11_q"] = fig11
    return out

