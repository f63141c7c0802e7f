"""Gain and phase margins of discrete SISO loops with lightly damped resonances.

python-control's ``margin`` finds discrete crossovers from polynomial roots; on the
high-order loops of an HDD servo (resonances with damping 0.005, a 220-sample
repetitive delay) it both misses and invents crossovers. Here the loop is evaluated
in state space on a dense grid that is refined around every lightly damped pole,
every sign change of ``|L| - 1`` and of ``Im L`` (with ``Re L < 0``) is bracketed, and
each crossing is solved to machine precision with Brent's method on the exact
frequency response.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import control
import numpy as np
from scipy.optimize import brentq

from dualservo.design.lti import freqresp

__all__ = ["Crossing", "Margins", "margins", "margin_grid"]


@dataclass(frozen=True)
class Crossing:
    """One crossover: frequency [Hz] and the margin there (dB for gain, deg for phase)."""

    freq_hz: float
    margin: float


@dataclass(frozen=True)
class Margins:
    """Classical stability margins of a loop ``L`` (negative feedback).

    ``gain_margin_db`` is ``-20 log10 |L|`` at the phase crossover closest to instability
    (smallest ``|GM|`` in dB, as MATLAB's ``margin`` reports); ``phase_margin_deg`` is
    ``180 + angle L`` (wrapped to (-180, 180]) at the gain crossover with the smallest
    margin. Every crossing found is kept.
    """

    gain_margin_db: float
    gain_margin_hz: float
    phase_margin_deg: float
    phase_margin_hz: float
    phase_crossings: tuple[Crossing, ...]
    gain_crossings: tuple[Crossing, ...]

    def as_dict(self) -> dict[str, float]:
        return {
            "gain_margin_db": self.gain_margin_db,
            "gain_margin_hz": self.gain_margin_hz,
            "phase_margin_deg": self.phase_margin_deg,
            "phase_margin_hz": self.phase_margin_hz,
        }


def margin_grid(
    dt: float,
    *,
    poles: np.ndarray | None = None,
    f_min_hz: float = 1.0,
    n_log: int = 6000,
    n_lin: int = 6000,
    near_unit_circle: float = 0.05,
    per_pole: int = 24,
) -> np.ndarray:
    """Frequencies [Hz] for crossover search: log + linear grids up to Nyquist, plus
    ``per_pole`` points spanning +-6 half-power bandwidths around each pole within
    ``near_unit_circle`` of the unit circle."""
    nyq = 0.5 / dt
    parts = [np.logspace(np.log10(f_min_hz), np.log10(nyq), n_log), np.linspace(f_min_hz, nyq, n_lin)]
    if poles is not None and poles.size:
        p = poles[(np.abs(poles) > 1 - near_unit_circle) & (np.imag(poles) >= 0)]
        f0 = np.abs(np.angle(p)) / (2 * np.pi * dt)
        bw = np.maximum((1 - np.minimum(np.abs(p), 1.0)) / (2 * np.pi * dt), 1e-3)
        offsets = np.linspace(-6, 6, per_pole)
        parts.append((f0[:, None] + bw[:, None] * offsets[None, :]).ravel())
    f = np.concatenate(parts)
    return np.unique(f[(f >= f_min_hz) & (f <= nyq)])


def _refine(fun: Callable[[float], float], a: float, b: float) -> float:
    fa, fb = fun(a), fun(b)
    if fa == 0:
        return a
    if fb == 0 or np.sign(fa) == np.sign(fb):
        return b
    return brentq(fun, a, b, xtol=1e-10, rtol=1e-13, maxiter=200)


def _refine_batched(
    fun: Callable[[np.ndarray], np.ndarray], a: np.ndarray, b: np.ndarray, fa: np.ndarray, fb: np.ndarray
) -> np.ndarray:
    """The roots in every bracket ``[a_i, b_i]`` (``fa``, ``fb`` of opposite signs) at once:
    the Illinois variant of regula falsi, each step one vectorised call of ``fun`` on the
    brackets not yet converged, to the tolerances :func:`_refine` gives ``brentq``."""
    a, b, fa, fb = (np.array(v, float) for v in (a, b, fa, fb))
    x = np.where(fa == 0, a, b)
    todo = (fa != 0) & (fb != 0) & (np.sign(fa) != np.sign(fb))
    side = np.zeros(a.shape, int)  # which end was kept last time (Illinois halves its value)
    for _ in range(200):
        if not todo.any():
            break
        i = np.nonzero(todo)[0]
        c = b[i] - fb[i] * (b[i] - a[i]) / (fb[i] - fa[i])
        c = np.where((c > a[i]) & (c < b[i]), c, 0.5 * (a[i] + b[i]))
        fc = np.asarray(fun(c), float)
        left = np.sign(fc) == np.sign(fa[i])  # the root is in [c, b]
        a[i], fa[i] = np.where(left, c, a[i]), np.where(left, fc, fa[i])
        b[i], fb[i] = np.where(left, b[i], c), np.where(left, fb[i], fc)
        # Illinois: halve the value at the end that stays twice running
        fb[i] = np.where(left & (side[i] == 1), 0.5 * fb[i], fb[i])
        fa[i] = np.where(~left & (side[i] == -1), 0.5 * fa[i], fa[i])
        side[i] = np.where(left, 1, -1)
        x[i] = c
        done = (fc == 0) | (b[i] - a[i] <= 2 * (1e-10 + 1e-13 * np.abs(c)))
        todo[i[done]] = False
    return x


def _solved(response: Callable[[np.ndarray], np.ndarray], fx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The crossings ``fx`` with ``L`` there (one call)."""
    return fx, (np.asarray(response(fx)) if fx.size else np.zeros(0, complex))


def margins(
    loop: control.StateSpace | Callable[[np.ndarray], np.ndarray],
    *,
    dt: float | None = None,
    f_min_hz: float = 1.0,
    grid_hz: np.ndarray | None = None,
    refine: Literal["brent", "batched"] = "brent",
) -> Margins:
    """Gain and phase margins of a discrete SISO loop ``L``.

    Parameters
    ----------
    loop : control.StateSpace or callable
        Open loop ``L(z)``: a discrete state-space system, or a vectorised function
        ``f_hz -> L(exp(j 2 pi f dt))`` (for loops whose repetitive parts are
        evaluated in closed form).
    dt : float, optional
        Sample time [s]; required with a callable.
    f_min_hz : float
        Lowest frequency searched [Hz]; crossovers below it are ignored.
    grid_hz : ndarray, optional
        Search grid; default :func:`margin_grid` with the loop's poles (state space)
        or the caller must pass one that resolves its resonances (callable).
    refine : {"brent", "batched"}
        How each bracketed crossing is solved: Brent's method crossing by crossing, or
        every crossing at once by a vectorised regula falsi (Illinois) to the same
        tolerances -- a few calls of ``loop`` on arrays instead of hundreds on single
        points, for loops whose evaluation costs mostly its call.

    Returns
    -------
    Margins
        NaN margins when there is no crossing of that kind (infinite margin).
    """
    if callable(loop) and not isinstance(loop, control.StateSpace):
        if dt is None or grid_hz is None:
            raise ValueError("a loop given as a function needs dt and grid_hz")
        response = loop
    else:
        dt = loop.dt
        if grid_hz is None:
            poles = np.linalg.eigvals(np.asarray(loop.A, float)) if np.size(loop.A) else None
            grid_hz = margin_grid(dt, poles=poles, f_min_hz=f_min_hz)
        sys = loop

        def response(x: np.ndarray) -> np.ndarray:
            return freqresp(sys, x)

    nyq = 0.5 / dt
    f = np.asarray(grid_hz, float)
    f = f[f >= f_min_hz]
    H = response(f)

    def at(x: float) -> complex:
        return complex(response(np.array([x]))[0])

    gain_x: list[Crossing] = []
    phase_x: list[Crossing] = []
    lm = np.log(np.abs(H))
    im = H.imag
    gi = np.nonzero(np.sign(lm[:-1]) * np.sign(lm[1:]) < 0)[0]
    pi = np.array([i for i in np.nonzero(np.sign(im[:-1]) * np.sign(im[1:]) < 0)[0]
                   if not (H[i].real >= 0 and H[i + 1].real >= 0)], int)
    if refine == "batched":
        for fx, v in zip(*_solved(response, _refine_batched(lambda x: np.log(np.abs(response(x))), f[gi], f[gi + 1],
                                                            lm[gi], lm[gi + 1]))):
            gain_x.append(Crossing(float(fx), float((np.degrees(np.angle(v)) % 360.0) - 180.0)))
        for fx, v in zip(*_solved(response, _refine_batched(lambda x: response(x).imag, f[pi], f[pi + 1],
                                                            im[pi], im[pi + 1]))):
            if v.real < 0:
                phase_x.append(Crossing(float(fx), float(-20 * np.log10(abs(v)))))
    else:
        for i in gi:
            fx = _refine(lambda x: np.log(abs(at(x))), f[i], f[i + 1])
            pm = (np.degrees(np.angle(at(fx))) % 360.0) - 180.0
            gain_x.append(Crossing(float(fx), float(pm)))
        for i in pi:
            fx = _refine(lambda x: at(x).imag, f[i], f[i + 1])
            v = at(fx)
            if v.real < 0:
                phase_x.append(Crossing(float(fx), float(-20 * np.log10(abs(v)))))
    # At Nyquist a real rational loop is real: a crossing if it is negative there.
    v_nyq = at(nyq)
    at_nyq = any(abs(c.freq_hz - nyq) <= 1e-9 * nyq for c in phase_x)
    if not at_nyq and f[-1] >= nyq * (1 - 1e-12) and v_nyq.real < 0 and abs(v_nyq.imag) <= 1e-9 * abs(v_nyq):
        phase_x.append(Crossing(float(nyq), float(-20 * np.log10(abs(v_nyq)))))

    if phase_x:
        g = min(phase_x, key=lambda c: abs(c.margin))
        gm, gm_f = g.margin, g.freq_hz
    else:
        gm, gm_f = float("nan"), float("nan")
    if gain_x:
        p = min(gain_x, key=lambda c: abs(c.margin))
        pm, pm_f = p.margin, p.freq_hz
    else:
        pm, pm_f = float("nan"), float("nan")
    return Margins(gm, gm_f, pm, pm_f, tuple(phase_x), tuple(gain_x))
