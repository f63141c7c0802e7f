"""The NSS benchmark's disturbances (``hdd_benchmark.md``, Ver.2 parameter file).

All random sequences are Gaussian, one per source, drawn from child generators of one
``numpy.random.SeedSequence`` so that every candidate sees the same realisation and a
source's sequence does not change when another source is switched off.

Sources and where they enter the loop:

* ``sensor_noise``: white, sigma 0.015 track per PES sample, added to the PES;
* ``force``: white at the input rate, sigma 1e-4 sqrt(Ts/Tu) A, added to the VCM current;
* ``flutter``: nine modes ``A_i 2 zeta_i w_i^2 / (s^2 + 2 zeta_i w_i s + w_i^2)``, each
  driven by its own unit-variance white sequence held over Ts, added to the head position;
* ``rro``: three sinusoids at the first rotation harmonics with uniform random phases,
  plus the 220-sample NSS sequence repeated every revolution, added to the head position.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from typing import Literal, get_args

import numpy as np
import scipy.signal as sig

__all__ = [
    "SOURCES",
    "FlutterMode",
    "DisturbanceModel",
    "Disturbances",
    "nss_rro_sequence",
    "generate",
    "flutter_discrete",
]

Source = Literal["sensor_noise", "force", "flutter", "rro"]
SOURCES: tuple[Source, ...] = get_args(Source)


@dataclass(frozen=True)
class FlutterMode:
    freq_hz: float
    damping: float
    peak_track: float


# hdd_benchmark.md, "Flutter modes".
NSS_FLUTTER = tuple(
    FlutterMode(f, z, a)
    for f, z, a in zip(
        (750, 780, 900, 1020, 1080, 1230, 1800, 3000, 5000),
        (0.01, 0.01, 0.01, 0.01, 0.005, 0.01, 0.005, 0.002, 0.002),
        (0.09, 0.17, 0.20, 0.17, 0.06, 0.09, 0.06, 0.06, 0.12),
    )
)
# hdd_benchmark.md, "RRO": harmonics 1-3 of the rotation, amplitudes in track.
NSS_RRO_HARMONICS = (1, 2, 3)
NSS_RRO_AMPLITUDES = (0.15, 0.03, 0.006)


def nss_rro_sequence() -> np.ndarray:
    """The benchmark's 220-sample RRO sequence [track] (shipped with the package)."""
    text = resources.files("dualservo.validation").joinpath("data/nss_rro_sequence.txt").read_text()
    return np.array([float(line) for line in text.splitlines() if line.strip() and not line.startswith("#")])


@dataclass(frozen=True)
class DisturbanceModel:
    """Which sources, their sizes and the random seed; defaults are the benchmark's."""

    sources: tuple[Source, ...] = SOURCES
    seed: int = 1
    sensor_noise_sigma_track: float = 0.015
    force_sigma_A: float = 1.0e-4
    input_rate_ratio: float = 1.0  # Ts/Tu; the seed design is single rate
    flutter: tuple[FlutterMode, ...] = NSS_FLUTTER
    rro_harmonics: tuple[int, ...] = NSS_RRO_HARMONICS
    rro_amplitudes_track: tuple[float, ...] = NSS_RRO_AMPLITUDES
    rro_sequence_scale: float = 1.0

    def __post_init__(self) -> None:
        unknown = set(self.sources) - set(SOURCES)
        if unknown:
            raise ValueError(f"unknown disturbance sources {sorted(unknown)}; known: {list(SOURCES)}")
        if self.sensor_noise_sigma_track < 0 or self.force_sigma_A < 0:
            raise ValueError("noise standard deviations must be >= 0")
        if any(a < 0 for a in self.rro_amplitudes_track) or any(m.peak_track < 0 for m in self.flutter):
            raise ValueError("amplitudes must be >= 0")

    @property
    def force_sigma(self) -> float:
        return self.force_sigma_A * np.sqrt(self.input_rate_ratio)


@dataclass(frozen=True)
class Disturbances:
    """Sampled disturbance sequences, shape (n,) each, at the PES sample time."""

    force_A: np.ndarray
    output_track: np.ndarray
    noise_track: np.ndarray
    flutter_track: np.ndarray
    rro_track: np.ndarray
    dt: float

    @property
    def n(self) -> int:
        return self.force_A.size


def flutter_discrete(mode: FlutterMode, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """ZOH discretisation ``(b, a)`` of one flutter mode (input held over ``dt``)."""
    w = 2 * np.pi * mode.freq_hz
    num = [mode.peak_track * 2 * mode.damping * w * w]
    den = [1.0, 2 * mode.damping * w, w * w]
    b, a, _ = sig.cont2discrete((num, den), dt, method="zoh")
    return np.ravel(b), np.ravel(a)


def generate(model: DisturbanceModel, dt: float, n: int, *, period: int = 220) -> Disturbances:
    """Draw ``n`` samples of every source at sample time ``dt`` [s]."""
    if n < 1:
        raise ValueError(f"need at least one sample, got {n}")
    children = np.random.SeedSequence(model.seed).spawn(len(SOURCES) + len(model.flutter) + 1)
    gens = {s: np.random.default_rng(c) for s, c in zip(SOURCES, children)}
    on = set(model.sources)
    zeros = np.zeros(n)
    noise = gens["sensor_noise"].standard_normal(n) * model.sensor_noise_sigma_track if "sensor_noise" in on else zeros
    force = gens["force"].standard_normal(n) * model.force_sigma if "force" in on else zeros
    flutter = np.zeros(n)
    if "flutter" in on:
        for m, child in zip(model.flutter, children[len(SOURCES):]):
            b, a = flutter_discrete(m, dt)
            flutter += sig.lfilter(b, a, np.random.default_rng(child).standard_normal(n))
    rro = np.zeros(n)
    if "rro" in on:
        k = np.arange(n)
        phases = gens["rro"].uniform(0, 2 * np.pi, len(model.rro_harmonics))
        for h, amp, ph in zip(model.rro_harmonics, model.rro_amplitudes_track, phases):
            rro += amp * np.sin(2 * np.pi * h * k / period + ph)
        seq = nss_rro_sequence()
        if model.rro_sequence_scale != 0.0:
            if seq.size != period:
                raise ValueError(f"the NSS RRO sequence has {seq.size} samples per revolution, the period is {period}")
            rro += model.rro_sequence_scale * np.resize(seq, n)
    return Disturbances(force, flutter + rro, noise, flutter, rro, dt)
