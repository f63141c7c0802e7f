"""Discrete LQG/LTR, eq. (10)-(26): closed-form Riccati cases, the cheap-control limit,
Theorem 1 and its conditions, python-control's predictor gain."""

import control
import numpy as np
import pytest

from dualservo.design.errors import LtrConditionError
from dualservo.design.filters import integrator, lag_compensator
from dualservo.design.lqg_ltr import (
    cheap_control_gain,
    check_ltr_conditions,
    design_plant_model,
    kalman_filter_gain,
    lqg_controller,
    lqg_ltr,
)
from dualservo.design.lti import freqresp, series
from dualservo.design.plants import nominal_pzt, nominal_vcm

from .conftest import DT, KV, KY


def test_scalar_kalman_dare_closed_form():
    # x+ = a x + l w, y = x + v: m = a^2 m mu/(m + mu) + l^2  =>  m^2 + (mu - a^2 mu - l^2) m - l^2 mu = 0
    a, l, mu = 0.9, 0.3, 0.05
    M, F = kalman_filter_gain(np.array([[a]]), np.array([[1.0]]), np.array([[l]]), mu)
    b = mu - a * a * mu - l * l
    m = (-b + np.sqrt(b * b + 4 * l * l * mu)) / 2
    assert M[0, 0] == pytest.approx(m, rel=1e-12)
    assert F[0, 0] == pytest.approx(m / (m + mu), rel=1e-12)


def _riccati_recursion(A, C, L, mu, n_iter=200_000):
    """Independent computation: iterate (14) from M = L L' to its fixed point."""
    M = L @ L.T
    for _ in range(n_iter):
        Mn = A @ M @ A.T - A @ M @ C.T @ np.linalg.inv(C @ M @ C.T + mu) @ C @ M @ A.T + L @ L.T
        if np.linalg.norm(Mn - M) <= 1e-16 * np.linalg.norm(M):
            return Mn
        M = Mn
    raise AssertionError("Riccati recursion did not converge")


def test_report_vcm_kalman_gain_against_the_riccati_recursion():
    # mu = 1e8 with L = B_e (section 3.3) is badly scaled: the Schur solution alone is off
    # in the 7th digit; the refined one must agree with the fixed point of (14).
    dpm = design_plant_model(nominal_vcm(KV, KY, DT), integrator(DT))
    A, B, C = (np.asarray(m) for m in (dpm.A, dpm.B, dpm.C))
    M, F = kalman_filter_gain(A, C, B, 1e8)
    Mr = _riccati_recursion(A, C, B, 1e8)
    Fr = Mr @ C.T / (C @ Mr @ C.T + 1e8)
    np.testing.assert_allclose(F, Fr, rtol=1e-9)


def test_filter_gain_against_python_control_predictor_gain():
    # python-control's dlqe returns the predictor gain A M C'(C M C' + mu)^-1 = A F; its
    # SLICOT solution is less accurate on this problem (about 1e-5), so the tolerance is loose.
    dpm = design_plant_model(nominal_vcm(KV, KY, DT), integrator(DT))
    A, B, C = (np.asarray(m) for m in (dpm.A, dpm.B, dpm.C))
    M, F = kalman_filter_gain(A, C, B, 1e8)
    Lp, P, _ = control.dlqe(A, B, C, np.eye(1), 1e8 * np.eye(1))
    np.testing.assert_allclose(np.asarray(Lp), A @ F, rtol=1e-4)


def test_scalar_lq_closed_form():
    # x+ = a x + b u, J = sum x^2 + R u^2: p = 1 + a^2 p R/(R + b^2 p)
    a, b, R = 1.2, 0.5, 0.3
    P, K = cheap_control_gain(np.array([[a]]), np.array([[b]]), np.array([[1.0]]), R)
    # p^2 b^2 + p (R - a^2 R - b^2) - R = 0
    c1 = R - a * a * R - b * b
    p = (-c1 + np.sqrt(c1 * c1 + 4 * b * b * R)) / (2 * b * b)
    assert P[0, 0] == pytest.approx(p, rel=1e-12)
    assert K[0, 0] == pytest.approx(b * p * a / (R + b * b * p), rel=1e-12)


def test_cheap_control_limit_is_output_deadbeat():
    """As R -> 0 with det(CB) != 0 and minimum-phase zeros, K -> (CB)^-1 C A: an
    independent check of the DARE at the report's R = 1e-13."""
    dpm = design_plant_model(nominal_vcm(KV, KY, DT), integrator(DT))
    A, B, C = (np.asarray(m) for m in (dpm.A, dpm.B, dpm.C))
    _, K = cheap_control_gain(A, B, C, 1e-13)
    K0 = (C @ A) / (C @ B).item()
    np.testing.assert_allclose(K, K0, rtol=1e-3)


def test_report_vcm_recipe_recovers_the_target_loop():
    # section 3.3: integrator, L = B_e, mu = 1e8, R = 1e-13; Theorem 1 (eq. (9))
    dpm = design_plant_model(nominal_vcm(KV, KY, DT), integrator(DT))
    d = lqg_ltr(dpm, mu=1e8, R=1e-13)
    assert d.recovery_error < 1e-3, f"recovery error {d.recovery_error:.3g}"
    assert d.conditions.satisfied


def test_theorem1_recovery_improves_as_r_decreases():
    dpm = design_plant_model(nominal_vcm(KV, KY, DT), integrator(DT))
    errs = [lqg_ltr(dpm, mu=1e8, R=r).recovery_error for r in (1e-6, 1e-8, 1e-10, 1e-12)]
    assert all(b < a for a, b in zip(errs, errs[1:])), errs
    assert errs[-1] < 1e-3


def test_filter_form_controller_matches_state_recursion():
    """Eq. (21) against the recursion (22)-(23) run sample by sample."""
    dpm = design_plant_model(nominal_vcm(KV, KY, DT), integrator(DT))
    d = lqg_ltr(dpm, mu=1e8, R=1e-10)
    A, B, C = (np.asarray(m) for m in (dpm.A, dpm.B, dpm.C))
    rng = np.random.default_rng(3)
    y = rng.standard_normal(30)
    xhat = np.zeros(3)  # x(k|k)
    u_rec = []
    xbar = np.zeros(3)
    for yk in y:
        xhat = xbar + d.F[:, 0] * (yk - (C @ xbar).item())
        uk = -(d.K @ xhat).item()
        u_rec.append(uk)
        xbar = A @ xhat + B[:, 0] * uk
    ctrl = d.controller
    t, u_tf = control.forced_response(ctrl, U=y)
    np.testing.assert_allclose(-u_tf, u_rec, rtol=1e-9, atol=1e-12)


def test_predictor_form_matches_state_recursion():
    """Eq. (26): u = -K x(k|k-1), the predictor updated with A F (y - C x)."""
    dpm = design_plant_model(nominal_vcm(KV, KY, DT), integrator(DT))
    d = lqg_ltr(dpm, mu=1e8, R=1e-10, form="predictor")
    A, B, C = (np.asarray(m) for m in (dpm.A, dpm.B, dpm.C))
    rng = np.random.default_rng(4)
    y = rng.standard_normal(30)
    xbar = np.zeros(3)
    u_rec = []
    for yk in y:
        uk = -(d.K @ xbar).item()
        u_rec.append(uk)
        xbar = A @ xbar + B[:, 0] * uk + A @ d.F[:, 0] * (yk - (C @ xbar).item())
    t, u_tf = control.forced_response(d.controller, U=y)
    np.testing.assert_allclose(-u_tf, u_rec, rtol=1e-9, atol=1e-12)


def test_eq25_as_printed_equals_eq21():
    # push-through identity: (25) as printed is the filter-form controller (21)
    dpm = design_plant_model(nominal_vcm(KV, KY, DT), integrator(DT))
    f = np.logspace(0, 4, 50)
    a = freqresp(lqg_ltr(dpm, mu=1e8, R=1e-10, form="filter").controller, f)
    b = freqresp(lqg_ltr(dpm, mu=1e8, R=1e-10, form="eq25").controller, f)
    np.testing.assert_allclose(a, b, rtol=1e-9)


def test_conditions_fail_on_a_nonminimum_phase_dpm():
    # G = (z - 2)/(z - 0.5)^2 has a zero at 2
    sys = control.tf2ss(control.tf([1, -2], [1, -1, 0.25], DT))
    with pytest.raises(LtrConditionError, match="zero of modulus 2"):
        lqg_ltr(sys, mu=1.0, R=1e-6)


def test_conditions_fail_when_cb_is_zero():
    sys = control.ss([[0, 1], [0, 0]], [[0], [1]], [[1, 0]], [[0]], DT)  # relative degree 2
    with pytest.raises(LtrConditionError, match="det\\(C_e B_e\\)"):
        check_ltr_conditions(sys)


def test_dpm_structure_eq12():
    dpm = design_plant_model(nominal_vcm(KV, KY, DT), integrator(DT))
    f = np.array([20.0, 700.0])
    z = np.exp(2j * np.pi * f * DT)
    k = KV * KY
    expected = k * DT**2 * z / (z - 1) ** 2 * DT * z / (z - 1)
    np.testing.assert_allclose(freqresp(dpm, f), expected, rtol=1e-9)
    A, B, C = (np.asarray(m) for m in (dpm.A, dpm.B, dpm.C))
    _, F = kalman_filter_gain(A, C, B, 1e8)
    _, K = cheap_control_gain(A, B, C, 1e-13)
    loop = series(lqg_controller(dpm, F, K), dpm)
    assert loop.nstates == 6


def test_pzt_recipe_recovers_the_target_loop_at_its_own_r():
    """The PZT loop's R = 2e-4 (section 3.3) is already in Theorem 1's cheap-control
    regime: the recovery error is 4.5e-7 and halves with R (first order in R)."""
    # problems/seed_reproduction.toml: K_m = 22, the lag 3088.63125 / 2919.42996 Hz (ZOH), mu = 5e-5
    lag = lag_compensator(3088.63125, 2919.42996, DT, method="zoh")
    dpm = design_plant_model(nominal_pzt(22.0, DT), lag)
    d = lqg_ltr(dpm, mu=5e-5, R=2e-4)
    assert d.conditions.satisfied
    assert d.recovery_error < 1e-6, f"recovery error {d.recovery_error:.3g} at R = 2e-4"
    # independently of lqg_ltr's own grid: |G_p G_LQG - G_TFL| / |G_TFL| on a denser one
    f = np.logspace(0, np.log10(0.999 / (2 * DT)), 2000)
    loop = freqresp(d.loop(), f)
    target = freqresp(d.target_loop, f)
    err = np.max(np.abs(loop - target) / np.abs(target))
    assert err < 1e-6, f"recovery error {err:.3g} on the dense grid"
    half = lqg_ltr(dpm, mu=5e-5, R=1e-4).recovery_error
    assert d.recovery_error / half == pytest.approx(2.0, rel=0.01), (d.recovery_error, half)
