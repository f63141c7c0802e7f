"""design.lti.freqresp: the compiled Hessenberg solve against an exact modal formula
and against python-control's TB05AD path, on lightly damped systems."""

import control
import numpy as np
import pytest

from dualservo.design import lti

DT = 1 / 39600


def _rotated_modal(n_modes: int, radius: float, seed: int):
    """A 2 n_modes-state system with poles ``radius e^{+-j theta_i}``, its modal form
    hidden by a random orthogonal change of coordinates; and the exact response from the
    complex modal form, ``sum_i r_i / (z - p_i)`` (two inputs, two outputs)."""
    rng = np.random.default_rng(seed)
    theta = np.sort(rng.uniform(0.01, 3.0, n_modes))
    p = radius * np.exp(1j * theta)
    # complex modal form: x_i' = p_i x_i + b_i u, y = sum c_i x_i (+ conjugates)
    b = rng.normal(size=(n_modes, 2)) + 1j * rng.normal(size=(n_modes, 2))
    c = rng.normal(size=(2, n_modes)) + 1j * rng.normal(size=(2, n_modes))
    # the real form: [Re x_i, Im x_i] of each pole
    n = 2 * n_modes
    A, B, C = np.zeros((n, n)), np.zeros((n, 2)), np.zeros((2, n))
    for i in range(n_modes):
        s = slice(2 * i, 2 * i + 2)
        A[s, s] = [[p[i].real, -p[i].imag], [p[i].imag, p[i].real]]
        B[s] = [b[i].real, b[i].imag]
        # y = 2 Re(c x) = 2 (Re c Re x - Im c Im x)
        C[:, 2 * i], C[:, 2 * i + 1] = 2 * c[:, i].real, -2 * c[:, i].imag
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    sys = control.ss(Q @ A @ Q.T, Q @ B, C @ Q.T, np.zeros((2, 2)), DT)

    def exact(z):
        # x_i = b_i u / (z - p_i); y = 2 Re-part pairing: c x + conj(c) conj(x) for a real u
        g = np.einsum("yi,fi,iu->fyu", c, 1 / (z[:, None] - p[None, :]), b)
        gc = np.einsum("yi,fi,iu->fyu", c.conj(), 1 / (z[:, None] - p.conj()[None, :]), b.conj())
        return g + gc

    return sys, exact, theta


@pytest.mark.parametrize("n_modes, radius", [(3, 0.9999), (8, 0.999), (27, 0.99995), (100, 0.9999)])
def test_batched_response_matches_modal_formula_and_tb05ad(n_modes, radius):
    sys, exact, theta = _rotated_modal(n_modes, radius, seed=n_modes)
    # a log grid with every resonance on it (the peaks are where accuracy is lost)
    f = np.sort(np.concatenate([np.geomspace(1.0, 0.49 / DT, 2000), theta / (2 * np.pi * DT)]))
    z = np.exp(2j * np.pi * f * DT)
    got = lti.freqresp(sys, f)
    ref = exact(z)
    tb05 = np.moveaxis(np.asarray(sys(z, squeeze=False, warn_infinite=False)), -1, 0)
    scale = np.max(np.abs(ref), axis=(1, 2), keepdims=True)  # entrywise near a cancellation is noise
    err = np.max(np.abs(got - ref) / scale)
    err_tb05 = np.max(np.abs(tb05 - ref) / scale)
    assert err < 1e-9 and err < 10 * err_tb05 + 1e-13, (err, err_tb05)


def test_pole_on_the_grid_is_infinite_as_in_tb05ad():
    # a double integrator: zI - A singular at f = 0; the response there is not finite
    sys = control.ss([[1.0, 1.0], [0.0, 1.0]], [[0.0], [1.0]], [[1.0, 0.0]], [[0.0]], DT)
    got = lti.freqresp(sys, [0.0, 10.0, 100.0])
    assert not np.isfinite(got[0])
    z = np.exp(2j * np.pi * np.array([10.0, 100.0]) * DT)
    np.testing.assert_allclose(got[1:], 1 / (z - 1) ** 2, rtol=1e-10)
