"""DOB and enhanced RDOB, eq. (27)-(36): identity (28), the printed (36), the realisation,
Chen & Tomizuka's amplification bound, the DOB response (27) and sensitivity (30)."""

import control
import numpy as np
import pytest

from dualservo.design.errors import DesignError
from dualservo.design.filters import zero_phase_lowpass
from dualservo.design.lti import freqresp, series
from dualservo.design.plants import nominal_pzt, nominal_vcm
from dualservo.design.rdob import (
    DisturbanceObserver,
    dob_output_response,
    dob_sensitivity,
    nominal_inverse,
    rdob_q_filter,
    relative_degree,
)

from .conftest import DT, KV, KY

F = np.linspace(1.0, 0.5 / DT, 4001)
W = 2 * np.pi * F * DT


@pytest.mark.parametrize("alpha", [0.0, 0.5, 0.99, 0.999])
def test_identity_28_holds_exactly(alpha):
    q = rdob_q_filter(alpha, 220, 1)
    rhs = (1 - np.exp(-1j * W * 220)) / (1 - alpha**220 * np.exp(-1j * W * 220))
    assert np.max(np.abs(q.one_minus_zmq(F, DT) - rhs)) < 1e-12


def test_printed_eq36_does_not_satisfy_28():
    # (36) as printed gives 1 - z^-m Q = (1 - z^-m)/(1 - a^N z^-N): no trench at the harmonics
    q = rdob_q_filter(0.999, 220, 1, form="as_printed")
    aN = 0.999**220
    np.testing.assert_allclose(q.one_minus_zmq(F, DT), (1 - np.exp(-1j * W)) / (1 - aN * np.exp(-1j * W * 220)),
                               atol=1e-12)
    assert np.min(np.abs(q.one_minus_zmq(np.array([1.0, 2.0]) / (220 * DT), DT))) > 0.01


def test_trench_depth_with_q_at_the_harmonics():
    # at a harmonic z^-N = 1: 1 - z^-m Q = (1 - q)/(1 - a^N q), zero where q = 1 (DC for q0)
    qf = zero_phase_lowpass(4)
    q = rdob_q_filter(0.99, 220, 1, q=qf)
    h = np.arange(0, 20) / (220 * DT)
    qh = qf.response(h, DT).real
    np.testing.assert_allclose(q.one_minus_zmq(h, DT), (1 - qh) / (1 - 0.99**220 * qh), atol=1e-12)
    assert abs(q.one_minus_zmq(np.array([0.0]), DT)[0]) < 1e-14


def test_realisation_matches_closed_form():
    for qf in (None, zero_phase_lowpass(6)):
        q = rdob_q_filter(0.999, 220, 1, q=qf)
        f = np.linspace(5, 13000, 300)
        np.testing.assert_allclose(freqresp(q.to_ss(DT), f), q.response(f, DT), atol=1e-10)
    assert rdob_q_filter(0.9, 220, 1, form="as_printed").to_ss(DT).nstates == 220


def test_chen_tomizuka_worst_amplification():
    # hdd_benchmark.md: (2/(1 + a^N) - 1) 100 %, +0.90 dB for a = 0.999, N = 220
    q = rdob_q_filter(0.999, 220, 1)
    mid = (np.arange(110) + 0.5) / (220 * DT)
    amp = np.max(np.abs(q.one_minus_zmq(mid, DT)))
    assert amp == pytest.approx(2 / (1 + 0.999**220), rel=1e-12)
    assert 20 * np.log10(amp) == pytest.approx(0.90, abs=0.005)


@pytest.mark.parametrize("bad", [dict(alpha=1.0), dict(alpha=-0.1), dict(period=0)])
def test_bad_parameters(bad):
    args = dict(alpha=0.9, period=220, rel_degree=1) | bad
    with pytest.raises(ValueError):
        rdob_q_filter(args["alpha"], args["period"], args["rel_degree"])


def test_borrowing_more_than_the_delay_is_refused():
    with pytest.raises(DesignError, match="borrow"):
        rdob_q_filter(0.9, 20, 1, q=zero_phase_lowpass(20))


def test_nominal_inverses():
    inv, m = nominal_inverse(nominal_vcm(KV, KY, DT))
    f = np.array([30.0, 3000.0])
    z = np.exp(2j * np.pi * f * DT)
    assert m == 1
    np.testing.assert_allclose(freqresp(inv, f), (1 - 1 / z) ** 2 / (KV * KY * DT**2), rtol=1e-9)
    inv, m = nominal_inverse(nominal_pzt(0.02, DT))
    np.testing.assert_allclose(freqresp(inv, f), 1 / 0.02, rtol=1e-12)
    assert relative_degree(nominal_pzt(0.02, DT)) == 1


def test_nonminimum_phase_nominal_is_refused():
    sys = control.tf2ss(control.tf([1, -1.5], [1, -1.2, 0.3], DT))
    with pytest.raises(DesignError, match="minimum-phase"):
        nominal_inverse(sys)


def test_dob_response_eq27_with_exact_model():
    # with P = z^-m P_n, (27) is exactly (1 - z^-m Q) P
    q = rdob_q_filter(0.95, 220, 1, q=zero_phase_lowpass(2))
    pn = 0.03 * np.ones_like(F)
    z = np.exp(1j * W)
    p = pn / z
    Q = q.response(F, DT)
    np.testing.assert_allclose(dob_output_response(p, Q, pn, 1 / z), (1 - Q / z) * p, rtol=1e-10, atol=1e-14)


def test_equivalent_controller_and_sensitivity_30():
    nom = nominal_pzt(0.02, DT)
    dob = DisturbanceObserver.for_nominal(nom, rdob_q_filter(0.99, 220, 1, q=zero_phase_lowpass(3)))
    c = control.ss([[0.5]], [[1.0]], [[2.0]], [[3.0]], DT)
    ceq = dob.equivalent_controller(c)
    f = np.linspace(10, 12000, 200)
    c_f = freqresp(c, f)
    np.testing.assert_allclose(freqresp(ceq, f), dob.equivalent_response(c_f, f, DT), rtol=1e-8, atol=1e-10)
    # (30) equals 1/(1 + P C_eq) for a plant that is not the model
    p = freqresp(series(nom, control.ss([[0.2]], [[1.0]], [[0.8]], [[1.0]], DT)), f)
    q = dob.q_filter.response(f, DT)
    z = np.exp(2j * np.pi * f * DT)
    s30 = dob_sensitivity(p, c_f, q, freqresp(dob.inverse, f), 1 / z)
    np.testing.assert_allclose(s30, 1 / (1 + p * dob.equivalent_response(c_f, f, DT)), rtol=1e-9)
