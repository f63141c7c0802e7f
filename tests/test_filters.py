"""Filter specifications on frequency responses: notch, lag, integrator, q0 (37),
the band-pass (38) and the printed bp_sim coefficients."""

import numpy as np
import pytest

from dualservo.design.filters import (
    NotchSpec,
    butterworth_bandpass,
    integrator,
    lag_compensator,
    notch,
    zero_phase_bandpass,
    zero_phase_lowpass,
    zero_phase_product,
)
from dualservo.design.lti import freqresp
from dualservo.validation import seed_reference as ref

from .conftest import DT


def test_notch_depth_at_centre_and_flat_away():
    spec = NotchSpec(4100.0, 0.01, 0.2)
    n = notch(spec, DT)
    h = freqresp(n, np.array([4100.0, 10.0, 12000.0]))
    assert 20 * np.log10(abs(h[0])) == pytest.approx(spec.depth_db, abs=1e-9)  # -26.0 dB, prewarped centre
    assert abs(20 * np.log10(abs(h[1]))) < 0.01
    assert abs(20 * np.log10(abs(h[2]))) < 1.5


def test_notch_above_nyquist_is_refused():
    with pytest.raises(ValueError, match="Nyquist"):
        notch(NotchSpec(16400.0, 0.005, 0.5), DT)


def test_integrator_eq11():
    f = np.array([10.0, 1000.0])
    z = np.exp(2j * np.pi * f * DT)
    np.testing.assert_allclose(freqresp(integrator(DT), f), DT * z / (z - 1), rtol=1e-12)


def test_lag_static_and_high_frequency_gain():
    lag = lag_compensator(2000.0, 200.0, DT)
    assert abs(freqresp(lag, [0.0])[0]) == pytest.approx(1.0, rel=1e-12)
    # ZOH of (1 + s/wz)/(1 + s/wp): feedthrough wp/wz
    assert float(np.asarray(lag.D).item()) == pytest.approx(0.1, rel=1e-12)
    with pytest.raises(ValueError, match="lag"):
        lag_compensator(200.0, 2000.0, DT)


@pytest.mark.parametrize("n0", [0, 1, 5, 24])
def test_q0_is_cos_power_and_zero_phase(n0):
    # eq. (37): q0(e^jw) = cos(w/2)^(2 n0), real and non-negative
    q0 = zero_phase_lowpass(n0)
    f = np.linspace(0, 0.5 / DT, 777)
    r = q0.response(f, DT)
    np.testing.assert_allclose(r.real, np.cos(np.pi * f * DT) ** (2 * n0), atol=1e-13)
    assert np.max(np.abs(r.imag)) < 1e-13
    assert q0.advance == n0


def test_q0_rejects_negative_order():
    with pytest.raises(ValueError, match="n0"):
        zero_phase_lowpass(-1)


def test_butterworth_band_pass_gives_the_printed_bp_sim():
    # section 4.3: bp_sim, printed to 4 significant digits
    b, a = butterworth_bandpass(2, 720.0, 3600.0, 1 / 26400.0)
    np.testing.assert_allclose(b, ref.BP_SIM_B, atol=5e-4)
    np.testing.assert_allclose(a, ref.BP_SIM_A, atol=5e-4)
    assert b[0] == pytest.approx(0.07801, abs=5e-6)
    assert a[4] == pytest.approx(0.3816, abs=5e-5)


def test_band_pass_edges_are_checked():
    with pytest.raises(ValueError, match="band edges"):
        butterworth_bandpass(2, 3600.0, 720.0, DT)
    with pytest.raises(ValueError, match="Nyquist"):
        butterworth_bandpass(2, 720.0, 14000.0, DT)


def test_zero_phase_band_pass_is_magnitude_squared():
    # eq. (38): bp(z) bp(z^-1) = |bp(e^jw)|^2 up to the truncation of the anti-causal part
    import scipy.signal as sig

    bp = zero_phase_bandpass(2, 720.0, 3600.0, DT, max_advance=217)
    f = np.linspace(1, 13000, 500)
    _, h = sig.freqz(bp.b, bp.a, worN=2 * np.pi * f * DT)
    r = bp.response(f, DT)
    assert np.max(np.abs(r - np.abs(h) ** 2)) <= bp.truncation_error + 1e-12
    assert bp.truncation_error < 1e-9
    assert np.max(np.abs(r.imag)) < 1e-8


def test_zero_phase_product_borrows_both_advances():
    bp = zero_phase_bandpass(2, 720.0, 3600.0, DT, max_advance=150, tol=1e-6)
    q0 = zero_phase_lowpass(3)
    q = zero_phase_product(q0, bp)
    assert q.advance == 3 + bp.advance
    f = np.array([100.0, 2000.0, 9000.0])
    np.testing.assert_allclose(q.response(f, DT), q0.response(f, DT) * bp.response(f, DT), rtol=1e-10)


def test_filter_responses_are_scipy_freqz_bit_for_bit():
    # ZeroPhaseFilter.response evaluates freqz's operations itself (a margin search calls
    # it thousands of times on a few points); every bit must be freqz's.
    import scipy.signal as sig

    from dualservo.design.filters import _freqz

    rng = np.random.default_rng(7)
    bp = zero_phase_bandpass(2, 720.0, 3600.0, DT, max_advance=217)
    cases = [(bp.b, bp.a), (bp.fir, np.ones(1)), (np.array([0.25]), np.array([1.0, -0.5]))]
    cases += [(rng.standard_normal(rng.integers(1, 400)), np.r_[1.0, 0.3 * rng.standard_normal(rng.integers(0, 9))])
              for _ in range(20)]
    for w in (np.array(0.3), rng.uniform(0, np.pi, 7), np.linspace(0, np.pi, 4001)):
        for b, a in cases:
            got, want = _freqz(b, a, w), sig.freqz(b, a, worN=w)[1]
            assert got.shape == want.shape
            assert np.array_equal(got.view(float), want.view(float), equal_nan=True)
