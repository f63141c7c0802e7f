"""PES variance from frequency responses and the disturbance spectra.

For a discrete LTI map ``H`` driven by a stationary sequence of PSD ``Phi(e^jw)``
(normalised so that its variance is ``(1/pi) int_0^pi Phi dw``; ``s^2`` for white noise
of variance ``s^2``) the output variance is ``(1/pi) int_0^pi |H(e^jw)|^2 Phi dw``. The
non-repeatable sources are white, white through filters (the ZOH-discretised flutter
modes, a shaped part's transfer function: ``Phi = |F|^2``) or a PSD table ``S`` [unit^2/Hz]
(``Phi = S fs/2``); :mod:`validation.disturbances` holds them. The integral is taken on a
grid that resolves the RDOB trenches.
"""

from __future__ import annotations

import numpy as np
import scipy.signal as sig

from dualservo.validation.disturbances import DisturbanceModel, flutter_discrete

__all__ = ["flutter_psd", "integrate_variance", "nrro_variance", "nrro_weight", "rro_harmonic_power"]


def integrate_variance(f_hz: np.ndarray, power: np.ndarray, dt: float) -> float:
    """``(1/pi) int_0^pi P dw`` with ``w = 2 pi f dt`` (trapezoid on the given grid)."""
    w = 2 * np.pi * np.asarray(f_hz) * dt
    return float(np.trapezoid(power, w) / np.pi)


def flutter_psd(model: DisturbanceModel, f_hz: np.ndarray, dt: float) -> np.ndarray:
    """``sum_i |F_i(e^jw)|^2`` of the flutter filters driven by unit-variance white noise,
    on ``f_hz`` [Hz] at sample time ``dt`` [s]."""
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
    """PES variance [track^2] from each non-repeatable source, and their ``"total"``.

    Parameters
    ----------
    f_hz : (n_f,) ndarray
        Frequency grid [Hz], from 0 to Nyquist.
    t_force, t_output, t_noise : (n_f,) ndarray
        Closed-loop responses to the PES from the force [track/A], the output
        (head position) disturbance [-] and the sensor noise [-] on ``f_hz``.
    model : DisturbanceModel
        The disturbances; sources off give 0.
    dt : float
        PES sample time [s].

    Returns
    -------
    dict
        ``"force"``, ``"sensor_noise"``, ``"flutter"``, ``"windage"`` and ``"total"`` [track^2].
    """
    out = {}
    out["force"] = (integrate_variance(f_hz, np.abs(t_force) ** 2 * model.force.density(
        f_hz, dt, sigma=model.force_sigma), dt) if model.on("force") else 0.0)
    out["sensor_noise"] = (integrate_variance(f_hz, np.abs(t_noise) ** 2 * model.sensor_noise.density(f_hz, dt), dt)
                           if model.on("sensor_noise") else 0.0)
    out["flutter"] = (integrate_variance(f_hz, np.abs(t_output) ** 2 * flutter_psd(model, f_hz, dt), dt)
                      if model.on("flutter") else 0.0)
    out["windage"] = (integrate_variance(f_hz, np.abs(t_output) ** 2 * model.windage.density(f_hz, dt), dt)
                      if model.on("windage") else 0.0)
    out["total"] = out["force"] + out["sensor_noise"] + out["flutter"] + out["windage"]
    return out


def rro_harmonic_power(model: DisturbanceModel, period: int) -> tuple[np.ndarray, np.ndarray]:
    """Harmonic numbers ``k = 1 .. N/2 - 1`` and the expected RRO power at each [track^2].

    The sinusoids give ``A^2 / 2``, the sequence of one revolution (``period`` samples)
    ``2 |X_k|^2`` with ``X = fft / N``; their random relative phases make the powers
    add in expectation.

    Raises
    ------
    ValueError
        If the model's RRO sequence does not have ``period`` samples.
    """
    k = np.arange(1, (period + 1) // 2)
    p = np.zeros(k.size)
    if not model.on("rro"):
        return k, p
    for h, a in zip(model.rro.harmonics, model.rro.amplitudes_track):
        if 1 <= h < (period + 1) // 2:
            p[h - 1] += a * a / 2
    seq = model.rro.sequence(period)
    if seq is not None:
        X = np.fft.fft(seq) / period
        p += 2 * np.abs(X[k]) ** 2
    return k, p


def nrro_weight(f_hz: np.ndarray, pv_response: np.ndarray, model: DisturbanceModel, dt: float) -> np.ndarray:
    """Quadrature weights ``(1/pi) dw_i Phi_i`` [track^2 per unit |S|^2] of the NRRO at
    the PES on the grid ``f_hz`` [Hz]: flutter, sensor noise, the force through ``P_v``
    (``pv_response``, the VCM plant's response [track/A] on ``f_hz``) and windage, all
    output-additive, so that the PES variance is ``sum_i w_i |S_i|^2``."""
    w = 2 * np.pi * np.asarray(f_hz) * dt
    phi = np.zeros(w.size)
    if model.on("flutter"):
        phi += flutter_psd(model, f_hz, dt)
    if model.on("sensor_noise"):
        phi += model.sensor_noise.density(f_hz, dt)
    if model.on("force"):
        phi += model.force.density(f_hz, dt, sigma=model.force_sigma) * np.abs(pv_response) ** 2
    if model.on("windage"):
        phi += model.windage.density(f_hz, dt)
    dw = np.zeros(w.size)
    dw[1:] += 0.5 * np.diff(w)
    dw[:-1] += 0.5 * np.diff(w)
    return dw * phi / np.pi
