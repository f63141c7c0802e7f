"""PES variance from frequency responses and the disturbance spectra.

For a discrete LTI map ``H`` from a white sequence of variance ``s^2`` the output
variance is ``s^2 (1/pi) int_0^pi |H(e^jw)|^2 dw``; the benchmark's non-repeatable
sources are white (sensor noise, force) or white through the ZOH-discretised flutter
filters. The integral is taken on a grid that resolves the RDOB trenches.
"""

from __future__ import annotations

import numpy as np
import scipy.signal as sig

from dualservo.validation.disturbances import DisturbanceModel, flutter_discrete, nss_rro_sequence

__all__ = ["flutter_psd", "integrate_variance", "nrro_variance", "nrro_weight", "rro_harmonic_power"]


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


def rro_harmonic_power(model: DisturbanceModel, period: int) -> tuple[np.ndarray, np.ndarray]:
    """Harmonic numbers ``k = 1 .. N/2 - 1`` and the expected RRO power at each [track^2].

    The three sinusoids give ``A^2 / 2``, the NSS sequence ``2 |X_k|^2`` with
    ``X = fft / N``; their random relative phases make the powers add in expectation.
    """
    k = np.arange(1, (period + 1) // 2)
    p = np.zeros(k.size)
    if "rro" not in model.sources:
        return k, p
    for h, a in zip(model.rro_harmonics, model.rro_amplitudes_track):
        if 1 <= h < (period + 1) // 2:
            p[h - 1] += a * a / 2
    if model.rro_sequence_scale:
        X = np.fft.fft(model.rro_sequence_scale * nss_rro_sequence()) / period
        p += 2 * np.abs(X[k]) ** 2
    return k, p


def nrro_weight(f_hz: np.ndarray, pv_response: np.ndarray, model: DisturbanceModel, dt: float) -> np.ndarray:
    """Quadrature weights ``(1/pi) dw_i Phi_i`` [track^2 per unit |S|^2] of the NRRO at
    the PES on the grid ``f_hz`` [Hz]: flutter, sensor noise and the force through
    ``P_v`` (``pv_response``, the VCM plant's response on ``f_hz``), all output-additive,
    so that the PES variance is ``sum_i w_i |S_i|^2``."""
    on = set(model.sources)
    w = 2 * np.pi * np.asarray(f_hz) * dt
    phi = np.zeros(w.size)
    if "flutter" in on:
        phi += flutter_psd(model, f_hz, dt)
    if "sensor_noise" in on:
        phi += model.sensor_noise_sigma_track**2
    if "force" in on:
        phi += model.force_sigma**2 * np.abs(pv_response) ** 2
    dw = np.zeros(w.size)
    dw[1:] += 0.5 * np.diff(w)
    dw[:-1] += 0.5 * np.diff(w)
    return dw * phi / np.pi
