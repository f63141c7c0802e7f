"""design.lti.freqresp: the compiled Hessenberg solve against an exact modal formula
and against python-control's TB05AD path, on lightly damped systems."""

import math
from pathlib import Path

import control
import numpy as np
import pytest
from numba import njit

from dualservo.design import lti

DT = 1 / 39600
ROOT = Path(__file__).resolve().parents[1]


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


@njit(cache=True)
def _one_frequency_at_a_time(H, B, C, D, z, out):  # pragma: no cover - compiled
    """The reference: design.lti's elimination as first written (commit 5acf259), one
    frequency after the other in numba's complex arithmetic."""
    n, nu, ny = H.shape[0], B.shape[1], C.shape[0]
    M = np.empty((n, n), np.complex128)
    X = np.empty((n, nu), np.complex128)
    for f in range(z.size):
        for i in range(n):
            for j in range(n):
                M[i, j] = -H[i, j]
            M[i, i] += z[f]
            for m in range(nu):
                X[i, m] = B[i, m]
        for k in range(n - 1):
            if abs(M[k + 1, k]) > abs(M[k, k]):
                for j in range(k, n):
                    M[k, j], M[k + 1, j] = M[k + 1, j], M[k, j]
                for m in range(nu):
                    X[k, m], X[k + 1, m] = X[k + 1, m], X[k, m]
            if M[k, k] == 0:
                return False
            piv = M[k + 1, k] / M[k, k]
            for j in range(k + 1, n):
                M[k + 1, j] -= piv * M[k, j]
            for m in range(nu):
                X[k + 1, m] -= piv * X[k, m]
        if M[n - 1, n - 1] == 0:
            return False
        for k in range(n - 1, -1, -1):
            for m in range(nu):
                acc = X[k, m]
                for j in range(k + 1, n):
                    acc -= M[k, j] * X[j, m]
                X[k, m] = acc / M[k, k]
        for y in range(ny):
            for m in range(nu):
                acc = D[y, m] + 0j
                for i in range(n):
                    acc += C[y, i] * X[i, m]
                out[f, y, m] = acc
    return True


Z_GRID = np.exp(2j * np.pi * np.linspace(0.0, 0.5, 101))


def _systems():
    """Lightly damped modal systems in random coordinates (MIMO), random ones with states
    spanning decades, the seed design's controllers and plants, and a rotation whose
    pivots tie exactly on the unit circle (|z| against 1)."""
    from dualservo.build import build
    from dualservo.design.plants import discretize
    from dualservo.problem import load_problem

    rng = np.random.default_rng(7)
    out = [_rotated_modal(m, r, seed=m)[0] for m, r in ((1, 0.99), (4, 0.9999), (13, 0.999))]
    for n in (1, 5, 24, 49):
        scale = np.logspace(0, 5, n)
        A = rng.normal(size=(n, n)) / np.sqrt(n) * scale[:, None] / scale[None, :]
        out.append(control.ss(A, rng.normal(size=(n, 1)), rng.normal(size=(1, n)), rng.normal(size=(1, 1)), DT))
    out.append(control.ss([[0.0, 1.0], [1.0, 0.0]], [[1.0], [0.0]], [[0.0, 1.0]], [[-0.0]], DT))
    # |M[1, 0]| = |M[0, 0]| by hypot at a grid point where the squared moduli order them
    # the other way (so the pivot falls back on hypot there)
    for zf in Z_GRID[1:]:
        h = math.hypot(zf.real - 0.3, zf.imag)
        if (h * h > (zf.real - 0.3) ** 2 + zf.imag ** 2) != (h > math.hypot(zf.real - 0.3, zf.imag)):
            out.append(control.ss([[0.3, 1.0], [-h, 0.2]], [[1.0], [0.5]], [[0.0, 1.0]], [[0.0]], DT))
            break
    assert out[-1].nstates == 2 and out[-1].A[0, 0] == 0.3, "no grid point where the squares misorder a tie"
    b = build(load_problem(ROOT / "problems" / "seed_cases.toml"))
    d = b.candidates["dual_stage_rdob"]
    out += [d.bare_controller("vcm"), d.bare_controller("pzt")]
    out += [discretize(b.vcm_plant, b.dt), discretize(b.pzt_plant, b.dt)]
    return out


def test_vectorised_solve_equals_one_frequency_at_a_time_bit_for_bit():
    # grids shorter than, as long as and longer than a frequency block, inside the unit
    # circle's exact points z = 1 and -1, and with them (where a system has a pole there,
    # the first zero pivot ends both alike); blocks of 32 and of 4 frequencies
    inner = Z_GRID[1:-1]
    for sys in _systems():
        H, Q = lti.sla.hessenberg(np.asarray(sys.A, float), calc_q=True)
        args = (np.ascontiguousarray(H), np.ascontiguousarray(Q.T @ np.asarray(sys.B, float)),
                np.ascontiguousarray(np.asarray(sys.C, float) @ Q), np.ascontiguousarray(np.asarray(sys.D, float)))
        for F in (32, 4):
            for z in (inner[:1], inner[:F - 1], inner[:F], inner, Z_GRID):
                z = np.ascontiguousarray(z)
                want = np.full((z.size, *np.shape(sys.D)), np.nan + 0j)
                got = want.copy()
                ok_want, ok_got = _one_frequency_at_a_time(*args, z, want), lti._hessenberg_solve(*args, z, got, F)
                assert ok_want == ok_got
                assert ok_want or z.size == Z_GRID.size
                if ok_want:
                    assert np.array_equal(got.view(float), want.view(float)), (sys.nstates, z.size, F)


def test_frequency_block_keeps_the_working_set_small():
    assert [lti._frequency_block(n) for n in (0, 1, 49, 64, 65, 100, 200, 700)] == [32, 32, 32, 32, 28, 12, 4, 4]
