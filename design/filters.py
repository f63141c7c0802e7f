"""Filters of the seed design: integrator, lag compensator, notches, and the zero-phase
filters of the enhanced RDOB (eq. (37), (38)).

A *zero-phase* filter ``q(z, z^-1)`` is stored as a causal part and an anti-causal FIR
part, ``q = q_causal(z^-1) * sum_i a_i z^i``; its ``advance`` (the largest power of
``z``) is the number of forward steps it must borrow from the ``z^-N`` delay of the
RDOB to be implemented causally (report, below eq. (37)).
"""

from __future__ import annotations

from dataclasses import dataclass
from math import comb
from typing import Literal

import control
import numpy as np
import scipy.signal as sig

__all__ = [
    "integrator",
    "lag_compensator",
    "notch",
    "NotchSpec",
    "notch_bank",
    "ZeroPhaseFilter",
    "zero_phase_lowpass",
    "butterworth_bandpass",
    "zero_phase_bandpass",
    "zero_phase_from_causal",
    "zero_phase_product",
]


def integrator(dt: float) -> control.StateSpace:
    """Desired VCM controller dynamics, eq. (11): ``u_v = T z / (z - 1) u``.

    Realised as ``x+ = x + u``, ``u_v = T x + T u``.
    """
    return control.ss([[1.0]], [[1.0]], [[dt]], [[dt]], dt)


def lag_compensator(
    f_zero_hz: float,
    f_pole_hz: float,
    dt: float,
    *,
    method: Literal["zoh", "tustin"] = "zoh",
) -> control.StateSpace:
    """Lag ``(1 + s/w_z) / (1 + s/w_p)`` with ``f_pole < f_zero`` (unit static gain).

    The PZT loop's desired controller dynamics (report section 3.3); the corner
    frequencies are the report's tuning knobs, not printed. ``method`` is the
    discretisation (MATLAB's ``c2d`` default is ZOH).
    """
    if not 0 < f_pole_hz < f_zero_hz:
        raise ValueError(
            f"a lag compensator needs 0 < f_pole < f_zero, got f_pole={f_pole_hz}, f_zero={f_zero_hz}"
        )
    wz, wp = 2 * np.pi * f_zero_hz, 2 * np.pi * f_pole_hz
    cont = control.tf([1 / wz, 1.0], [1 / wp, 1.0])
    disc = control.c2d(cont, dt, method="zoh" if method == "zoh" else "tustin")
    return control.tf2ss(disc)


@dataclass(frozen=True)
class NotchSpec:
    """A second-order section with unit static gain,
    ``(w_p^2 / w_z^2) (s^2 + 2 zeta_z w_z s + w_z^2) / (s^2 + 2 zeta_p w_p s + w_p^2)``.

    With ``pole_freq_hz`` unset (``w_p = w_z``) it is a notch of depth
    ``zeta_zero / zeta_pole`` at ``freq_hz``; with it set, the general biquad that HDD
    servo firmware uses to phase-stabilise a resonance.
    """

    freq_hz: float
    zeta_zero: float
    zeta_pole: float
    pole_freq_hz: float | None = None

    def __post_init__(self) -> None:
        if not self.freq_hz > 0 or (self.pole_freq_hz is not None and not self.pole_freq_hz > 0):
            raise ValueError(f"notch frequencies must be > 0 Hz, got {self}")
        if not (0 <= self.zeta_zero and self.zeta_pole > 0):
            raise ValueError(f"notch dampings must be zeta_zero >= 0, zeta_pole > 0, got {self}")

    @property
    def pole_hz(self) -> float:
        return self.freq_hz if self.pole_freq_hz is None else self.pole_freq_hz

    @property
    def depth_db(self) -> float:
        """Depth at the centre of a plain notch (``pole_freq_hz`` unset)."""
        return float(20 * np.log10(max(self.zeta_zero, 1e-300) / self.zeta_pole))


def notch(spec: NotchSpec, dt: float) -> control.StateSpace:
    """Tustin discretisation prewarped at the zero frequency, unit static gain.

    A centre at or above Nyquist would alias; it is refused, as are dampings so large
    that the coefficients overflow (``ValueError``).
    """
    nyq = 0.5 / dt
    if spec.freq_hz >= nyq or spec.pole_hz >= nyq:
        raise ValueError(f"notch at {spec.freq_hz} / {spec.pole_hz} Hz is not below Nyquist {nyq:.1f} Hz")
    wz, wp = 2 * np.pi * spec.freq_hz, 2 * np.pi * spec.pole_hz
    c = wz / np.tan(wz * dt / 2)  # s = c (z - 1)/(z + 1)

    def quad(zeta: float, w: float) -> np.ndarray:
        # (s^2 + 2 zeta w s + w^2) with s = c (z-1)/(z+1), times (z+1)^2
        return np.array(
            [c * c + 2 * zeta * w * c + w * w, 2 * (w * w - c * c), c * c - 2 * zeta * w * c + w * w]
        )

    num, den = quad(spec.zeta_zero, wz), quad(spec.zeta_pole, wp) * (wz * wz) / (wp * wp)
    if not (np.all(np.isfinite(num)) and np.all(np.isfinite(den)) and den[0] != 0):
        raise ValueError(
            f"notch at {spec.freq_hz} / {spec.pole_hz} Hz with damping {spec.zeta_zero} / {spec.zeta_pole}: its "
            "Tustin coefficients overflow; give dampings of order 1 or below"
        )
    return control.tf2ss(control.tf(num / den[0], den / den[0], dt))


def notch_bank(specs: tuple[NotchSpec, ...], dt: float) -> control.StateSpace:
    """Cascade of notches (identity when ``specs`` is empty)."""
    out = control.ss([], [], [], [[1.0]], dt)
    for s in specs:
        out = control.series(out, notch(s, dt))
    return out


@dataclass(frozen=True)
class ZeroPhaseFilter:
    """A non-causal filter ``q = [b(z^-1)/a(z^-1)] * sum_{i=0}^{advance} fir[i] z^{advance - i}``.

    ``fir`` holds the anti-causal FIR read as a causal FIR delayed by ``advance``
    samples, so ``z^-advance q`` is causal with numerator ``conv(b, fir)``.

    Attributes
    ----------
    b, a : ndarray
        Causal IIR part in powers of ``z^-1`` (``a[0] = 1``).
    fir : ndarray, shape (advance + 1,)
        FIR taps in powers of ``z^-1`` of ``z^-advance q_anticausal``.
    advance : int
        Forward steps to borrow from the RDOB delay.
    truncation_error : float
        Bound on ``max_w |q_exact - q|`` from truncating an IIR anti-causal part.
    """

    b: np.ndarray
    a: np.ndarray
    fir: np.ndarray
    advance: int
    truncation_error: float = 0.0
    label: str = ""

    def response(self, f_hz: np.ndarray, dt: float) -> np.ndarray:
        """``q(e^{jw}, e^{-jw})`` (complex; real for an exactly zero-phase filter)."""
        w = 2 * np.pi * np.asarray(f_hz, float) * dt
        hc = _freqz(self.b, self.a, w)
        hf = _freqz(self.fir, np.ones(1), w)
        return hc * hf * np.exp(1j * w * self.advance)

    def delayed_causal(self) -> tuple[np.ndarray, np.ndarray]:
        """``(num, den)`` of the causal filter ``z^-advance q`` in powers of ``z^-1``."""
        return np.convolve(self.b, self.fir), np.asarray(self.a, float)


def _freqz(b: np.ndarray, a: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``b(e^-jw) / a(e^-jw)``: :func:`scipy.signal.freqz` on the frequencies ``w``
    [rad/sample], its operations in its order (bit for bit, ``tests/test_filters.py``)
    without its array-API dispatch, which cost 80 % of its time on the few points a
    margin search asks for."""
    zm1 = np.exp(-1j * (2 * np.pi * np.atleast_1d(np.asarray(w, float)) / (2 * np.pi)))  # freqz's w * 2 pi / fs
    return _horner(np.asarray(b, float), zm1) / _horner(np.asarray(a, float), zm1)


def _horner(c: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``sum_k c[k] x^k`` by Horner's rule from the last coefficient (numpy's polyval
    order, as :func:`scipy.signal.freqz` evaluates it)."""
    h = np.broadcast_to(np.asarray(c[-1], x.dtype), x.shape)
    for ck in c[-2::-1]:
        h = ck + h * x
    return h


def zero_phase_lowpass(n0: int) -> ZeroPhaseFilter:
    """Eq. (37): ``q0 = (1 + z^-1)^n0 (1 + z)^n0 / 4^n0``, an FIR with ``2 n0 + 1`` taps.

    Its response is ``cos(w/2)^(2 n0)``, real and non-negative; ``n0 = 0`` is 1.
    """
    if n0 < 0:
        raise ValueError(f"n0 must be >= 0, got {n0}")
    taps = np.array([comb(2 * n0, i) for i in range(2 * n0 + 1)], float) / 4.0**n0
    return ZeroPhaseFilter(np.array([1.0]), np.array([1.0]), taps, n0, 0.0, f"q0(n0={n0})")


def lowpass_order_for_cutoff(cutoff_hz: float, dt: float) -> int:
    """The order ``n0`` of eq. (37) whose ``|q0| = cos(pi f T)^(2 n0)`` is nearest
    ``1/sqrt(2)`` at ``cutoff_hz`` [Hz] (sample time ``dt`` [s]), at least 1.

    Raises
    ------
    ValueError
        If ``cutoff_hz`` is not in ``(0, 1/(2 dt))``.
    """
    if not 0 < cutoff_hz < 0.5 / dt:
        raise ValueError(f"the q0 cut-off must be in (0, {0.5 / dt:.1f}) Hz, got {cutoff_hz}")
    return max(1, round(np.log(0.5**0.5) / (2 * np.log(np.cos(np.pi * cutoff_hz * dt)))))


def butterworth_bandpass(
    order: int, f_low_hz: float, f_high_hz: float, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """``bp(z^-1)``: a digital Butterworth band-pass (scipy's ``butter``).

    ``order`` is the prototype order, so the filter has ``2 order`` poles; the seed's
    2nd-order 720-3600 Hz design at 26.4 kHz gives its printed ``bp_sim``.
    """
    nyq = 0.5 / dt
    if not 0 < f_low_hz < f_high_hz < nyq:
        raise ValueError(
            f"band edges must satisfy 0 < low < high < Nyquist ({nyq:.1f} Hz), "
            f"got low={f_low_hz}, high={f_high_hz}"
        )
    b, a = sig.butter(order, [f_low_hz, f_high_hz], btype="bandpass", fs=1.0 / dt)
    return b, a


def zero_phase_bandpass(
    order: int, f_low_hz: float, f_high_hz: float, dt: float, *, max_advance: int, tol: float = 1e-9
) -> ZeroPhaseFilter:
    """Eq. (38): ``bp(z, z^-1) = bp(z) bp(z^-1)``, with the anti-causal ``bp(z)``
    truncated to an FIR that fits in ``max_advance`` borrowed steps (see
    :func:`zero_phase_from_causal`)."""
    b, a = butterworth_bandpass(order, f_low_hz, f_high_hz, dt)
    return zero_phase_from_causal(b, a, max_advance=max_advance, tol=tol, label=f"bp({f_low_hz:g}-{f_high_hz:g} Hz)")


def zero_phase_from_causal(
    b: np.ndarray, a: np.ndarray, *, max_advance: int, tol: float = 1e-9, label: str = ""
) -> ZeroPhaseFilter:
    """``G(z) G(z^-1)`` of a stable causal ``G = b/a`` (powers of ``z^-1``): real and
    equal to ``|G|^2`` on the unit circle.

    The anti-causal ``G(z)`` is the impulse response of ``G`` reversed in time, cut at
    the first length whose discarded tail has l1-norm below ``tol``, or at
    ``max_advance + 1`` taps if that comes first; ``truncation_error`` is that tail
    times ``max|G|``, a bound on the response error.
    """
    b = np.asarray(b, float)
    a = np.asarray(a, float)
    if a.size > 1 and np.any(np.abs(np.roots(a)) >= 1):
        raise ValueError(f"{label or 'G'}: the causal part must be stable to take G(z) G(1/z)")
    n_max = max_advance + 1
    n_long = max(4 * n_max, 4096)
    imp = np.zeros(n_long)
    imp[0] = 1.0
    h = sig.lfilter(b, a, imp)
    tail = np.cumsum(np.abs(h[::-1]))[::-1]  # tail[i] = sum_{k>=i} |h_k|
    below = np.nonzero(tail < tol)[0]
    n = int(min(below[0] if below.size else n_long, n_max))
    # |G(z) (G(1/z) - G_cut(1/z))| <= max|G| * tail; max|G| on a 16384-point grid.
    peak = float(np.max(np.abs(sig.freqz(b, a, worN=16384)[1])))
    err = float(tail[n]) * peak if n < n_long else 0.0
    fir = h[:n][::-1].copy()  # z^-(n-1) * sum_k h_k z^k
    return ZeroPhaseFilter(b, a, fir, n - 1, err, label)


def zero_phase_product(*filters: ZeroPhaseFilter) -> ZeroPhaseFilter:
    """Product of zero-phase filters (the RDOB's ``q0 * bp``)."""
    b, a, fir = np.array([1.0]), np.array([1.0]), np.array([1.0])
    adv, err = 0, 0.0
    for q in filters:
        b, a = np.convolve(b, q.b), np.convolve(a, q.a)
        fir = np.convolve(fir, q.fir)
        adv += q.advance
        err += q.truncation_error
    return ZeroPhaseFilter(b, a, fir, adv, err, " * ".join(q.label for q in filters))

