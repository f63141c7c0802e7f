"""A drive's disturbances: the data of every source, and one realisation of them.

All random sequences are Gaussian, one per source (and one per shaped part of a
source), drawn from child generators of one ``numpy.random.SeedSequence`` so that every
candidate sees the same realisation and a source's sequence does not change when
another source is switched off.

Sources and where they enter the loop (``hdd_benchmark.md``, "Disturbances", gives the
NSS benchmark's; ``problems/drives/nss_disturbances.toml`` holds its numbers):

* ``sensor_noise``: added to the PES [track];
* ``force``: added to the VCM current [A]; its white part's sigma is given at the input
  rate and scaled by ``sqrt(Ts/Tu)`` as the benchmark does (:attr:`DisturbanceModel.force_sigma`);
* ``flutter``: modes ``A_i 2 zeta_i w_i^2 / (s^2 + 2 zeta_i w_i s + w_i^2)``, each driven
  by its own unit-variance white sequence held over T, added to the head position [track];
* ``windage``: shaped noise (windage, fan-induced vibration) added to the head position
  like flutter [track];
* ``rro``: sinusoids at rotation harmonics with uniform random phases, plus a sequence
  of one revolution repeated every revolution, added to the head position [track].

``sensor_noise``, ``force`` and ``windage`` are each a :class:`Noise`: a white part of
standard deviation ``sigma`` per sample plus independent shaped parts, each either
unit-variance white noise through a transfer function (:class:`FilteredNoise`, drawn
by filtering) or a one-sided PSD table (:class:`PsdNoise`, drawn by spectral synthesis).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
import scipy.linalg as sla
import scipy.signal as sig

__all__ = [
    "SOURCES",
    "Source",
    "FlutterMode",
    "FilteredNoise",
    "PsdNoise",
    "ShapedNoise",
    "Noise",
    "Rro",
    "DisturbanceModel",
    "Disturbances",
    "generate",
    "flutter_discrete",
]

Source = Literal["sensor_noise", "force", "flutter", "rro", "windage"]
SOURCES: tuple[Source, ...] = get_args(Source)
# The generator layout of the first four sources (children 0-3 of the seed, then one
# child per flutter mode, then one spare that became windage's). New sources are
# appended after these so that the realisation of the existing ones never changes.
_LAYOUT: tuple[Source, ...] = ("sensor_noise", "force", "flutter", "rro")


@dataclass(frozen=True)
class FlutterMode:
    """One flutter mode: ``peak_track 2 zeta w^2 / (s^2 + 2 zeta w s + w^2)``, ``w = 2 pi freq_hz``,
    whose gain at ``w`` is ``peak_track`` [track per unit white sample]."""

    freq_hz: float
    damping: float
    peak_track: float


def _trimmed(coefficients: tuple[float, ...], name: str) -> np.ndarray:
    c = np.trim_zeros(np.asarray(coefficients, dtype=float), "f")
    if c.size == 0:
        raise ValueError(f"{name} has no non-zero coefficient")
    if not np.all(np.isfinite(c)):
        raise ValueError(f"{name} has a coefficient that is not finite")
    return c


@dataclass(frozen=True)
class FilteredNoise:
    """Unit-variance white noise through ``num/den``, in the unit of its source.

    ``num``, ``den``: coefficients in descending powers of ``s`` (``dt_s`` None:
    continuous, discretised by ZOH, the white input held over the PES sample time T as
    the benchmark drives its flutter modes) or of ``z`` (``dt_s`` the filter's sample
    time, which must be T to 0.01 %). Proper and asymptotically stable: :meth:`check`.
    """

    num: tuple[float, ...]
    den: tuple[float, ...]
    dt_s: float | None = None

    def check(self, dt: float) -> None:
        """Raise ``ValueError`` unless the filter is proper, stable and at sample time ``dt`` [s]."""
        num, den = _trimmed(self.num, "num"), _trimmed(self.den, "den")
        if num.size > den.size:
            raise ValueError(f"improper: num has degree {num.size - 1}, den degree {den.size - 1}; a noise filter "
                             "needs deg num <= deg den")
        poles = np.roots(den)
        if self.dt_s is None:
            bad = poles[poles.real >= 0]
            where = "in the closed right half-plane (continuous: every pole needs Re(s) < 0)"
        else:
            if not np.isclose(self.dt_s, dt, rtol=1e-4, atol=0.0):
                raise ValueError(f"dt_s = {self.dt_s:.6g} s is not the PES sample time {dt:.6g} s (to 0.01 %); "
                                 "give the filter at the PES sample time, or continuous (no dt_s)")
            bad = poles[np.abs(poles) >= 1]
            where = "on or outside the unit circle (discrete: every pole needs |z| < 1)"
        if bad.size:
            raise ValueError(f"unstable: den has poles {', '.join(f'{p:.6g}' for p in bad)} {where}")

    def state_space(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Discrete ``(A, B, C, D)`` at ``dt`` [s], shapes ``(n, n), (n, 1), (1, n), (1, 1)``,
        each state scaled to unit variance under the unit white input.

        The companion form of ``num/den`` spreads its states over many decades (``w^2``
        of a kHz mode is 1e8); the diagonal scaling by the states' standard deviations
        (discrete Lyapunov equation) keeps the H2 generalised plant well conditioned.
        """
        self.check(dt)
        num, den = _trimmed(self.num, "num"), _trimmed(self.den, "den")
        if den.size == 1:  # a static gain: no state (tf2ss would give an uncontrollable one)
            return np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.array([[num[-1] / den[0]]])
        A, B, C, D = (np.atleast_2d(m) for m in sig.tf2ss(num, den))
        # a first diagonal balancing, so that the Lyapunov equation below is well posed
        _, (t, _) = sla.matrix_balance(A, permute=False, separate=True)
        A, B, C = A * (t[None, :] / t[:, None]), B / t[:, None], C * t[None, :]
        if self.dt_s is None:
            A, B, C, D, _ = sig.cont2discrete((A, B, C, D), dt, method="zoh")
        sd = np.sqrt(np.abs(np.diag(sla.solve_discrete_lyapunov(A, B @ B.T))))
        sd = np.where(sd > 0, sd, 1.0)
        A, B, C = A * (sd[None, :] / sd[:, None]), B / sd[:, None], C * sd[None, :]
        return A, B, C, D

    def sos(self, dt: float) -> np.ndarray:
        """The discrete filter at ``dt`` [s] as second-order sections, ``(n_sections, 6)``.

        From the state space, not through a polynomial numerator: poles the eigenvalues
        of ``A``, zeros the finite generalised eigenvalues of the Rosenbrock pencil, the
        gain matched at a real point outside the unit circle. (The numerator of a ZOH model sampled fast is orders of
        magnitude below its denominator and does not survive ``ss2tf``'s cancellation.)
        """
        A, B, C, D = self.state_space(dt)
        n = A.shape[0]
        if n == 0:  # a static gain
            return np.array([[D[0, 0], 0.0, 0.0, 1.0, 0.0, 0.0]])
        # finite zeros: deg num for a discrete filter; for a ZOH model n, or n - 1 (relative degree 1)
        deg_num = _trimmed(self.num, "num").size - 1
        n_zeros = deg_num if self.dt_s is not None else (n if D[0, 0] != 0 else n - 1)
        poles = np.linalg.eigvals(A)
        zeros = np.zeros(0, complex)
        if n_zeros:
            pencil = sla.block_diag(np.eye(n), np.zeros((1, 1)))
            alpha, beta = sla.eigvals(np.block([[A, B], [C, D]]), pencil, homogeneous_eigvals=True)
            finite = np.argsort(-np.abs(beta) / np.maximum(np.abs(alpha), np.finfo(float).tiny))[:n_zeros]
            zeros = alpha[finite] / beta[finite]
        # the poles are inside the unit circle: match the gain at the real point farthest from the zeros
        z0 = max((2.0, -2.0, 3.0, -3.0), key=lambda x: np.min(np.abs(x - zeros), initial=np.inf))
        h0 = (C @ np.linalg.solve(z0 * np.eye(n) - A, B) + D)[0, 0]
        gain = float(np.real(h0 * np.prod(z0 - poles) / np.prod(z0 - zeros)))
        return sig.zpk2sos(zeros, poles, gain)

    def density(self, f_hz: np.ndarray, dt: float) -> np.ndarray:
        """``|H(e^jw)|^2`` on ``f_hz`` [Hz]: the PSD ``Phi`` with ``var = (1/pi) int_0^pi Phi dw``."""
        _, h = sig.sosfreqz(self.sos(dt), worN=2 * np.pi * np.asarray(f_hz, float) * dt)
        return np.abs(h) ** 2

    def draw(self, rng: np.random.Generator, n: int, dt: float) -> np.ndarray:
        """``n`` samples: ``rng``'s unit-variance white sequence filtered (zero initial state)."""
        return sig.sosfilt(self.sos(dt), rng.standard_normal(n))


@dataclass(frozen=True)
class PsdNoise:
    """Gaussian noise of a one-sided PSD table, in its source's unit squared per hertz.

    ``psd`` at ``f_hz`` (strictly increasing, from 0 Hz up, at most Nyquist), linear in
    between and zero outside the table; the variance is the table's trapezoid integral
    ``int S df``. Drawn by spectral synthesis (:meth:`draw`); it has no state-space model.
    """

    f_hz: tuple[float, ...]
    psd: tuple[float, ...]

    def check(self, dt: float) -> None:
        """Raise ``ValueError`` unless the table is usable at sample time ``dt`` [s]."""
        f, s = np.asarray(self.f_hz, float), np.asarray(self.psd, float)
        if f.shape != s.shape or f.ndim != 1:
            raise ValueError(f"f_hz has {f.size} values, the PSD {s.size}; give one PSD value per frequency")
        if f.size < 2:
            raise ValueError("a PSD table needs at least 2 points")
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(s))):
            raise ValueError("the PSD table has a value that is not finite")
        if f[0] < 0 or np.any(np.diff(f) <= 0):
            raise ValueError("f_hz must be >= 0 and strictly increasing")
        if np.any(s < 0):
            raise ValueError(f"the PSD is negative at {f[s < 0][0]:.6g} Hz; a PSD is >= 0")
        nyquist = 0.5 / dt
        if f[-1] > nyquist * (1 + 1e-12):
            raise ValueError(f"f_hz reaches {f[-1]:.6g} Hz, above Nyquist {nyquist:.6g} Hz of the PES sample time; "
                             "the sampled disturbance has no content there")

    @property
    def variance(self) -> float:
        """``int S df`` [unit^2], the trapezoid integral of the table."""
        return float(np.trapezoid(self.psd, self.f_hz))

    def one_sided(self, f_hz: np.ndarray) -> np.ndarray:
        """``S(f)`` [unit^2/Hz] on ``f_hz``: linear in the table, zero outside it."""
        return np.interp(np.asarray(f_hz, float), self.f_hz, self.psd, left=0.0, right=0.0)

    def density(self, f_hz: np.ndarray, dt: float) -> np.ndarray:
        """``Phi = S fs / 2`` on ``f_hz`` [Hz], so that ``(1/pi) int_0^pi Phi dw = int S df``."""
        return self.one_sided(f_hz) * (0.5 / dt)

    def draw(self, rng: np.random.Generator, n: int, dt: float) -> np.ndarray:
        """``n`` samples by spectral synthesis on the ``n``-point DFT grid ``f_k = k / (n dt)``.

        Bin ``k`` is complex Gaussian with ``E|X_k|^2 = n S(f_k) / (2 dt)`` (real at 0 Hz
        and Nyquist), so ``E[mean x^2]`` is the trapezoid rule of ``S`` on that grid. The
        sequence is Gaussian and ``n``-periodic; a shorter draw is not its prefix.
        """
        self.check(dt)
        m = n // 2 + 1
        s = self.one_sided(np.arange(m) / (n * dt))
        scale = np.sqrt(n * s / (2 * dt))
        X = scale * (rng.standard_normal(m) + 1j * rng.standard_normal(m)) / np.sqrt(2)
        X[0] = scale[0] * rng.standard_normal()
        if n % 2 == 0:
            X[-1] = scale[-1] * rng.standard_normal()
        return np.fft.irfft(X, n)


ShapedNoise = FilteredNoise | PsdNoise


@dataclass(frozen=True)
class Noise:
    """A noise source: white of standard deviation ``sigma`` per sample plus independent
    ``shaped`` parts, all in the source's unit ([track], or [A] for the force)."""

    sigma: float = 0.0
    shaped: tuple[ShapedNoise, ...] = ()

    def __post_init__(self) -> None:
        if not self.sigma >= 0:
            raise ValueError(f"a noise standard deviation must be >= 0, got {self.sigma}")

    def check(self, dt: float) -> None:
        for part in self.shaped:
            part.check(dt)

    def density(self, f_hz: np.ndarray, dt: float, *, sigma: float | None = None) -> np.ndarray:
        """``Phi`` of the whole source on ``f_hz`` [Hz] (``sigma`` overrides the white part)."""
        s = self.sigma if sigma is None else sigma
        phi = np.full(np.shape(f_hz), s**2)
        for part in self.shaped:
            phi = phi + part.density(f_hz, dt)
        return phi


@dataclass(frozen=True)
class Rro:
    """Repeatable runout: ``sum a_k sin(2 pi h_k k/N + phi_k)`` plus ``sequence_scale``
    times ``sequence_track`` (one revolution, ``N`` samples; empty: none), [track]."""

    harmonics: tuple[int, ...] = ()
    amplitudes_track: tuple[float, ...] = ()
    sequence_track: tuple[float, ...] = ()
    sequence_scale: float = 1.0

    def __post_init__(self) -> None:
        if len(self.harmonics) != len(self.amplitudes_track):
            raise ValueError(f"{len(self.harmonics)} RRO harmonics but {len(self.amplitudes_track)} amplitudes")
        if any(h < 1 for h in self.harmonics):
            raise ValueError(f"RRO harmonics are rotation harmonics >= 1, got {list(self.harmonics)}")

    def sequence(self, period: int) -> np.ndarray | None:
        """The scaled sequence of one revolution [track], or None; ``ValueError`` if its
        length is not ``period`` [samples]."""
        if not self.sequence_track or self.sequence_scale == 0.0:
            return None
        if len(self.sequence_track) != period:
            raise ValueError(f"the RRO sequence has {len(self.sequence_track)} samples per revolution, the period "
                             f"is {period}")
        return self.sequence_scale * np.asarray(self.sequence_track)


@dataclass(frozen=True, kw_only=True)
class DisturbanceModel:
    """A drive's disturbances and which of them are on, with the random seed.

    Units: track at the head position and the PES, ampere at the VCM input. There are
    no defaults for the data: a drive's come from its ``[disturbances]`` table (the NSS
    benchmark's: ``problems/drives/nss_disturbances.toml``).
    """

    sensor_noise: Noise
    force: Noise
    flutter: tuple[FlutterMode, ...]
    windage: Noise
    rro: Rro
    sources: tuple[Source, ...] = SOURCES
    seed: int = 1
    input_rate_ratio: float = 1.0  # Ts/Tu; the seed design is single rate

    def __post_init__(self) -> None:
        unknown = set(self.sources) - set(SOURCES)
        if unknown:
            raise ValueError(f"unknown disturbance sources {sorted(unknown)}; known: {list(SOURCES)}")
        if any(a < 0 for a in self.rro.amplitudes_track) or any(m.peak_track < 0 for m in self.flutter):
            raise ValueError("amplitudes must be >= 0")

    @property
    def force_sigma(self) -> float:
        """The white force's standard deviation per PES sample [A]."""
        return self.force.sigma * np.sqrt(self.input_rate_ratio)

    def on(self, source: Source) -> bool:
        return source in self.sources

    def check(self, dt: float) -> None:
        """Raise ``ValueError`` unless every shaped part is usable at sample time ``dt`` [s]."""
        for noise in (self.sensor_noise, self.force, self.windage):
            noise.check(dt)


@dataclass(frozen=True)
class Disturbances:
    """Sampled disturbance sequences, shape (n,) each, at the PES sample time ``dt`` [s].

    ``output_track`` is what enters at the head position: flutter + RRO + windage.
    """

    force_A: np.ndarray
    output_track: np.ndarray
    noise_track: np.ndarray
    flutter_track: np.ndarray
    rro_track: np.ndarray
    dt: float
    windage_track: np.ndarray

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


def _rng(seed: int, *key: int) -> np.random.Generator:
    """The generator of the seed's child ``key`` (``SeedSequence(seed).spawn`` child
    ``key[0]``, then its child ``key[1]``), built without spawning."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=key))


def _shaped(noise: Noise, seed: int, parent: int, n: int, dt: float) -> np.ndarray | None:
    """The sum of ``noise``'s shaped parts, part ``k`` from the child ``(parent, k)``."""
    if not noise.shaped:
        return None
    return np.sum([p.draw(_rng(seed, parent, k), n, dt) for k, p in enumerate(noise.shaped)], axis=0)


def generate(model: DisturbanceModel, dt: float, n: int, *, period: int = 220) -> Disturbances:
    """Draw ``n`` samples of every source at sample time ``dt`` [s].

    Generators: children ``0-3`` of ``SeedSequence(model.seed)`` give the white sensor
    noise, the white force and the RRO phases (child 2 is unused), children ``4 ..
    3 + n_flutter`` the flutter modes, child ``4 + n_flutter`` the white windage; the
    ``k``-th shaped part of a noise source draws from the child ``k`` of its source's
    child. ``period`` [samples] is one revolution (the servo sectors).

    Raises
    ------
    ValueError
        ``n < 1``, a shaped part unusable at ``dt``, or an RRO sequence whose length is
        not ``period``.
    """
    if n < 1:
        raise ValueError(f"need at least one sample, got {n}")
    model.check(dt)
    nf = len(model.flutter)
    children = np.random.SeedSequence(model.seed).spawn(len(_LAYOUT) + nf + 1)
    gens = {s: np.random.default_rng(c) for s, c in zip(_LAYOUT, children)}
    index = {s: i for i, s in enumerate(_LAYOUT)} | {"windage": len(_LAYOUT) + nf}
    zeros = np.zeros(n)

    def white_and_shaped(source: Source, noise: Noise, sigma: float, gen: np.random.Generator) -> np.ndarray:
        if not model.on(source):
            return zeros
        x = gen.standard_normal(n) * sigma
        extra = _shaped(noise, model.seed, index[source], n, dt)
        return x if extra is None else x + extra

    noise = white_and_shaped("sensor_noise", model.sensor_noise, model.sensor_noise.sigma, gens["sensor_noise"])
    force = white_and_shaped("force", model.force, model.force_sigma, gens["force"])
    flutter = np.zeros(n)
    if model.on("flutter"):
        for m, child in zip(model.flutter, children[len(_LAYOUT):]):
            b, a = flutter_discrete(m, dt)
            flutter += sig.lfilter(b, a, np.random.default_rng(child).standard_normal(n))
    rro = np.zeros(n)
    if model.on("rro"):
        k = np.arange(n)
        phases = gens["rro"].uniform(0, 2 * np.pi, len(model.rro.harmonics))
        for h, amp, ph in zip(model.rro.harmonics, model.rro.amplitudes_track, phases):
            rro += amp * np.sin(2 * np.pi * h * k / period + ph)
        seq = model.rro.sequence(period)
        if seq is not None:
            rro += np.resize(seq, n)
    output = flutter + rro
    windage = zeros
    if model.on("windage") and (model.windage.sigma > 0 or model.windage.shaped):
        windage = white_and_shaped("windage", model.windage, model.windage.sigma, _rng(model.seed, index["windage"]))
        output = output + windage
    return Disturbances(force, output, noise, flutter, rro, dt, windage)
