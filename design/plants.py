"""Plant models: the full modal VCM and PZT models and their nominal design models
(plant sets: :mod:`design.plantsets`).

Seed report eq. (1)-(6), Table 1; benchmark facts in ``hdd_benchmark.md``.
Units: position in tracks, VCM input in amperes, PZT input in volts, time in seconds.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace
from typing import Literal

import control
import numpy as np
import scipy.linalg as sla

from dualservo.design.lti import pure_delay, zoh_integrals
from dualservo.design.multirate import MultirateInput, lift

__all__ = [
    "resonance_inverse",
    "Mode",
    "ModalPlant",
    "Plant",
    "split_delay",
    "PlantCase",
    "StatePlant",
    "continuous_ss",
    "discretize",
    "nominal_vcm",
    "nominal_pzt",
    "rpm_sample_time",
]

ModeNumerator = Literal["g_wn2", "k_g", "k_g_wn2", "k_g_unit_dc"]
"""How a mode's numerator is formed from its gain ``g``, the plant gain ``K`` and ``wn``.

``"g_wn2"``
    ``g wn^2`` — eq. (1) and (2) as printed: each mode has static gain ``g``
    [track/A or track/V] whatever ``K`` is.
``"k_g"``
    ``K g`` — the NSS benchmark's form ``Kp g_i / (s^2 + 2 zeta wn s + wn^2)``.
``"k_g_wn2"``
    ``K g wn^2`` — mode gains relative to the static gain: ``K (1 + sum g_i wn^2/(...))``.
``"k_g_unit_dc"``
    ``K g / |sum_j g_j / wn_j^2|`` — the modes' sum normalised to DC gain ``K`` for the
    plant's own frequencies, so that it stays ``K`` under any frequency variation (the
    IEEJ 2022 benchmark's PZT, ``docs/ieej2022.md``, "The plant").
"""


@dataclass(frozen=True)
class Mode:
    """One mechanical resonance: frequency [Hz], damping ratio [-], gain [-]."""

    freq_hz: float
    damping: float
    gain: float

    def __post_init__(self) -> None:
        if not self.freq_hz > 0:
            raise ValueError(f"mode frequency must be > 0 Hz, got {self.freq_hz}")
        if not self.damping >= 0:
            raise ValueError(f"mode damping must be >= 0, got {self.damping}")


@dataclass(frozen=True)
class ModalPlant:
    """A continuous plant ``G(s) = rigid(s) + sum_i n_i / (s^2 + 2 zeta_i w_i s + w_i^2)``.

    Attributes
    ----------
    rigid : {"double_integrator", "static", "none"}
        ``K / s^2`` (the VCM, eq. (1)), the feedthrough ``K`` (the PZT, eq. (2)), or no
        such term (the NSS benchmark's form, whose first mode is a low-frequency
        "rigid-body" mode; a PZT without static term).
    gain : float
        ``K``: ``K_V = k_y k_v`` [track/(s^2 A)] for the VCM, ``K_p`` [track/V] for the PZT.
    modes : tuple of Mode
        Resonances, Table 1.
    mode_numerator : ModeNumerator
        Convention for ``n_i``; see :data:`ModeNumerator`.
    input_delay_s : float
        Pure input delay [s] (computation and hold); discretised exactly.
    loop_gain : float
        Multiplier on the whole plant (the benchmark's loop-gain variation).
    multirate : MultirateInput or None
        The control input at a multiple of the PES rate, with its interpolation and
        multirate filter (:mod:`design.multirate`); :func:`discretize` then returns the
        lifted PES-rate model. :meth:`response_s` stays the continuous plant's.

    Raises
    ------
    ValueError
        If the input delay is negative or the continuous realisation
        (:func:`continuous_ss`) is not finite (a frequency, damping or gain so large
        that ``w^2``, ``2 zeta w`` or a mode numerator overflows).
    """

    rigid: Literal["double_integrator", "static", "none"]
    gain: float
    modes: tuple[Mode, ...] = ()
    mode_numerator: ModeNumerator = "g_wn2"
    input_delay_s: float = 0.0
    loop_gain: float = 1.0
    multirate: MultirateInput | None = None

    def __post_init__(self) -> None:
        if self.input_delay_s < 0:
            raise ValueError(f"input delay must be >= 0 s, got {self.input_delay_s}")
        with np.errstate(over="ignore", invalid="ignore"):  # the overflow is the error raised
            finite = all(np.all(np.isfinite(m)) for m in continuous_ss(self))
        if not finite:
            raise ValueError(
                f"the continuous model overflows (gain {self.gain:g}, loop gain {self.loop_gain:g}, modes "
                f"{[(m.freq_hz, m.damping, m.gain) for m in self.modes]}): its state-space entries 2 pi f, "
                "2 zeta w, the mode numerators and the gain must be finite"
            )

    def mode_numerators(self) -> np.ndarray:
        """``n_i`` of every mode, shape (n_modes,)."""
        w2 = np.array([(2 * np.pi * m.freq_hz) ** 2 for m in self.modes])
        g = np.array([m.gain for m in self.modes])
        if self.mode_numerator == "g_wn2":
            return g * w2
        if self.mode_numerator == "k_g":
            return self.gain * g
        if self.mode_numerator == "k_g_unit_dc":
            dc = abs(float(np.sum(g / w2)))
            if not dc > 0:
                raise ValueError("k_g_unit_dc: the modes' DC gain sum g_i / wn_i^2 is zero; it cannot be normalised")
            return self.gain * g / dc
        return self.gain * g * w2

    def response_s(self, f_hz: np.ndarray) -> np.ndarray:
        """Continuous frequency response ``G(j 2 pi f)`` (input delay included)."""
        s = 2j * np.pi * np.asarray(f_hz, dtype=float)
        rigid = (self.gain / s**2 if self.rigid == "double_integrator"
                 else self.gain + 0 * s if self.rigid == "static" else 0 * s)
        out = rigid
        for m, n in zip(self.modes, self.mode_numerators()):
            w = 2 * np.pi * m.freq_hz
            out = out + n / (s**2 + 2 * m.damping * w * s + w**2)
        return self.loop_gain * out * np.exp(-s * self.input_delay_s)

    def with_modes(self, modes: tuple[Mode, ...]) -> ModalPlant:
        return replace(self, modes=tuple(modes))


@dataclass(frozen=True)
class StatePlant:
    """A continuous SISO plant given as a state space ``(A, B, C, D)`` (a model read from a
    file: identified, or from a finite-element reduction), with the input delay and the
    loop gain of :class:`ModalPlant`. It has no modes a plant set could vary; its cases
    differ by loop gain. The matrices are kept as nested tuples (hashable, so that run
    caches can key on the plant); :meth:`matrices` gives them as arrays.

    Raises
    ------
    ValueError
        Shapes that are not SISO or disagree, a value that is not finite, a negative
        input delay.
    """

    A: tuple[tuple[float, ...], ...]
    B: tuple[tuple[float, ...], ...]
    C: tuple[tuple[float, ...], ...]
    D: tuple[tuple[float, ...], ...]
    input_delay_s: float = 0.0
    loop_gain: float = 1.0
    source: str = field(default="", compare=False)

    rigid = "none"

    def __post_init__(self) -> None:
        arrays = [np.atleast_2d(np.asarray(m, float)) if np.size(m) else np.zeros((0, 0)) for m in
                  (self.A, self.B, self.C, self.D)]
        n = arrays[0].shape[0]
        if n == 0:
            arrays[1:3] = [np.zeros((0, 1)), np.zeros((1, 0))]
        shapes = [a.shape for a in arrays]
        if shapes != [(n, n), (n, 1), (1, n), (1, 1)]:
            raise ValueError(f"a SISO state space needs A n x n, B n x 1, C 1 x n, D 1 x 1; got shapes "
                             f"{', '.join(' x '.join(map(str, sh)) for sh in shapes)}")
        if not all(np.all(np.isfinite(a)) for a in arrays):
            raise ValueError("the state space holds a value that is not finite")
        if self.input_delay_s < 0:
            raise ValueError(f"input delay must be >= 0 s, got {self.input_delay_s}")
        for name, a in zip("ABCD", arrays, strict=True):
            object.__setattr__(self, name, tuple(map(tuple, a.tolist())))

    @property
    def modes(self) -> tuple[Mode, ...]:
        """None: a given state space has no modes to vary."""
        return ()

    def matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(A, B, C, D)`` as arrays, without the loop gain."""
        n = len(self.A)
        A = np.array(self.A, float).reshape(n, n)
        return A, np.array(self.B, float).reshape(n, 1), np.array(self.C, float).reshape(1, n), \
            np.array(self.D, float).reshape(1, 1)

    def response_s(self, f_hz: np.ndarray) -> np.ndarray:
        """Continuous frequency response ``G(j 2 pi f)`` (input delay included)."""
        s = 2j * np.pi * np.asarray(f_hz, dtype=float)
        A, B, C, D = self.matrices()
        eye = np.eye(A.shape[0])
        g = np.array([(C @ np.linalg.solve(si * eye - A, B)).item() for si in s.ravel()]).reshape(s.shape) \
            if A.size else np.zeros(s.shape, complex)
        return self.loop_gain * (g + D.item()) * np.exp(-s * self.input_delay_s)


Plant = ModalPlant | StatePlant
"""A full-order continuous plant: modal (any number of modes) or a given state space."""


@dataclass(frozen=True)
class PlantCase:
    """One member of a plant set: a label and the VCM and PZT plants it uses."""

    label: str
    vcm: Plant
    pzt: Plant | None = None
    meta: dict = field(default_factory=dict, compare=False)


def rpm_sample_time(rpm: float, sectors: int) -> float:
    """PES sample time ``60 / (rpm * sectors)`` [s]."""
    return 60.0 / (rpm * sectors)


def continuous_ss(plant: Plant) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Continuous state-space realisation ``(A, B, C, D)`` without the input delay, the
    loop gain included.

    Modes use the scaled coordinates ``(x, x'/w)`` so that the state matrix stays
    well conditioned when frequencies span 90 Hz to 16 kHz; a :class:`StatePlant` is
    its own realisation.
    """
    if isinstance(plant, StatePlant):
        a, b, c, d = plant.matrices()
        return a, plant.loop_gain * b, c, plant.loop_gain * d
    blocks_A, blocks_B, blocks_C = [], [], []
    D = 0.0
    k = plant.loop_gain
    if plant.rigid == "double_integrator":
        blocks_A.append(np.array([[0.0, 1.0], [0.0, 0.0]]))
        blocks_B.append(np.array([[0.0], [k * plant.gain]]))
        blocks_C.append(np.array([[1.0, 0.0]]))
    elif plant.rigid == "static":
        D = k * plant.gain
    for m, n in zip(plant.modes, plant.mode_numerators()):
        w = 2 * np.pi * m.freq_hz
        blocks_A.append(np.array([[0.0, w], [-w, -2 * m.damping * w]]))
        blocks_B.append(np.array([[0.0], [k * n / w]]))
        blocks_C.append(np.array([[1.0, 0.0]]))
    if not blocks_A:
        return np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.array([[D]])
    return (
        sla.block_diag(*blocks_A),
        np.vstack(blocks_B),
        np.hstack(blocks_C),
        np.array([[D]]),
    )


def split_delay(delay_s: float, dt: float) -> tuple[int, float]:
    """``(d, theta)`` with ``delay_s = d dt + theta``, ``0 <= theta < dt`` [s]; a whole
    number of samples, which divmod returns a rounding error either side, is whole."""
    whole, frac = divmod(delay_s, dt)
    d, theta = int(round(whole)), float(frac)
    if np.isclose(theta, dt):
        return d + 1, 0.0
    if np.isclose(theta, 0.0):
        return d, 0.0
    return d, theta


def discretize(plant: Plant, dt: float) -> control.StateSpace:
    """Exact zero-order-hold discretisation at ``dt`` [s], input delay included; a modal
    plant with a multirate input (``plant.multirate``) lifted to ``dt``
    (:func:`design.multirate.lift`).

    A run asks for each case's model many times (stability, simulation, margins,
    quantisation): the matrices of the last plants discretised are kept
    (:data:`ZOH_MEMO` of them, the plants being hashable), and every call returns a
    new :class:`control.StateSpace` of copies.

    A delay ``tau = d dt + theta`` (``0 <= theta < dt``) gives
    ``x+ = Phi x + Gamma_0 u(k-d) + Gamma_1 u(k-d-1)`` with
    ``Gamma_0 = int_0^{dt-theta} e^{As} ds B`` and
    ``Gamma_1 = e^{A(dt-theta)} int_0^{theta} e^{As} ds B``; the past inputs become
    states (a fractional-delay ZOH, Franklin-Powell-Workman ch. 4). A ``theta``
    within 1e-8 s of 0 or of ``dt`` is taken as a whole number of samples, so that a
    delay of ``n dt`` is ``n`` shift states whatever the rounding of ``n dt``.

    Parameters
    ----------
    plant : ModalPlant or StatePlant
        The continuous plant, its input delay ``plant.input_delay_s`` [s] included.
    dt : float
        Sample time [s].

    Returns
    -------
    control.StateSpace
        SISO, sample time ``dt``: the ZOH states, one state for a fractional delay,
        then ``d`` shift-register states in front (:func:`design.lti.pure_delay`).

    Raises
    ------
    ValueError
        If ``dt`` is not positive, or the ZOH model is not finite.
    """
    if not dt > 0:
        raise ValueError(f"sample time must be > 0 s, got {dt}")
    A, B, C, D = _zoh_matrices(plant, float(dt))
    return control.ss(A.copy(), B.copy(), C.copy(), D.copy(), dt)


ZOH_MEMO = 512
"""Plants whose ZOH matrices :func:`discretize` keeps (a few plant sets' worth)."""


@functools.lru_cache(maxsize=ZOH_MEMO)
def _zoh_matrices(plant: Plant, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    sys = _discretize(plant, dt)
    return tuple(np.asarray(m, float) for m in (sys.A, sys.B, sys.C, sys.D))  # type: ignore[return-value]


def _discretize(plant: Plant, dt: float) -> control.StateSpace:
    A, B, C, D = continuous_ss(plant)
    multirate = getattr(plant, "multirate", None)  # a StatePlant has none
    if multirate is not None:
        if plant.input_delay_s != 0.0 or np.any(D != 0):
            raise ValueError("a plant with a multirate input must be strictly proper and without input delay "
                             f"(input delay {plant.input_delay_s} s, feedthrough {D.item()})")
        return lift(A, B, C, dt, multirate)
    n = A.shape[0]
    d, theta = split_delay(plant.input_delay_s, dt)
    Phi, Gam = zoh_integrals(A, B, dt)
    if not (np.all(np.isfinite(Phi)) and np.all(np.isfinite(Gam))):
        if isinstance(plant, StatePlant):
            raise ValueError(f"the ZOH model at T = {dt:g} s is not finite: exp(A T) overflows (the largest "
                             f"eigenvalue of A has modulus {np.max(np.abs(np.linalg.eigvals(A))):.4g} 1/s)")
        raise ValueError(
            f"the ZOH model at T = {dt:g} s is not finite: exp(A T) overflows for modes up to "
            f"{max((m.freq_hz for m in plant.modes), default=0):g} Hz, damping up to "
            f"{max((m.damping for m in plant.modes), default=0):g}, gain {plant.gain * plant.loop_gain:g}"
        )
    if theta == 0.0:
        sys = control.ss(Phi, Gam, C, D, dt) if n else control.ss([], [], [], D, dt)
        if d == 0:
            return sys
        return control.series(pure_delay(d, dt), sys)
    Phi_a, Gam0 = zoh_integrals(A, B, dt - theta)
    _, Gam_t = zoh_integrals(A, B, theta)
    Gam1 = Phi_a @ Gam_t
    # At a sampling instant the delayed held input is u(k-1), so the feedthrough of the
    # PZT's static gain reads the stored past input: y(k) = C x(k) + D u(k-1), exactly.
    Aa = np.zeros((n + 1, n + 1))
    Aa[:n, :n] = Phi
    Aa[:n, n:] = Gam1
    Ba = np.vstack([Gam0, [[1.0]]])
    Ca = np.hstack([C, D])
    Da = np.zeros_like(D)
    sys = control.ss(Aa, Ba, Ca, Da, dt)
    if d == 0:
        return sys
    return control.series(pure_delay(d, dt), sys)


def resonance_inverse(plant: ModalPlant, nominal_gain: float, dt: float) -> control.StateSpace:
    """``K_m / G_zoh(z)``: the discrete filter that turns the ZOH model of a static-gain
    actuator with resonances (eq. (2), input delay left out) into the pure gain ``K_m``.

    Placed in front of the plant it cancels the modelled resonances exactly at the
    sampling instants (a notch pair for each mode, with the plant's anti-resonances as
    its poles).

    Raises
    ------
    ValueError
        If the plant is not static-gain type or its ZOH model has zeros on or outside
        the unit circle (the inverse would be unstable).
    """
    if plant.rigid != "static":
        raise ValueError("a resonance inverse needs a static-gain (PZT) plant")
    g = discretize(replace(plant, input_delay_s=0.0, loop_gain=1.0), dt)
    A, B, C, D = (np.asarray(m, float) for m in (g.A, g.B, g.C, g.D))
    d = D.item()
    if d == 0:
        raise ValueError("the PZT model has no feedthrough; its inverse is not proper")
    Ai = A - B @ C / d
    rad = float(np.max(np.abs(np.linalg.eigvals(Ai)))) if Ai.size else 0.0
    if rad >= 1:
        raise ValueError(f"the ZOH PZT model has a zero of modulus {rad:.4g}: its inverse would be unstable")
    return control.ss(Ai, B / d * nominal_gain, -C / d, [[nominal_gain / d]], dt)


def nominal_vcm(
    kv: float, ky: float, dt: float, *, b_convention: Literal["as_printed", "zoh"] = "as_printed"
) -> control.StateSpace:
    """Nominal VCM design model, eq. (3)-(4): position and velocity in tracks.

    ``A = [[1, T], [0, 1]]``; eq. (4) prints ``B = [T^2 k_y k_v, T k_y k_v]^T``
    (``b_convention="as_printed"``); the exact ZOH of ``k_y k_v / s^2`` has ``T^2/2``
    in the first entry (``"zoh"``). ``C = [1, 0]`` (eq. (6)).
    """
    k = kv * ky
    b1 = dt**2 * k if b_convention == "as_printed" else 0.5 * dt**2 * k
    return control.ss([[1.0, dt], [0.0, 1.0]], [[b1], [dt * k]], [[1.0, 0.0]], [[0.0]], dt)


def nominal_pzt(km: float, dt: float) -> control.StateSpace:
    """Nominal PZT design model, eq. (5): ``x_m(k+1) = 0 x_m(k) + K_m u_m``, ``y = x_m``."""
    return control.ss([[0.0]], [[km]], [[1.0]], [[0.0]], dt)
