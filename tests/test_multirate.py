"""design.multirate: the multirate input lifted to the PES rate, against a direct
simulation of the benchmark's loop timing at its "continuous" step T_s/20 and against
the plain ZOH it must reduce to without a filter."""

from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.signal as sig

from dualservo.design.lti import freqresp
from dualservo.design.multirate import MultirateInput, lift
from dualservo.design.plants import ModalPlant, Mode, continuous_ss, discretize

TS = 1.0 / 50400  # the IEEJ 2022 benchmark: 7200 rpm, 420 sectors (docs/ieej2022.md)

# A VCM of the benchmark's form: K/s^2 plus modes, one of them above the PES Nyquist
# frequency (25.2 kHz) but below the input's (50.4 kHz), where the multirate filter acts.
VCM = ModalPlant("double_integrator", 3.7976e7 / 52.697e-9, (Mode(5300.0, 0.02, -1.0), Mode(21000.0, 0.02, 3.0),
                                                             Mode(38300.0, 0.01, -0.2)), "k_g")


def _filter(tu: float) -> control.StateSpace:
    """A stable biproper filter at T_u: a notch at 38.3 kHz times a first-order lag."""
    w = 2 * np.pi * 38300.0
    notch = control.tf([1, 2 * 0.02 * w, w * w], [1, 2 * 0.5 * w, w * w]) * control.tf([1], [1 / (2 * np.pi * 9e3), 1])
    return control.c2d(control.ss(notch), tu, "tustin")


def _direct(A, B, C, filt, R, M, u):
    """The benchmark's loop (docs/ieej2022.md, "Loop timing") step by step at h = T_s/M:
    u(k) held over the period, the filter stepped at each T_u on the held value, its
    output held over T_u into the plant ZOH-discretised at h by scipy (an implementation
    independent of design.multirate). Returns y at every h, shape (len(u) * M,)."""
    h = TS / M
    Ad, Bd, Cd, _, _ = sig.cont2discrete((A, B, C, np.zeros((1, 1))), h, method="zoh")
    x = np.zeros(A.shape[0])
    xf = np.zeros(filt.nstates) if filt is not None else None
    out = np.empty(len(u) * M)
    uc = 0.0
    per_input = M // R
    for k, uk in enumerate(u):
        for m in range(M):
            if m % per_input == 0:
                if filt is None:
                    uc = uk
                else:
                    uc = float((np.asarray(filt.C) @ xf).item() + np.asarray(filt.D).item() * uk)
                    xf = np.asarray(filt.A) @ xf + np.asarray(filt.B)[:, 0] * uk
            out[k * M + m] = (Cd @ x).item()
            x = Ad @ x + Bd[:, 0] * uc
    return out


@pytest.mark.parametrize("with_filter", [True, False])
def test_lift_equals_direct_simulation_at_ts_over_20(with_filter):
    R, M = 2, 20
    filt = _filter(TS / R) if with_filter else None
    A, B, C, _ = continuous_ss(VCM)
    lifted = lift(A, B, C, TS, MultirateInput(R, filt), outputs_per_period=M)
    assert lifted.noutputs == M and lifted.dt == TS
    u = np.random.default_rng(7).standard_normal(300) * 1e-9
    ref = _direct(A, B, C, filt, R, M, u)
    Al, Bl, Cl, Dl = (np.asarray(m, float) for m in (lifted.A, lifted.B, lifted.C, lifted.D))
    z = np.zeros(Al.shape[0])
    got = np.empty_like(ref)
    for k, uk in enumerate(u):
        got[k * M:(k + 1) * M] = Cl @ z + Dl[:, 0] * uk
        z = Al @ z + Bl[:, 0] * uk
    scale = np.max(np.abs(ref))
    err = np.max(np.abs(got - ref)) / scale
    assert err < 1e-9, f"lifted vs direct simulation at T_s/{M}: max relative difference {err:.3g}"
    # the PES-rate model is the first output of the lifted one, and strictly proper
    pes = lift(A, B, C, TS, MultirateInput(R, filt))
    assert pes.noutputs == 1 and np.all(np.asarray(pes.D) == 0)
    np.testing.assert_allclose(np.asarray(pes.C), np.asarray(lifted.C)[:1], rtol=0, atol=0)


def test_hold_without_filter_is_the_plain_zoh_at_ts():
    """Held over the period and unfiltered, the input at T_s/2 is the input at T_s."""
    A, B, C, _ = continuous_ss(VCM)
    lifted = lift(A, B, C, TS, MultirateInput(2))
    f = np.geomspace(10.0, 25e3, 400)
    a, b = np.ravel(freqresp(lifted, f)), np.ravel(freqresp(discretize(VCM, TS), f))
    err = np.max(np.abs(a - b) / np.abs(b))
    assert err < 1e-9, f"lifted R = 2 without filter vs ZOH at T_s: max relative difference {err:.3g}"


def test_bad_input():
    A, B, C, _ = continuous_ss(VCM)
    with pytest.raises(ValueError, match="integer >= 1"):
        MultirateInput(0)
    with pytest.raises(ValueError, match="positive integer"):
        lift(A, B, C, TS, MultirateInput(2), outputs_per_period=0)
    with pytest.raises(ValueError, match="sample time"):
        lift(A, B, C, TS, MultirateInput(2, _filter(TS / 3)))
