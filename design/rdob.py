"""Disturbance observer and enhanced repetitive disturbance observer, eq. (27)-(38).

The Q filter of eq. (36) as printed, ``Q = (1 - a^N z^-(N-m)) / (1 - a^N z^-N)``, does not
satisfy identity (28): it gives ``1 - z^-m Q = (1 - z^-m) / (1 - a^N z^-N)``. The filter
that does (and is Chen & Tomizuka's enhanced RDOB) is

    Q = (1 - a^N) q z^-(N-m) / (1 - a^N q z^-N),
    1 - z^-m Q = (1 - q z^-N) / (1 - a^N q z^-N),

which is (28) for ``q = 1``; ``q`` is the zero-phase low-pass (37), times the zero-phase
band-pass (38) on the PZT loop. :class:`RdobQ` implements both; ``form="as_printed"``
exists to show the difference.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal

import control
import numpy as np
import scipy.signal as sig

from dualservo.design.errors import DesignError
from dualservo.design.filters import ZeroPhaseFilter
from dualservo.design.grids import comb_grid
from dualservo.design.lti import freqresp, gain, pure_delay

__all__ = [
    "RdobQ",
    "rdob_q_filter",
    "nominal_inverse",
    "relative_degree",
    "DisturbanceObserver",
    "dob_output_response",
    "equivalent_controller_response",
    "dob_sensitivity",
    "approximate_dob_sensitivity",
]


@dataclass(frozen=True)
class RdobQ:
    """The enhanced RDOB's Q filter, eq. (36), with its zero-phase shaping.

    ``Q = (1 - a^N) h z^-(N-m) / (1 - a^N q z^-N)`` where ``q`` shapes the comb's poles
    and ``h`` its numerator; the report's filter has ``h = q`` (then
    ``1 - z^-m Q = (1 - q z^-N)/(1 - a^N q z^-N)``, identity (28) for ``q = 1``). A
    separate ``h`` is the linear decision of the convex redesign ("numerators over a
    fixed pole basis").

    Attributes
    ----------
    alpha : float
        Tuning parameter, ``0 <= alpha < 1``.
    period : int
        ``N``, samples per disturbance period (220 for 7200 rpm and 220 sectors).
    rel_degree : int
        ``m``, relative degree of the plant model.
    q : ZeroPhaseFilter or None
        Zero-phase shaping of the poles (None: ``q = 1``).
    form : {"corrected", "as_printed"}
        The filter satisfying (28), or eq. (36) exactly as printed.
    h : ZeroPhaseFilter or None
        Numerator shaping; None means ``h = q``.
    """

    alpha: float
    period: int
    rel_degree: int
    q: ZeroPhaseFilter | None = None
    form: Literal["corrected", "as_printed"] = "corrected"
    h: ZeroPhaseFilter | None = None

    def __post_init__(self) -> None:
        if not 0 <= self.alpha < 1:
            raise ValueError(f"alpha must lie in [0, 1), got {self.alpha}")
        if self.period < 1:
            raise ValueError(f"the period N must be >= 1 sample, got {self.period}")
        if self.rel_degree < 0:
            raise ValueError(f"the relative degree m must be >= 0, got {self.rel_degree}")
        N, m = self.period, self.rel_degree
        if N - m - self.advance_h < 0 or N - self.advance_q < 1:
            raise DesignError(
                f"the zero-phase filters borrow {max(self.advance_h, self.advance_q)} forward steps but "
                f"z^-(N-m) with N={N}, m={m} only has {N - m}: lower n0 or the band-pass length"
            )
        if self.form == "as_printed" and (self.q is not None or self.h is not None):
            raise ValueError("the as-printed eq. (36) has no q filter")

    @property
    def numerator(self) -> ZeroPhaseFilter | None:
        return self.q if self.h is None else self.h

    @property
    def advance_q(self) -> int:
        return 0 if self.q is None else self.q.advance

    @property
    def advance_h(self) -> int:
        return 0 if self.numerator is None else self.numerator.advance

    @property
    def advance(self) -> int:
        return max(self.advance_q, self.advance_h)

    @property
    def alpha_n(self) -> float:
        return self.alpha**self.period

    def q_response(self, f_hz: np.ndarray, dt: float) -> np.ndarray:
        return np.ones(np.shape(f_hz)) if self.q is None else self.q.response(f_hz, dt)

    def h_response(self, f_hz: np.ndarray, dt: float) -> np.ndarray:
        h = self.numerator
        return np.ones(np.shape(f_hz)) if h is None else h.response(f_hz, dt)

    def response(self, f_hz: np.ndarray, dt: float) -> np.ndarray:
        """``Q(e^{-jw})`` in closed form."""
        w = 2 * np.pi * np.asarray(f_hz, float) * dt
        aN, N, m = self.alpha_n, self.period, self.rel_degree
        zN = np.exp(-1j * w * N)
        if self.form == "as_printed":
            return (1 - aN * np.exp(-1j * w * (N - m))) / (1 - aN * zN)
        num = (1 - aN) * self.h_response(f_hz, dt) * np.exp(-1j * w * (N - m))
        return num / (1 - aN * self.q_response(f_hz, dt) * zN)

    def one_minus_zmq(self, f_hz: np.ndarray, dt: float) -> np.ndarray:
        """``1 - z^-m Q`` (the factor the RDOB puts into the sensitivity, eq. (28), (31))."""
        w = 2 * np.pi * np.asarray(f_hz, float) * dt
        return 1 - np.exp(-1j * w * self.rel_degree) * self.response(f_hz, dt)

    def identity_28_rhs(self, f_hz: np.ndarray, dt: float) -> np.ndarray:
        """Right-hand side of (28) generalised to ``q``: ``(1 - q z^-N)/(1 - a^N q z^-N)``."""
        w = 2 * np.pi * np.asarray(f_hz, float) * dt
        q = self.q_response(f_hz, dt)
        zN = np.exp(-1j * w * self.period)
        return (1 - q * zN) / (1 - self.alpha_n * q * zN)

    def implementation(self) -> tuple[np.ndarray, np.ndarray, int, np.ndarray, np.ndarray, int]:
        """Causal filters of the ring-buffer implementation.

        ``d_hat = a^N (n_q/d_q) d_hat(k - D_q) + (1 - a^N) (n_h/d_h) w(k - D_h)`` with
        ``D_q = N - adv_q`` and ``D_h = N - m - adv_h``; returns
        ``(n_q, d_q, D_q, n_h, d_h, D_h)``, polynomials in ``z^-1`` with ``d[0] = 1``.
        """
        one = (np.array([1.0]), np.array([1.0]))
        n_q, d_q = one if self.q is None else self.q.delayed_causal()
        n_h, d_h = one if self.numerator is None else self.numerator.delayed_causal()
        return (n_q / d_q[0], d_q / d_q[0], self.period - self.advance_q,
                n_h / d_h[0], d_h / d_h[0], self.period - self.rel_degree - self.advance_h)

    def to_ss(self, dt: float) -> control.StateSpace:
        """A causal realisation: one rational function in ``z^-1`` of order about
        ``N + advance`` in controllable canonical form.

        For analysis and export only; the simulator implements it as ring buffers.
        """
        aN, N, m = self.alpha_n, self.period, self.rel_degree
        if self.form == "as_printed":
            num = np.zeros(N + 1)
            num[0], num[N - m] = 1.0, -aN
            den = np.zeros(N + 1)
            den[0], den[N] = 1.0, -aN
            return _tf_z_inverse(num, den, dt)
        n_q, d_q, D_q, n_h, d_h, D_h = self.implementation()
        # Q = (1-a^N) z^-D_h (n_h/d_h) / (1 - a^N z^-D_q n_q/d_q)
        #   = (1-a^N) z^-D_h n_h d_q / (d_h (d_q - a^N z^-D_q n_q)); d_h cancels when h is q.
        den_comb = np.zeros(max(d_q.size, D_q + n_q.size))
        den_comb[: d_q.size] = d_q
        den_comb[D_q : D_q + n_q.size] -= aN * n_q
        if self.h is None or self.h is self.q:
            num_core, den = n_h, den_comb
        else:
            num_core, den = np.convolve(n_h, d_q), np.convolve(d_h, den_comb)
        num = np.zeros(D_h + num_core.size)
        num[D_h:] = (1 - aN) * num_core
        size = max(num.size, den.size)
        return _tf_z_inverse(np.pad(num, (0, size - num.size)), np.pad(den, (0, size - den.size)), dt)


def _tf_z_inverse(num: np.ndarray, den: np.ndarray, dt: float) -> control.StateSpace:
    """State space of ``num(z^-1)/den(z^-1)`` (controllable canonical form)."""
    n = max(len(num), len(den))
    num = np.pad(np.asarray(num, float), (0, n - len(num)))
    den = np.pad(np.asarray(den, float), (0, n - len(den)))
    with warnings.catch_warnings():
        # leading zero coefficients of a delayed numerator are expected, not ill conditioning
        warnings.simplefilter("ignore", sig.BadCoefficients)
        A, B, C, D = sig.tf2ss(num, den)
    if A.size == 0:
        return gain(float(D.item()), dt)
    return control.ss(A, B, C, D, dt)


def rdob_q_filter(
    alpha: float,
    period: int,
    rel_degree: int,
    *,
    q: ZeroPhaseFilter | None = None,
    form: Literal["corrected", "as_printed"] = "corrected",
    h: ZeroPhaseFilter | None = None,
) -> RdobQ:
    """Eq. (36): the enhanced RDOB's Q filter (see :class:`RdobQ`)."""
    return RdobQ(alpha, period, rel_degree, q, form, h)


def relative_degree(plant: control.StateSpace) -> int:
    """Smallest ``m`` with ``C A^(m-1) B != 0`` (0 if ``D != 0``)."""
    A, B, C, D = (np.asarray(x, float) for x in (plant.A, plant.B, plant.C, plant.D))
    if np.any(D != 0):
        return 0
    v = B
    scale = np.linalg.norm(C) * np.linalg.norm(B) + 1e-300
    for m in range(1, A.shape[0] + 1):
        if abs((C @ v).item()) > 1e-12 * scale * max(1.0, float(np.linalg.norm(A))) ** (m - 1):
            return m
        v = A @ v
    raise DesignError("the plant model has no finite relative degree (its response is zero)")


def nominal_inverse(plant: control.StateSpace) -> tuple[control.StateSpace, int]:
    """``P_n^-1 = z^-m P^-1`` of a nominal model with relative degree ``m`` (Fig. 7).

    Raises
    ------
    DesignError
        When the nominal model has zeros on or outside the unit circle, so that its
        inverse would be unstable.
    """
    m = relative_degree(plant)
    tf = control.ss2tf(plant)
    num = np.trim_zeros(np.atleast_1d(np.squeeze(tf.num[0][0])), "f")
    den = np.atleast_1d(np.squeeze(tf.den[0][0]))
    zeros = np.roots(num) if num.size > 1 else np.array([])
    if zeros.size and np.max(np.abs(zeros)) >= 1 - 1e-9:
        raise DesignError(
            f"the DOB needs a minimum-phase nominal model; it has a zero of modulus "
            f"{np.max(np.abs(zeros)):.4g}, so P_n^-1 would be unstable"
        )
    # P(z) = num(z)/den(z) with deg den - deg num = m; P_n^-1 = den(z)/(z^m num(z)) is proper.
    inv_den = np.concatenate([num, np.zeros(m)])
    inv = control.tf2ss(control.tf(den / inv_den[0], inv_den / inv_den[0], plant.dt))
    return inv, m


@dataclass(frozen=True)
class DisturbanceObserver:
    """A (repetitive) disturbance observer on one loop, Fig. 7 / Fig. 9.

    ``u = u_c - d_hat``, ``d_hat = Q (P_n^-1 y_hat - z^-m u)`` with ``y_hat = -e``.
    """

    q_filter: RdobQ
    nominal: control.StateSpace
    inverse: control.StateSpace
    rel_degree: int

    @classmethod
    def for_nominal(cls, nominal: control.StateSpace, q_filter: RdobQ) -> DisturbanceObserver:
        inv, m = nominal_inverse(nominal)
        if m != q_filter.rel_degree:
            raise DesignError(
                f"the Q filter assumes relative degree m={q_filter.rel_degree} but the nominal "
                f"model has m={m}"
            )
        return cls(q_filter, nominal, inv, m)

    def equivalent_response(self, c_f: np.ndarray, f_hz: np.ndarray, dt: float) -> np.ndarray:
        """Eq. (29) / (34) in closed form on ``f_hz``, given ``C`` there."""
        q = self.q_filter.response(f_hz, dt)
        zm = np.exp(-2j * np.pi * np.asarray(f_hz, float) * dt * self.rel_degree)
        return equivalent_controller_response(c_f, q, freqresp(self.inverse, f_hz), zm)

    def grid_hz(self, dt: float, *, per_harmonic: int = 16) -> np.ndarray:
        """Frequencies resolving the comb of ``1 - z^-m Q``: +-6 pole bandwidths around
        every harmonic ``k / (N dt)`` up to Nyquist."""
        return comb_grid(dt, self.q_filter.period, self.q_filter.alpha, per_harmonic=per_harmonic)

    def equivalent_controller(self, controller: control.StateSpace) -> control.StateSpace:
        """Eq. (29) / (34) in state space, ``C_eq = (C + Q P_n^-1) / (1 - z^-m Q)``.

        Realised as the structure of Fig. 9 (``u = C e - d_hat``,
        ``d_hat = Q (P_n^-1 (-e) - z^-m u)``) so that ``Q``'s ``~N`` states appear once.
        """
        dt = controller.dt
        c = control.ss(controller, inputs="e", outputs="uc", name="C")
        inv = control.ss(self.inverse, inputs="e", outputs="pe", name="Pn_inv")
        q = control.ss(self.q_filter.to_ss(dt), inputs="w", outputs="dh", name="Q")
        delay = control.ss(pure_delay(self.rel_degree, dt), inputs="u", outputs="ud", name="z_m")
        u = control.summing_junction(["uc", "-dh"], "u", dt=dt, name="sum_u")
        w = control.summing_junction(["-pe", "-ud"], "w", dt=dt, name="sum_w")
        sys = control.interconnect([c, inv, q, delay, u, w], inputs="e", outputs="u", check_unused=False)
        return control.ss(sys.A, sys.B, sys.C, sys.D, dt)


def equivalent_controller_response(
    c: np.ndarray, q: np.ndarray, pn_inv: np.ndarray, zm: np.ndarray
) -> np.ndarray:
    """Eq. (29) pointwise: ``(C + Q P_n^-1) / (1 - z^-m Q)``; ``zm = z^-m`` on the grid."""
    return (c + q * pn_inv) / (1 - zm * q)


def dob_sensitivity(p: np.ndarray, c: np.ndarray, q: np.ndarray, pn_inv: np.ndarray, zm: np.ndarray) -> np.ndarray:
    """Eq. (30): ``S = (1 - z^-m Q) / (1 + P C + (P P_n^-1 - z^-m) Q)``."""
    return (1 - zm * q) / (1 + p * c + (p * pn_inv - zm) * q)


def approximate_dob_sensitivity(p: np.ndarray, c: np.ndarray, q: np.ndarray, zm: np.ndarray) -> np.ndarray:
    """Eq. (31): ``S ~ (1 - z^-m Q) / (1 + P C)``, valid where ``P ~ z^-m P_n``."""
    return (1 - zm * q) / (1 + p * c)


def dob_output_response(p: np.ndarray, q: np.ndarray, pn: np.ndarray, zm: np.ndarray) -> np.ndarray:
    """Eq. (27): ``G_{d->y} = (1 - z^-m Q) P P_n / ((1 - z^-m Q) P_n + Q P)``."""
    return (1 - zm * q) * p * pn / ((1 - zm * q) * pn + q * p)

