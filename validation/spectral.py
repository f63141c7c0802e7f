"""PES variance from frequency responses and the disturbance spectra.

For a discrete LTI map ``H`` from a white sequence of variance ``s^2`` the output
variance is ``s^2 (1/pi) int_0^pi |H(e^jw)|^2 dw``; the benchmark's non-repeatable
sources are white (sensor noise, force) or white through the ZOH-discretised flutter
filters. The integral is taken on a grid that resolves the RDOB trenches.
"""

from __future__ import annotations

import numpy as np
import scipy.signal as sig

from validation.disturbances import DisturbanceModel, flutter_discrete

__all__ = ["flutter_psd", "integrate_variance", "variance_grid", "nrro_variance"]


def variance_grid(dt: float, period: int, *, n_base: int = 20000, per_harmonic: int = 40, halfwidth_hz: float = 8.0) -> np.ndarray:
    """0..Nyquist [Hz], uniform plus dense points around every rotation harmonic."""
    nyq = 0.5 / dt
    base = np.linspace(0.0, nyq, n_base)
    h = np.arange(0, period // 2 + 1) / (period * dt)
    off = np.linspace(-halfwidth_hz, halfwidth_hz, per_harmonic)
    f = np.concatenate([base, (h[:, None] + off[None, :]).ravel()])
    return np.unique(f[(f >= 0) & (f <= nyq)])


def integrate_variance(f_hz: np.ndarray, power: np.ndarray, dt: float) -> float:
    """``(1/pi) int_0^pi P dw`` with ``w = 2 pi f dt`` (trapezoid on the given grid)."""
    w = 2 * np.pi * np.asarray(f_hz) * dt
    return float(np.trapezoid(power, w) / np.pi)


def flutter_psd(model: DisturbanceModel, f_hz: np.ndarray, dt: float) -> np.ndarray:
    """``sum_i |F_i(e^jw)|^2`` of the flutter filters driven by unit-variance white noise."""
    w = 2 * np.pi * np.asarray(f_hz) * dt
    out = np.zeros(w.shape)
    for m in model.flutter:
        b, a = flutter_discrete(m, dt)
        _, h = sig.freqz(b, a, worN=w)
        out += np.abs(h) ** 2
    return out


def nrro_variance(
    f_hz: np.ndarray,
    t_force: np.ndarray,
    t_output: np.ndarray,
    t_noise: np.ndarray,
    model: DisturbanceModel,
    dt: float,
) -> dict[str, float]:
    """PES variance [track^2] from each non-repeatable source, given the closed-loop
    responses from force [A], output disturbance [track] and sensor noise [track] to
    the PES on ``f_hz``."""
    on = set(model.sources)
    out = {}
    out["force"] = (model.force_sigma**2 * integrate_variance(f_hz, np.abs(t_force) ** 2, dt)) if "force" in on else 0.0
    out["sensor_noise"] = (model.sensor_noise_sigma_track**2 * integrate_variance(f_hz, np.abs(t_noise) ** 2, dt)
                           if "sensor_noise" in on else 0.0)
    out["flutter"] = (integrate_variance(f_hz, np.abs(t_output) ** 2 * flutter_psd(model, f_hz, dt), dt)
                      if "flutter" in on else 0.0)
    out["total"] = out["force"] + out["sensor_noise"] + out["flutter"]
    return out
