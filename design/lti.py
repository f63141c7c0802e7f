"""Discrete-time LTI building blocks on top of python-control.

python-control's :class:`control.StateSpace` is the currency of the package; this
module adds what the servo work needs and the library does not do well enough:
a batched, state-space frequency response that stays accurate for lightly damped,
high-order loops (no polynomial transfer functions), and a pure delay realised as a
shift register.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import control
import numpy as np
import scipy.linalg as sla
from numba import njit
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "as_ss",
    "freqresp",
    "unit_delay",
    "pure_delay",
    "gain",
    "series",
    "close_plant",
    "resolve_peaks",
    "PeakSearch",
    "dc_gain",
    "spectral_radius",
    "db",
    "zoh_integrals",
]

def as_ss(sys: control.StateSpace | control.TransferFunction | float, dt: float) -> control.StateSpace:
    """Return ``sys`` as a discrete :class:`control.StateSpace` with sample time ``dt``.

    A scalar becomes a static gain. A transfer function is converted once; callers
    should build high-order systems in state space from the start.
    """
    if isinstance(sys, (int, float, np.integer, np.floating)):
        return control.ss([], [], [], [[float(sys)]], dt)
    if isinstance(sys, control.TransferFunction):
        sys = control.tf2ss(sys)
    if sys.dt != dt:
        raise ValueError(f"sample time mismatch: system has dt={sys.dt}, expected {dt}")
    return sys


def freqresp(sys: control.StateSpace, f_hz: ArrayLike) -> NDArray[np.complex128]:
    """Frequency response ``C (zI - A)^-1 B + D`` at ``z = exp(j 2 pi f T)``.

    Parameters
    ----------
    sys : control.StateSpace
        Discrete system with ``sys.dt = T`` [s]. SISO or MIMO.
    f_hz : array_like, shape (n_f,)
        Frequencies [Hz].

    Returns
    -------
    H : ndarray, shape (n_f,) for SISO, (n_f, n_y, n_u) otherwise
        Complex response, evaluated in state space by SLICOT ``TB05AD``'s algorithm
        (Hessenberg form, then a pivoted solve a frequency, compiled:
        :func:`_hessenberg_solve`; python-control's ``TB05AD`` call where ``zI - A`` is
        singular), never through transfer-function polynomials, so lightly damped
        resonances of high-order loops keep their accuracy.
    """
    f = np.atleast_1d(np.asarray(f_hz, dtype=float))
    ny, nu = np.shape(sys.D)
    if sys.nstates == 0:
        out = np.broadcast_to(np.asarray(sys.D, complex), (f.size, ny, nu)).copy()
    else:
        z = np.exp(2j * np.pi * f * sys.dt)
        batched = _batched_response(sys, z)
        out = np.moveaxis(np.asarray(sys(z, squeeze=False, warn_infinite=False)), -1, 0) if batched is None else batched
    if ny == 1 and nu == 1:
        return out[:, 0, 0]
    return out


# Every block is evaluated the way SLICOT's TB05AD does it: A reduced once to upper
# Hessenberg form H = Q^T A Q, then each (zI - H) X = Q^T B solved by Gaussian elimination
# with partial pivoting between adjacent rows (O(n^2) a frequency), here in one compiled
# loop over the grid (_hessenberg_solve, vectorised over the frequencies) instead of one
# library call per frequency, as python-control's StateSpace.__call__ makes them: 21 to
# 70 times faster on the seed drive's plants and controllers, 2.6 times on a 56-state
# MIMO block (benchmarks/bench_freqresp.py; the loop one frequency at a time was 1.7 to
# 2.8 times slower than this one on 49 to 3 states). A singular zI - H (a pole on the
# grid) goes to python-control, which reports it as infinite.


def _batched_response(sys: control.StateSpace, z: np.ndarray) -> np.ndarray | None:
    """``C (zI - A)^-1 B + D`` at every ``z``, ``(n_f, n_y, n_u)``; None where some
    ``zI - A`` is singular or the result is not finite (a pole on the grid)."""
    H, Q = sla.hessenberg(np.asarray(sys.A, float), calc_q=True)
    Bq = np.ascontiguousarray(Q.T @ np.asarray(sys.B, float))
    Cq = np.ascontiguousarray(np.asarray(sys.C, float) @ Q)
    out = np.empty((z.size, Cq.shape[0], Bq.shape[1]), complex)
    ok = _hessenberg_solve(np.ascontiguousarray(H), Bq, Cq, np.ascontiguousarray(np.asarray(sys.D, float)),
                           np.ascontiguousarray(z, complex), out, _frequency_block(H.shape[0]))
    return out if ok and np.all(np.isfinite(out)) else None


def _frequency_block(n: int) -> int:
    """Frequencies a pass of :func:`_hessenberg_solve` for ``n`` states: 32 (the vector
    loops' length) up to 64 states, fewer beyond, a multiple of 4, so that its
    ``2 n^2`` doubles a frequency stay within about 2 MB (the second-level cache)."""
    return max(4, min(32, (131072 // max(n * n, 1)) // 4 * 4))


@njit(cache=True, error_model="numpy")
def _hessenberg_solve(H, B, C, D, z, out, F):  # pragma: no cover - compiled
    """out[f] = C (z_f I - H)^-1 B + D with ``H`` upper Hessenberg: elimination of each
    subdiagonal entry with the larger of the two rows as pivot, then back substitution;
    False at the first zero pivot (a singular ``z_f I - H``).

    Each frequency's operations are those of the elimination done one frequency at a
    time with numba's complex arithmetic (CPython's product and quotient, ``abs`` as
    ``hypot``), in the same order, bit for bit (``tests/test_lti.py`` keeps that loop as
    its reference); only the order of the frequencies differs. They run ``F`` at a time
    (:func:`_frequency_block`), real and imaginary parts apart, with the frequency
    innermost, so that the loops vectorise: the row swaps are selects fused with the
    elimination, the quotient's two branches are selects (:func:`_cdiv`), and the pivot
    test compares squared moduli, falling back on ``hypot`` where they are within 1e-12
    of each other, below 1e-290 or not finite (there the squares could order them
    differently)."""
    n, nu, ny = H.shape[0], B.shape[1], C.shape[0]
    Mr = np.zeros((n, n, F))
    Mi = np.zeros((n, n, F))
    Xr = np.empty((n, nu, F))
    Xi = np.empty((n, nu, F))
    zr = np.empty(F)
    zi = np.empty(F)
    pr = np.empty(F)
    pi = np.empty(F)
    a2 = np.empty(F)
    b2 = np.empty(F)
    sw = np.empty(F, np.bool_)
    ar_ = np.empty(F)
    ai_ = np.empty(F)
    for f0 in range(0, z.size, F):
        nf = min(F, z.size - f0)
        for q in range(nf):
            zr[q] = z[f0 + q].real
            zi[q] = z[f0 + q].imag
        for i in range(n):
            for j in range(max(i - 1, 0), n):
                h = -H[i, j]
                for q in range(nf):
                    Mr[i, j, q] = h
                    Mi[i, j, q] = 0.0
            for q in range(nf):
                Mr[i, i, q] += zr[q]
                Mi[i, i, q] = 0.0 + zi[q]
            for m in range(nu):
                b = B[i, m]
                for q in range(nf):
                    Xr[i, m, q] = b
                    Xi[i, m, q] = 0.0
        for k in range(n - 1):
            for q in range(nf):
                a2[q] = Mr[k + 1, k, q] * Mr[k + 1, k, q] + Mi[k + 1, k, q] * Mi[k + 1, k, q]
                b2[q] = Mr[k, k, q] * Mr[k, k, q] + Mi[k, k, q] * Mi[k, k, q]
                sw[q] = a2[q] > b2[q]
            for q in range(nf):
                if not (abs(a2[q] - b2[q]) > 1e-12 * (a2[q] + b2[q]) and a2[q] + b2[q] > 1e-290):
                    sw[q] = math.hypot(Mr[k + 1, k, q], Mi[k + 1, k, q]) > math.hypot(Mr[k, k, q], Mi[k, k, q])
            for q in range(nf):
                s = sw[q]
                ur, ui, vr, vi = Mr[k, k, q], Mi[k, k, q], Mr[k + 1, k, q], Mi[k + 1, k, q]
                Mr[k, k, q] = vr if s else ur
                Mi[k, k, q] = vi if s else ui
                Mr[k + 1, k, q] = ur if s else vr
                Mi[k + 1, k, q] = ui if s else vi
            for q in range(nf):
                if Mr[k, k, q] == 0.0 and Mi[k, k, q] == 0.0:
                    return False
            _cdiv(Mr[k + 1, k], Mi[k + 1, k], Mr[k, k], Mi[k, k], pr, pi, nf)
            # the rows' swap and the elimination in one pass, of M and of X
            for j in range(k + 1, n):
                _swap_eliminate(Mr[k, j], Mi[k, j], Mr[k + 1, j], Mi[k + 1, j], sw, pr, pi, nf)
            for m in range(nu):
                _swap_eliminate(Xr[k, m], Xi[k, m], Xr[k + 1, m], Xi[k + 1, m], sw, pr, pi, nf)
        for q in range(nf):
            if Mr[n - 1, n - 1, q] == 0.0 and Mi[n - 1, n - 1, q] == 0.0:
                return False
        for k in range(n - 1, -1, -1):
            for m in range(nu):
                for q in range(nf):
                    ar_[q] = Xr[k, m, q]
                    ai_[q] = Xi[k, m, q]
                for j in range(k + 1, n):
                    for q in range(nf):
                        cr, ci, xr, xi = Mr[k, j, q], Mi[k, j, q], Xr[j, m, q], Xi[j, m, q]
                        ar_[q] -= cr * xr - ci * xi
                        ai_[q] -= cr * xi + ci * xr
                _cdiv(ar_, ai_, Mr[k, k], Mi[k, k], Xr[k, m], Xi[k, m], nf)
        for y in range(ny):
            for m in range(nu):
                for q in range(nf):
                    ar_[q] = D[y, m] + 0.0
                    ai_[q] = 0.0
                for i in range(n):
                    c = C[y, i]
                    for q in range(nf):
                        xr, xi = Xr[i, m, q], Xi[i, m, q]
                        ar_[q] += c * xr - 0.0 * xi
                        ai_[q] += c * xi + 0.0 * xr
                for q in range(nf):
                    out[f0 + q, y, m] = complex(ar_[q], ai_[q])
    return True


@njit(cache=True, inline="always")
def _swap_eliminate(ur, ui, vr, vi, sw, pr, pi, nf):  # pragma: no cover - compiled
    """One column of rows ``k`` (``u``) and ``k + 1`` (``v``) for the first ``nf`` lanes:
    swapped where ``sw``, then ``v -= p u`` (``p`` the pivot ratio, numba's complex
    product: real ``pr c_r - pi c_i``, imaginary ``pr c_i + pi c_r``)."""
    for q in range(nf):
        s = sw[q]
        a_r, a_i, b_r, b_i = ur[q], ui[q], vr[q], vi[q]
        cr = b_r if s else a_r
        ci = b_i if s else a_i
        er = a_r if s else b_r
        ei = a_i if s else b_i
        ur[q] = cr
        ui[q] = ci
        vr[q] = er - (pr[q] * cr - pi[q] * ci)
        vi[q] = ei - (pr[q] * ci + pi[q] * cr)


@njit(cache=True, error_model="numpy", inline="always")
def _cdiv(ar, ai, br, bi, outr, outi, nf):  # pragma: no cover - compiled
    """``out = a / b`` for the first ``nf`` lanes (real and imaginary parts apart):
    CPython's algorithm (``_Py_c_quot``), as numba compiles complex division, with both
    branches computed and one selected (the other's division by zero is discarded:
    ``error_model="numpy"``); NaN where a part of ``b`` is NaN."""
    for q in range(nf):
        a_r, a_i, b_r, b_i = ar[q], ai[q], br[q], bi[q]
        abr, abi = abs(b_r), abs(b_i)
        r1 = b_i / b_r
        d1 = b_r + b_i * r1
        x1r = (a_r + a_i * r1) / d1
        x1i = (a_i - a_r * r1) / d1
        r2 = b_r / b_i
        d2 = b_r * r2 + b_i
        x2r = (a_r * r2 + a_i) / d2
        x2i = (a_i * r2 - a_r) / d2
        first = abr >= abi
        second = abi >= abr
        outr[q] = x1r if first else (x2r if second else np.nan)
        outi[q] = x1i if first else (x2i if second else np.nan)


def zoh_integrals(A: np.ndarray, B: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """``(e^{A t}, int_0^t e^{A s} ds B)`` by one matrix exponential (Van Loan)."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A * t
    M[:n, n:] = B * t
    E = sla.expm(M)
    return E[:n, :n], E[:n, n:]


def unit_delay(dt: float) -> control.StateSpace:
    """``z^-1`` as a one-state system."""
    return control.ss([[0.0]], [[1.0]], [[1.0]], [[0.0]], dt)


def pure_delay(n: int, dt: float) -> control.StateSpace:
    """``z^-n`` as an ``n``-state shift register (``n = 0`` gives the identity)."""
    if n < 0:
        raise ValueError(f"delay must be >= 0 samples, got {n}")
    if n == 0:
        return gain(1.0, dt)
    A = np.eye(n, k=-1)
    B = np.zeros((n, 1))
    B[0, 0] = 1.0
    C = np.zeros((1, n))
    C[0, -1] = 1.0
    return control.ss(A, B, C, [[0.0]], dt)


def gain(k: float, dt: float) -> control.StateSpace:
    """A static gain ``k`` as a zero-state system."""
    return control.ss(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), [[float(k)]], dt)


def series(*systems: control.StateSpace) -> control.StateSpace:
    """Cascade ``systems[0]`` first, then ``systems[1]``, ...; returns the product."""
    out = systems[0]
    for s in systems[1:]:
        out = control.series(out, s)
    return out


def close_plant(ctrl: control.StateSpace, plant: control.StateSpace) -> tuple[np.ndarray, ...]:
    """Close ``plant`` (strictly proper) around the controller side ``ctrl``.

    ``ctrl`` has inputs ``(y, w)`` and outputs ``(u, z)``, the plant's ``n_y`` outputs
    and ``n_u`` inputs first. With ``D_p = 0`` there is no algebraic loop and the
    lower LFT is, in the states ``(x_p, x_k)``::

        x_p+ = (A_p + B_p D_uy C_p) x_p + B_p C_u x_k + B_p D_uw w
        x_k+ = B_y C_p x_p + A_k x_k + B_w w
        u    = D_uy C_p x_p + C_u x_k + D_uw w
        z    = D_zy C_p x_p + C_z x_k + D_zw w

    Returns ``(A, B, C, D)`` from ``w`` to all of ``ctrl``'s outputs ``(u, z)``. For the many plant cases of one
    controller: python-control's ``interconnect`` forms a linear loop by evaluating it
    state by state, which costs as much as the closed loop's eigenvalues.
    """
    Ap, Bp, Cp, Dp = (np.asarray(m, float) for m in (plant.A, plant.B, plant.C, plant.D))
    if np.any(Dp != 0):
        raise ValueError("close_plant needs a strictly proper plant (D = 0): the loop would be algebraic")
    ny, nu = Cp.shape[0], Bp.shape[1]
    Ak, Bk, Ck, Dk = (np.asarray(m, float) for m in (ctrl.A, ctrl.B, ctrl.C, ctrl.D))
    Ak = Ak.reshape(ctrl.nstates, ctrl.nstates)
    Bk, Ck = Bk.reshape(ctrl.nstates, -1), Ck.reshape(-1, ctrl.nstates)
    By, Bw = Bk[:, :ny], Bk[:, ny:]
    Cu, Cz = Ck[:nu], Ck[nu:]
    Duy, Duw, Dzy, Dzw = Dk[:nu, :ny], Dk[:nu, ny:], Dk[nu:, :ny], Dk[nu:, ny:]
    A = np.block([[Ap + Bp @ Duy @ Cp, Bp @ Cu], [By @ Cp, Ak]])
    B = np.vstack([Bp @ Duw, Bw])
    C = np.block([[Duy @ Cp, Cu], [Dzy @ Cp, Cz]])
    return A, B, C, np.vstack([Duw, Dzw])


@dataclass(frozen=True)
class PeakSearch:
    """The largest local maxima of a magnitude on a grid, each refined between its
    grid neighbours.

    Attributes
    ----------
    f_hz, magnitude : ``(n_peaks,)`` refined peak frequencies [Hz] and magnitudes,
        largest first.
    grid_magnitude : ``(n_peaks,)`` the magnitude at the grid point each peak was found at.
    """

    f_hz: np.ndarray
    magnitude: np.ndarray
    grid_magnitude: np.ndarray

    @property
    def peak(self) -> float:
        return float(self.magnitude[0]) if self.magnitude.size else 0.0


def resolve_peaks(magnitude: Callable[[np.ndarray], np.ndarray], f_hz: ArrayLike, *, values: ArrayLike | None = None,
                  top: int = 4, points: int = 41, levels: int = 4) -> PeakSearch:
    """Refine the ``top`` largest local maxima of ``magnitude`` on the grid ``f_hz``.

    A closed-loop pole at radius ``r`` from the unit circle makes a peak about
    ``(1 - r) / (2 pi dt)`` wide: 0.8 Hz for ``r = 0.9998`` at 26.4 kHz sampling, far
    narrower than any design grid, which then misses it (27.0 dB on the grid where the
    peak is 35.7 dB). Each maximum is bracketed by its grid neighbours and the bracket
    resampled with ``points`` points, ``levels`` times around the running maximum
    (a bracket shrinks ``(points - 1) / 2``-fold a level); ``magnitude`` is called
    once a level on all brackets together, and must accept any frequencies [Hz];
    ``values``, if given, is ``magnitude`` on ``f_hz`` already computed.
    """
    f = np.asarray(f_hz, float)
    m = np.asarray(magnitude(f) if values is None else values, float)
    if f.size < 3:
        k = np.array([int(np.argmax(m))]) if f.size else np.zeros(0, int)
        return PeakSearch(f[k], m[k], m[k])
    inner = np.nonzero((m[1:-1] >= m[:-2]) & (m[1:-1] >= m[2:]))[0] + 1
    ends = [i for i, ok in ((0, m[0] > m[1]), (f.size - 1, m[-1] > m[-2])) if ok]
    cand = np.concatenate([inner, np.array(ends, int)])
    cand = cand[np.argsort(m[cand])[::-1][:top]]
    lo = f[np.maximum(cand - 1, 0)]
    hi = f[np.minimum(cand + 1, f.size - 1)]
    best_f, best_m = f[cand].copy(), m[cand].copy()
    for _ in range(levels):
        grids = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, points)[None, :]
        vals = np.asarray(magnitude(grids.ravel()), float).reshape(grids.shape)
        j = np.argmax(vals, axis=1)
        rows = np.arange(cand.size)
        better = vals[rows, j] > best_m
        best_f = np.where(better, grids[rows, j], best_f)
        best_m = np.where(better, vals[rows, j], best_m)
        step = (hi - lo) / (points - 1)
        lo, hi = np.maximum(best_f - step, lo), np.minimum(best_f + step, hi)
    order = np.argsort(best_m)[::-1]
    return PeakSearch(best_f[order], best_m[order], m[cand][order])


def dc_gain(sys: control.StateSpace) -> float:
    """Static gain at ``z = 1`` of a SISO system without poles at 1."""
    return float(np.real(freqresp(sys, [0.0])[0]))


def spectral_radius(A: ArrayLike) -> float:
    """Largest eigenvalue modulus of ``A`` (0 for an empty matrix), from all its
    eigenvalues (LAPACK ``dgeev``, balanced, on a copy)."""
    A = np.array(A, dtype=float)
    if A.size == 0:
        return 0.0
    return float(np.max(np.abs(sla.eigvals(A, check_finite=False, overwrite_a=True))))


def db(x: ArrayLike) -> NDArray[np.float64]:
    """``20 log10 |x|`` [dB], with ``|x|`` floored at 1e-300 so that an exact zero
    gives -6000 dB rather than -inf."""
    return 20 * np.log10(np.maximum(np.abs(np.asarray(x)), 1e-300))
