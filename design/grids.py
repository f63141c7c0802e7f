"""Frequency grids [Hz] of a servo with a rotation period of ``N`` samples.

One family: each grid is a base grid up to Nyquist plus points at fixed offsets
around the rotation harmonics ``k / (N T)``, where the RDOB trenches and the RRO
live. The named grids differ only in their base, their offsets and whether the ends
``0`` and Nyquist are kept; :func:`around_harmonics` builds all of them.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "harmonics_hz",
    "around_harmonics",
    "harmonic_grid",
    "midway_grid",
    "variance_grid",
    "sensitivity_grid",
    "comb_grid",
    "check_grid",
    "CHECK_POINTS",
]


def harmonics_hz(dt: float, period: int, *, first: int = 1) -> np.ndarray:
    """The rotation harmonics ``k / (N T)`` [Hz], ``k = first .. N // 2``.

    Parameters
    ----------
    dt : float
        PES sample time ``T`` [s].
    period : int
        Samples per revolution ``N`` (the servo sectors) [-].
    first : int
        The first harmonic number (0 includes DC).
    """
    return np.arange(first, period // 2 + 1) / (period * dt)


def around_harmonics(
    dt: float,
    period: int,
    offsets_hz: np.ndarray,
    *,
    base: np.ndarray | None = None,
    first: int = 1,
    keep_zero: bool = False,
    keep_nyquist: bool = True,
    unique: bool = True,
) -> np.ndarray:
    """``base`` plus ``harmonic + offset`` for every harmonic and offset, inside
    ``(0, f_N)`` with the ends kept as asked (``f_N = 1/(2T)``).

    Parameters
    ----------
    dt, period : float, int
        PES sample time [s] and samples per revolution [-].
    offsets_hz : (n_o,) ndarray
        Offsets from each harmonic [Hz].
    base : (n_b,) ndarray, optional
        A grid the harmonic points are added to [Hz].
    first : int
        First harmonic number (see :func:`harmonics_hz`).
    keep_zero, keep_nyquist : bool
        Whether 0 Hz and the Nyquist frequency themselves stay in the grid.
    unique : bool
        Sort and drop repeated points (``numpy.unique``).
    """
    nyq = 0.5 / dt
    h = harmonics_hz(dt, period, first=first)
    f = (h[:, None] + np.asarray(offsets_hz, float)[None, :]).ravel()
    if base is not None:
        f = np.concatenate([base, f])
    lo = f >= 0 if keep_zero else f > 0
    hi = f <= nyq if keep_nyquist else f < nyq
    f = f[lo & hi]
    return np.unique(f) if unique else f


def harmonic_grid(dt: float, period: int, *, n_log: int = 1200, per_harmonic: int = 9,
                  halfwidth_hz: float = 6.0) -> np.ndarray:
    """The convex redesign's grid: ``n_log`` log-spaced points from 1 Hz, plus
    ``per_harmonic`` points spanning ``+-halfwidth_hz`` around every harmonic, inside
    ``(0, f_N)``; about ``n_log + (N/2) per_harmonic`` points."""
    base = np.logspace(0, np.log10(0.5 / dt), n_log)
    off = np.linspace(-halfwidth_hz, halfwidth_hz, per_harmonic)
    return around_harmonics(dt, period, off, base=base, keep_nyquist=False)


def midway_grid(dt: float, period: int) -> np.ndarray:
    """The frequencies midway between harmonics, ``(k + 1/2) / (N T)``,
    ``k = 0 .. N//2 - 1``, below Nyquist: where the CONTRACT's
    ``waterbed_amplification_db`` is measured."""
    f = (np.arange(period // 2) + 0.5) / (period * dt)
    return f[f < 0.5 / dt]


def variance_grid(dt: float, period: int, *, n_base: int = 20000, per_harmonic: int = 40,
                  halfwidth_hz: float = 8.0) -> np.ndarray:
    """``[0, f_N]`` uniform plus dense points around every harmonic (DC included): the
    grid PES variances are integrated on (it resolves the RDOB trenches)."""
    base = np.linspace(0.0, 0.5 / dt, n_base)
    off = np.linspace(-halfwidth_hz, halfwidth_hz, per_harmonic)
    return around_harmonics(dt, period, off, base=base, first=0, keep_zero=True)


def sensitivity_grid(dt: float, period: int) -> np.ndarray:
    """3000 log-spaced points from 1 Hz plus log-spaced offsets (0.01 to ~16 Hz, both
    sides, and the harmonic itself) around every harmonic: the seed figures' grid,
    which shows each trench's depth and width."""
    side = np.logspace(-2, 1.2, 12)
    offs = np.concatenate([-side[::-1], [0.0], side])
    return around_harmonics(dt, period, offs, base=np.logspace(0, np.log10(0.5 / dt), 3000))


def comb_grid(dt: float, period: int, alpha: float, *, per_harmonic: int = 16) -> np.ndarray:
    """Points spanning +-6 pole bandwidths ``(1 - alpha)/(2 pi T)`` around every
    harmonic (DC included), unsorted: what resolves the comb ``1 - z^-m Q`` of an RDOB
    with tuning parameter ``alpha``, eq. (36)."""
    bw = max(1 - alpha, 1e-4) / (2 * np.pi * dt)
    return around_harmonics(dt, period, np.linspace(-6, 6, per_harmonic) * bw, first=0, unique=False)


# Uniform points a limit sampled on a design grid is checked on besides (check_grid). On
# redesign_joint's convex candidate the largest mismatch term of (30) on 2000, 5000,
# 10 000, 20 000, 40 000 and 100 000 of them (with the design grid) was 0.7598, 0.7600,
# 0.76067 and then the same; 0.7145 on the design grid alone. nss_v1_redesign's: 0.3120,
# then 0.3122 from 5000 (0.2997 on its grid).
CHECK_POINTS = 10_000


def check_grid(f: np.ndarray, dt: float, *, points: int = CHECK_POINTS) -> np.ndarray:
    """``f`` plus ``points`` uniform points strictly inside ``(0, f_N)``, sorted: where a
    limit that a design imposes at the points of ``f`` is checked between them too (a
    zero-phase FIR numerator of ``2K + 1`` taps can swing between points spaced more
    than about ``1 / ((2K + 1) T)`` apart)."""
    inner = np.linspace(0.0, 0.5 / dt, points + 2)[1:-1]
    return np.unique(np.concatenate([np.asarray(f, float), inner]))
