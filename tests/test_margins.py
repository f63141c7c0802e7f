"""Margins robust to lightly damped resonances: closed-form loops, python-control where
it is reliable, and a resonant loop where its polynomial method is not."""

import control
import numpy as np
import pytest

from dualservo.design.lti import freqresp
from dualservo.design.margins import margins

from .conftest import DT


def test_integrator_loop_closed_form():
    # L = k T z/(z - 1): |L| = 1 where k T = 2 sin(w T/2); phase = -90 + wT/2
    k = 2000.0
    loop = control.ss([[1.0]], [[1.0]], [[k * DT]], [[k * DT]], DT)
    m = margins(loop)
    wc = 2 / DT * np.arcsin(k * DT / 2)
    assert m.phase_margin_hz == pytest.approx(wc / (2 * np.pi), rel=1e-8)
    assert m.phase_margin_deg == pytest.approx(90 + np.degrees(wc * DT / 2), rel=1e-8)
    assert np.isnan(m.gain_margin_db)


def test_delayed_gain_has_its_gain_margin_at_nyquist():
    # L = g z^-2 / (1 - 0.5 z^-1)... simpler: L = g/z at Nyquist is -g: GM = -20 log10 g
    loop = control.ss([[0.0]], [[1.0]], [[0.4]], [[0.0]], DT)
    m = margins(loop)
    assert m.gain_margin_hz == pytest.approx(0.5 / DT, rel=1e-9)
    assert m.gain_margin_db == pytest.approx(-20 * np.log10(0.4), rel=1e-9)


def test_agrees_with_python_control_on_a_low_order_loop():
    loop = control.tf2ss(control.c2d(control.tf([3e6], [1, 800, 0]), DT))
    m = margins(loop)
    gm, pm, wpc, wgc = control.margin(loop)
    assert m.phase_margin_deg == pytest.approx(pm, abs=1e-6)
    assert m.phase_margin_hz == pytest.approx(wgc / (2 * np.pi), rel=1e-6)
    assert m.gain_margin_db == pytest.approx(20 * np.log10(gm), abs=1e-6)


def test_lightly_damped_resonance_crossings_are_all_found():
    """A loop whose 0.002-damped resonance pokes above 0 dB: every crossing is found and
    each one checks out on the exact response."""
    w = 2 * np.pi * 5000.0
    rigid = control.tf([6e6], [1, 300, 0])
    resonance = control.tf([w * w * 1.4], [1, 2 * 0.002 * w, w * w])
    cont = rigid * resonance + control.tf([0.0], [1])
    loop = control.tf2ss(control.c2d(cont, DT))
    m = margins(loop)
    assert len(m.gain_crossings) >= 3
    for c in m.gain_crossings:
        assert abs(abs(freqresp(loop, [c.freq_hz])[0]) - 1) < 1e-9
    for c in m.phase_crossings:
        v = freqresp(loop, [c.freq_hz])[0]
        assert abs(v.imag) < 1e-9 * abs(v) and v.real < 0


def test_callable_loop_needs_grid_and_dt():
    with pytest.raises(ValueError, match="dt and grid"):
        margins(lambda f: np.ones_like(f, dtype=complex))


def test_batched_refinement_finds_what_brent_finds(built):
    """refine="batched" (every crossing at once, regula falsi) gives Brent's crossings
    and margins on the seed's loops with their RDOBs (dozens of crossings each)."""
    from dualservo.design.plants import discretize

    d = built.candidates[built.baseline_name]
    pv, pm = discretize(built.vcm_plant, built.dt), discretize(built.pzt_plant, built.dt)
    grid = d.margin_grid_hz(pv, pm)
    for loop in d.loop_functions(pv, pm):
        a = margins(loop, dt=built.dt, grid_hz=grid)
        b = margins(loop, dt=built.dt, grid_hz=grid, refine="batched")
        assert len(a.gain_crossings) == len(b.gain_crossings) and len(a.phase_crossings) == len(b.phase_crossings)
        for x, y in zip(a.gain_crossings + a.phase_crossings, b.gain_crossings + b.phase_crossings):
            assert y.freq_hz == pytest.approx(x.freq_hz, abs=1e-8) and y.margin == pytest.approx(x.margin, abs=1e-7)
        for key, value in a.as_dict().items():
            assert b.as_dict()[key] == pytest.approx(value, rel=1e-9, abs=1e-9), key
