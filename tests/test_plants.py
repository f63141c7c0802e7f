"""Plant models: exact ZOH with fractional delay, nominal models eq. (3)-(5), the
benchmark's Ver.2 plant set."""

import numpy as np
import pytest
import scipy.signal as sig

from dualservo.design.lti import freqresp
from dualservo.design.plants import (
    ModalPlant,
    Mode,
    discretize,
    nominal_pzt,
    nominal_vcm,
    rpm_sample_time,
)

from .conftest import DT, KV, KY, ROOT


def test_sample_time_from_rpm_and_sectors():
    # hdd_benchmark.md: Ts = 60/7200/220 = 3.78788e-5 s
    assert rpm_sample_time(7200, 220) == pytest.approx(3.78788e-5, rel=1e-5)


def test_zoh_of_double_integrator_is_closed_form():
    # ZOH of K/s^2: K T^2/2 (z+1)/(z-1)^2
    p = discretize(ModalPlant("double_integrator", 2.0), DT)
    f = np.array([10.0, 300.0, 5000.0])
    z = np.exp(2j * np.pi * f * DT)
    expected = 2.0 * DT**2 / 2 * (z + 1) / (z - 1) ** 2
    np.testing.assert_allclose(freqresp(p, f), expected, rtol=1e-10)


def test_nominal_vcm_as_printed_and_zoh():
    # eq. (4) prints B = [T^2, T] k_y k_v: C(zI-A)^-1 B = k T^2 z/(z-1)^2
    f = np.array([50.0, 2000.0])
    z = np.exp(2j * np.pi * f * DT)
    k = KV * KY
    np.testing.assert_allclose(freqresp(nominal_vcm(KV, KY, DT), f), k * DT**2 * z / (z - 1) ** 2, rtol=1e-10)
    np.testing.assert_allclose(
        freqresp(nominal_vcm(KV, KY, DT, b_convention="zoh"), f), k * DT**2 / 2 * (z + 1) / (z - 1) ** 2, rtol=1e-10
    )


def test_nominal_pzt_is_a_delayed_gain():
    f = np.array([100.0, 9000.0])
    z = np.exp(2j * np.pi * f * DT)
    np.testing.assert_allclose(freqresp(nominal_pzt(0.7, DT), f), 0.7 / z, rtol=1e-12)


@pytest.mark.parametrize("fraction", [0.0, 0.264, 0.5, 1.0, 1.7])
def test_fractional_delay_matches_fine_simulation(fraction):
    """The fractional-delay ZOH against a continuous simulation on a 1000x finer grid."""
    plant = ModalPlant("double_integrator", 1e6, (Mode(3000.0, 0.05, -0.5),), "k_g", input_delay_s=fraction * DT)
    d = discretize(plant, DT)
    rng = np.random.default_rng(1)
    u = rng.standard_normal(40)
    # discrete response
    x = np.zeros(d.nstates)
    y_d = []
    A, B, C, D = (np.asarray(m) for m in (d.A, d.B, d.C, d.D))
    for uk in u:
        y_d.append((C @ x + D[:, 0] * uk).item())
        x = A @ x + B[:, 0] * uk
    # continuous response of the held, delayed input
    sub = 1000
    t = np.arange(u.size * sub) * DT / sub
    held = np.repeat(u, sub)
    shift = int(round(fraction * sub))
    delayed = np.concatenate([np.zeros(shift), held])[: held.size]
    w = 2 * np.pi * 3000.0
    # G(s) = K/s^2 + K g/(s^2 + 2 zeta w s + w^2) with K = 1e6, g = -0.5
    sys = sig.lti(*sig.zpk2tf([], [0, 0], 1e6))
    sys2 = sig.lti([1e6 * -0.5], [1, 2 * 0.05 * w, w * w])
    _, y1, _ = sig.lsim(sys, delayed, t, interp=False)
    _, y2, _ = sig.lsim(sys2, delayed, t, interp=False)
    y_c = (y1 + y2)[::sub]
    np.testing.assert_allclose(y_d, y_c, rtol=2e-3, atol=1e-6 * np.max(np.abs(y_c)))


def test_benchmark_v2_set_has_54_cases_and_the_table_entries():
    # the Ver.2 set as data (problems/drives/seed_report.toml), through the seed problems' build
    from dualservo.build import build
    from dualservo.problem import load_problem

    b = build(load_problem(ROOT / "problems" / "seed_cases.toml"))
    vcm, cases = b.vcm_plant, b.cases
    assert len(cases) == 54
    assert cases[0].vcm == vcm and cases[0].label == "model01_gain1.00"
    # hdd_plantparam_v2: row 18 = [fn 3, zeta 3, gain 2]: -5 % on 4100 Hz, +100 % damping on 7000 Hz,
    # -200 % gain on the 5000 Hz mode, +20 % on 4100 Hz.
    m18 = cases[17].vcm.modes
    assert cases[17].label == "model18_gain1.00"
    assert m18[0].freq_hz == pytest.approx(4100 * 0.95)
    assert m18[2].damping == pytest.approx(0.02)
    assert m18[1].gain == pytest.approx(-0.3)
    assert m18[0].gain == pytest.approx(-1.2)
    assert cases[18].vcm.loop_gain == pytest.approx(1.1) and cases[36].vcm.loop_gain == pytest.approx(0.9)


@pytest.mark.parametrize("n", [1, 3, 9, 13])
def test_whole_sample_delay_is_a_shift_register(n):
    """n T is n shift states exactly, whatever the rounding of n T / T (3 T leaves 7e-21 s)."""
    plant = ModalPlant("static", 2.0, (Mode(4100.0, 0.03, 1.0),), input_delay_s=n * DT)
    d = discretize(plant, DT)
    assert d.nstates == 2 + n
    f = np.array([100.0, 4100.0, 12000.0])
    z = np.exp(2j * np.pi * f * DT)
    undelayed = discretize(ModalPlant("static", 2.0, (Mode(4100.0, 0.03, 1.0),)), DT)
    np.testing.assert_allclose(freqresp(d, f), freqresp(undelayed, f) * z**-n, rtol=1e-12)
