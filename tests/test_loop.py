"""The decoupled-sensitivity structure of Fig. 3, eq. (7)-(8) (design/loop.py), against
the block diagram closed independently by python-control's ``interconnect``."""

import control
import numpy as np
import pytest

from dualservo.design.loop import decoupled_sensitivity, dual_stage_open_loop
from dualservo.design.lti import freqresp

from .conftest import DT

F_HZ = np.logspace(0, np.log10(0.49 / DT), 300)


def _example(pm_hat_gain: float) -> dict[str, control.StateSpace]:
    """A small dual-stage loop: a discrete double-integrator VCM with a lead controller,
    a delayed-gain PZT with one resonance under an integrating controller, and the PZT
    estimate ``P_m_hat = pm_hat_gain z^-1`` (equal to the PZT's DC gain when 1.5)."""
    z = control.tf([1, 0], [1], DT)
    pv = control.tf([DT**2 / 2 * 4e7, DT**2 / 2 * 4e7], [1, -2, 1], DT)  # ZOH of 4e7 / s^2
    cv = 0.02 * (z - 0.97) / (z - 0.6)
    w, zeta = 2 * np.pi * 7000.0, 0.05
    r = np.exp(-zeta * w * DT)
    res = control.tf([1 - 2 * r * np.cos(w * DT) + r * r], [1, -2 * r * np.cos(w * DT), r * r], DT)
    pm = 1.5 * res / z
    cm = 0.3 * z / (z - 0.9)
    return {name: control.ss(sys) for name, sys in
            (("pv", pv), ("cv", cv), ("pm", pm), ("cm", cm), ("pm_hat", control.tf([pm_hat_gain], [1, 0], DT)))}


def _interconnected_sensitivity(s: dict[str, control.StateSpace]) -> control.StateSpace:
    """Fig. 3 from its blocks: ``y = P_v u_v + P_m u_m + d``, ``e = -y``, ``u_m = C_m e``,
    ``u_v = C_v (e + P_m_hat u_m)``; the sensitivity is the map ``d -> y``."""
    blocks = [
        control.ss(s["pv"], inputs="uv", outputs="yv", name="pv"),
        control.ss(s["pm"], inputs="um", outputs="ym", name="pm"),
        control.ss(s["cv"], inputs="ev", outputs="uv", name="cv"),
        control.ss(s["cm"], inputs="e", outputs="um", name="cm"),
        control.ss(s["pm_hat"], inputs="um", outputs="ym_hat", name="pm_hat"),
        control.summing_junction(["yv", "ym", "d"], "y", name="head"),
        control.summing_junction(["-y"], "e", name="pes"),
        control.summing_junction(["e", "ym_hat"], "ev", name="vcm_error"),
    ]
    return control.interconnect(blocks, inputs="d", outputs="y")


def _responses(s: dict[str, control.StateSpace]) -> dict[str, np.ndarray]:
    return {k: freqresp(v, F_HZ) for k, v in s.items()}


@pytest.mark.parametrize("pm_hat_gain", [1.5, 1.2])
def test_eq8_is_the_block_diagram_sensitivity(pm_hat_gain):
    s = _example(pm_hat_gain)
    r = _responses(s)
    ds = decoupled_sensitivity(F_HZ, r["cv"], r["pv"], r["cm"], r["pm"], r["pm_hat"])
    closed = _interconnected_sensitivity(s)
    assert np.max(np.abs(np.linalg.eigvals(np.asarray(closed.A)))) < 1, "the example must be a stable loop"
    reference = freqresp(closed, F_HZ)
    # 1e-7: the double integrator's (z - 1)^2 is 6e-8 at 1 Hz, so |S| there carries
    # rounding from either side; a wrong term in (8) is off by O(1)
    err = np.max(np.abs(ds.exact - reference) / np.abs(reference))
    assert err < 1e-7, f"eq. (8) against the interconnected Fig. 3: relative error {err:.3g}"
    # eq. (7): the same sensitivity is 1 / (1 + L)
    open_loop = dual_stage_open_loop(r["cv"], r["pv"], r["cm"], r["pm"], r["pm_hat"])
    np.testing.assert_allclose(1 / (1 + open_loop), reference, rtol=1e-7)


def test_eq8_is_the_product_when_the_estimate_is_exact():
    # P_m_hat = P_m: the mismatch term vanishes and (8) is S_v S_m
    s = _example(1.5)
    r = _responses(s)
    ds = decoupled_sensitivity(F_HZ, r["cv"], r["pv"], r["cm"], r["pm"], r["pm"])
    np.testing.assert_array_equal(ds.mismatch, 0)
    np.testing.assert_allclose(ds.exact, ds.product, rtol=1e-12)
    np.testing.assert_allclose(ds.vcm, 1 / (1 + r["cv"] * r["pv"]), rtol=1e-12)
    np.testing.assert_allclose(ds.pzt, 1 / (1 + r["cm"] * r["pm"]), rtol=1e-12)
    assert np.max(np.abs(ds.gap_db)) < 1e-9


def test_mismatch_term_is_what_the_product_leaves_out():
    # with P_m_hat = z^-1 1.5 and P_m resonant, 1/S_exact - 1/S_product = C_v P_v C_m (P_m_hat - P_m)
    r = _responses(_example(1.5))
    ds = decoupled_sensitivity(F_HZ, r["cv"], r["pv"], r["cm"], r["pm"], r["pm_hat"])
    np.testing.assert_allclose(1 / ds.exact - 1 / ds.product, ds.mismatch, rtol=1e-9, atol=1e-12)
    assert np.max(np.abs(ds.gap_db)) > 0.1, "the resonant PZT should make (8)'s approximation visibly off"
    np.testing.assert_allclose(ds.gap_db, 20 * np.log10(np.abs(ds.exact / ds.product)))
