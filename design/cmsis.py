"""CMSIS-DSP's filter arithmetic, reproduced step by step: the reference against which
``filters.h``'s coefficients are checked bit for bit.

Each function runs one filter over a signal exactly as the generic C of CMSIS-DSP
(``Source/FilteringFunctions``, ``Source/BasicMathFunctions``; the Cortex-M
DSP-extension code paths compute the same bits) does, from a zero state:

- :func:`biquad_df1_q15` -- ``arm_biquad_cascade_df1_q15``: per stage
  ``acc = b0 x[n] + b1 x[n-1] + b2 x[n-2] + a1 y[n-1] + a2 y[n-2]`` summed exactly in
  64 bits, ``y[n] = sat16(acc >> (15 - postShift))`` (an arithmetic shift: truncation
  towards minus infinity), coefficients ``{b0, 0, b1, b2, a1, a2}`` per stage;
- :func:`biquad_df1_q31` -- ``arm_biquad_cascade_df1_q31``: the same in 64 bits with
  ``y[n] = (int32)(acc >> (31 - postShift))`` (no saturation: the output wraps),
  coefficients ``{b0, b1, b2, a1, a2}``;
- :func:`biquad_df1_f32`, :func:`biquad_df2t_f32` -- ``arm_biquad_cascade_df1_f32`` and
  ``arm_biquad_cascade_df2T_f32`` in single precision (CMSIS's build may reassociate
  the sums, so these agree with CMSIS to float rounding, not bit for bit);
- :func:`fir_q15`, :func:`fir_q31` -- ``arm_fir_q15`` / ``arm_fir_q31``: coefficients
  stored time-reversed, ``sat16(acc >> 15)`` / ``(int32)(acc >> 31)``;
- :func:`scale_q15`, :func:`scale_q31` -- ``arm_scale_q15`` / ``arm_scale_q31``.

CMSIS's sign of the feedback coefficients is the opposite of scipy's: its ``a1``,
``a2`` are *added* (``y[n] = ... + a1 y[n-1] + a2 y[n-2]``), so ``a1_cmsis = -a1``.
The Helium (MVE) code paths round their accumulators differently and are not
reproduced.

:func:`delta_q15` and :func:`delta_q31` are the project's own delta-operator section
(:mod:`design.fixed_point`), for the sections CMSIS's direct form cannot hold in Q15;
``filters.h`` gives the same steps in C.

Signals are integer (or float32) numpy arrays; the integer arithmetic is done in
Python integers, so nothing here overflows that the C would not.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "biquad_df1_q15",
    "biquad_df1_q31",
    "biquad_df1_f32",
    "biquad_df2t_f32",
    "fir_q15",
    "fir_q31",
    "fir_f32",
    "scale_q15",
    "scale_q31",
    "delta_q15",
    "delta_q31",
    "DELTA_GUARD_BITS",
]

# Guard bits of the delta section's accumulators (below the signals' LSB).
DELTA_GUARD_BITS = 16


def _sat(v: int, bits: int) -> int:
    top = (1 << (bits - 1)) - 1
    return top if v > top else (-top - 1 if v < -top - 1 else v)


def _wrap(v: int, bits: int) -> int:
    """Two's-complement wrap to ``bits`` (what the C's cast or overflow does)."""
    m = 1 << bits
    v &= m - 1
    return v - m if v >= m >> 1 else v


def _ints(x: ArrayLike) -> list[int]:
    return [int(v) for v in np.asarray(x).ravel()]


def biquad_df1_q15(coeffs: ArrayLike, post_shift: int, x: ArrayLike) -> np.ndarray:
    """``arm_biquad_cascade_df1_q15`` over ``x`` from a zero state.

    Parameters
    ----------
    coeffs : (6 n_stages,) array_like of int16
        ``{b0, 0, b1, b2, a1, a2}`` per stage, CMSIS's sign of ``a1``, ``a2``.
    post_shift : int
        ``postShift`` of ``arm_biquad_casd_df1_inst_q15`` (coefficients are
        ``c * 2^(15 - postShift)``).
    x : (n,) array_like of int16
        Input in Q15.

    Returns
    -------
    y : (n,) ndarray of int16
    """
    c = _ints(coeffs)
    shift = 15 - int(post_shift)
    sig = _ints(x)
    for k in range(0, len(c), 6):
        b0, _, b1, b2, a1, a2 = c[k : k + 6]
        x1 = x2 = y1 = y2 = 0
        out = []
        for xn in sig:
            acc = b0 * xn + b1 * x1 + b2 * x2 + a1 * y1 + a2 * y2
            yn = _sat(acc >> shift, 16)
            x2, x1, y2, y1 = x1, xn, y1, yn
            out.append(yn)
        sig = out
    return np.array(sig, np.int16)


def biquad_df1_q31(coeffs: ArrayLike, post_shift: int, x: ArrayLike) -> np.ndarray:
    """``arm_biquad_cascade_df1_q31`` over ``x`` from a zero state: coefficients
    ``{b0, b1, b2, a1, a2}`` per stage (int32, ``c * 2^(31 - postShift)``), input and
    output int32 in Q31."""
    c = _ints(coeffs)
    shift = 31 - int(post_shift)
    sig = _ints(x)
    for k in range(0, len(c), 5):
        b0, b1, b2, a1, a2 = c[k : k + 5]
        x1 = x2 = y1 = y2 = 0
        out = []
        for xn in sig:
            acc = _wrap(b0 * xn + b1 * x1 + b2 * x2 + a1 * y1 + a2 * y2, 64)
            yn = _wrap(acc >> shift, 32)
            x2, x1, y2, y1 = x1, xn, y1, yn
            out.append(yn)
        sig = out
    return np.array(sig, np.int32)


def biquad_df1_f32(coeffs: ArrayLike, x: ArrayLike) -> np.ndarray:
    """``arm_biquad_cascade_df1_f32`` over ``x`` from a zero state (``{b0, b1, b2, a1, a2}``
    per stage, CMSIS's sign), in single precision."""
    c = np.asarray(coeffs, np.float32).reshape(-1, 5)
    sig = np.asarray(x, np.float32).copy()
    for b0, b1, b2, a1, a2 in c:
        x1 = x2 = y1 = y2 = np.float32(0)
        for n, xn in enumerate(sig):
            yn = b0 * xn + b1 * x1 + b2 * x2 + a1 * y1 + a2 * y2
            x2, x1, y2, y1 = x1, xn, y1, yn
            sig[n] = yn
    return sig


def biquad_df2t_f32(coeffs: ArrayLike, x: ArrayLike) -> np.ndarray:
    """``arm_biquad_cascade_df2T_f32`` over ``x`` from a zero state: per stage
    ``y = b0 x + d1``, ``d1 = b1 x + a1 y + d2``, ``d2 = b2 x + a2 y``."""
    c = np.asarray(coeffs, np.float32).reshape(-1, 5)
    sig = np.asarray(x, np.float32).copy()
    for b0, b1, b2, a1, a2 in c:
        d1 = d2 = np.float32(0)
        for n, xn in enumerate(sig):
            yn = b0 * xn + d1
            d1 = b1 * xn + a1 * yn + d2
            d2 = b2 * xn + a2 * yn
            sig[n] = yn
    return sig


def _fir(coeffs: ArrayLike, x: ArrayLike) -> list[int]:
    """Exact ``sum_k b[k] x[n-k]`` with CMSIS's time-reversed ``coeffs``."""
    b = np.asarray(_ints(coeffs)[::-1], dtype=object)
    xs = np.asarray(_ints(x), dtype=object)
    return [int(v) for v in np.convolve(xs, b)[: xs.size]]


def fir_q15(coeffs: ArrayLike, x: ArrayLike) -> np.ndarray:
    """``arm_fir_q15`` from a zero state: ``coeffs`` time-reversed
    (``{b[numTaps-1], ..., b[0]}``, int16 Q15), ``y = sat16(acc >> 15)``."""
    return np.array([_sat(a >> 15, 16) for a in _fir(coeffs, x)], np.int16)


def fir_q31(coeffs: ArrayLike, x: ArrayLike) -> np.ndarray:
    """``arm_fir_q31`` from a zero state: ``y = (int32)(acc >> 31)``, ``acc`` 64 bits."""
    return np.array([_wrap(_wrap(a, 64) >> 31, 32) for a in _fir(coeffs, x)], np.int32)


def fir_f32(coeffs: ArrayLike, x: ArrayLike) -> np.ndarray:
    """``arm_fir_f32`` from a zero state, in double then rounded (a float reference)."""
    b = np.asarray(coeffs, float)[::-1]
    xs = np.asarray(x, float)
    return np.convolve(xs, b)[: xs.size].astype(np.float32)


def scale_q15(x: ArrayLike, scale_fract: int, shift: int) -> np.ndarray:
    """``arm_scale_q15``: ``sat16((x * scaleFract) >> (15 - shift))``, i.e. ``x`` times
    ``scaleFract * 2^(shift - 15)``; ``shift <= 15``."""
    if shift > 15:
        raise ValueError(f"arm_scale_q15 needs shift <= 15, got {shift}")
    k = 15 - int(shift)
    return np.array([_sat((v * int(scale_fract)) >> k, 16) for v in _ints(x)], np.int16)


def scale_q31(x: ArrayLike, scale_fract: int, shift: int) -> np.ndarray:
    """``arm_scale_q31``: ``((x * scaleFract) >> 32)`` shifted left by ``shift + 1``
    (saturating) or right by ``-(shift + 1)``, i.e. ``x`` times
    ``scaleFract * 2^(shift - 31)``."""
    k = int(shift) + 1
    out = []
    for v in _ints(x):
        t = (v * int(scale_fract)) >> 32
        if k >= 0:
            y = t << k
            out.append(y if -(1 << 31) <= y < (1 << 31) else ((1 << 31) - 1 if t >= 0 else -(1 << 31)))
        else:
            out.append(t >> -k)
    return np.array(out, np.int32)


def _term(q: int, shift: int, v: int, frac_bits: int) -> int:
    """``q 2^(shift - frac_bits) v`` at ``DELTA_GUARD_BITS`` below the signal LSB, rounded
    half up."""
    k = frac_bits - shift - DELTA_GUARD_BITS
    p = q * v
    return p << -k if k <= 0 else (p + (1 << (k - 1))) >> k


def _delta(coeffs: ArrayLike, shifts: ArrayLike, x: ArrayLike, frac_bits: int, out_bits: int) -> list[int]:
    c, s = _ints(coeffs), _ints(shifts)
    g = DELTA_GUARD_BITS
    half = 1 << (g - 1)
    sig = _ints(x)
    for k in range(0, len(c), 5):
        (qb1, qb0, qg2, qg1, qg0), (sb1, sb0, sg2, sg1, sg0) = c[k : k + 5], s[k : k + 5]
        w1 = w2 = 0
        out = []
        for xn in sig:
            acc = (xn << g) - _term(qb1, sb1, w1, frac_bits) - _term(qb0, sb0, w2, frac_bits)
            e = _sat((acc + half) >> g, 32)
            acc = _term(qg2, sg2, e, frac_bits) + _term(qg1, sg1, w1, frac_bits) + _term(qg0, sg0, w2, frac_bits)
            out.append(_sat((acc + half) >> g, out_bits))
            w2 = _sat(w2 + w1, 32)
            w1 = _sat(w1 + e, 32)
        sig = out
    return sig


def delta_q15(coeffs: ArrayLike, shifts: ArrayLike, x: ArrayLike) -> np.ndarray:
    """The delta-operator sections of :mod:`design.fixed_point` in Q15, from a zero state.

    Per section, with ``s^-1`` the delayed accumulator ``w[n+1] = w[n] + v[n]``:
    ``e = x - beta1 w1 - beta0 w2``, ``y = gamma2 e + gamma1 w1 + gamma0 w2``, then
    ``w2 += w1``, ``w1 += e``. Each coefficient ``c = q 2^(shift - 15)`` has its own shift.
    ``x``, ``y`` int16; ``e``, ``w1``, ``w2`` int32 with the LSB of ``x`` (16 bits of
    headroom), saturating; every product is rounded to ``DELTA_GUARD_BITS`` below that
    LSB and each sum rounded (half up) to the LSB.

    Parameters
    ----------
    coeffs : (5 n_sections,) array_like of int16
        ``{beta1, beta0, gamma2, gamma1, gamma0}`` per section.
    shifts : (5 n_sections,) array_like of int
        Each coefficient's shift.
    x : (n,) array_like of int16
    """
    return np.array(_delta(coeffs, shifts, x, 15, 16), np.int16)


def delta_q31(coeffs: ArrayLike, shifts: ArrayLike, x: ArrayLike) -> np.ndarray:
    """:func:`delta_q15` in Q31: int32 coefficients, signals and states (no headroom:
    the firmware scales the signals), 64-bit accumulators."""
    return np.array(_delta(coeffs, shifts, x, 31, 32), np.int32)
