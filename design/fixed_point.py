"""Filters as firmware runs them: every filters.json block as second-order sections, its
coefficients in fixed point as CMSIS-DSP and the delta-operator sections hold them, and
the frequency responses of both.

Every block of filters.json becomes ``gain * z^-delay * prod_i H_i(z)`` with sections

    H_i(z) = (b0 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2),
    y[n] = b0 x[n] + b1 x[n-1] + b2 x[n-2] - a1 y[n-1] - a2 y[n-2]      (scipy's sign),

each section's numerator scaled to ``max |b_i| = 1`` (its scale moves into ``gain``). The
RDOB Q filter of eq. (36) is not expanded into its ~N-order polynomial: it is kept by
its structure (``alpha``, ``N``, ``m``, the short zero-phase ``q`` as FIR taps over
all-pole sections, and the two delay-line lengths), as the simulator's ring buffers
implement it.

Fixed point ``Qf`` (``f = 15``: int16, ``f = 31``: int32). A number ``c`` is stored as an
integer ``q`` and a shift ``s``, ``c ~ q 2^(s - f)``; :func:`fixed_point` takes the
smallest ``s`` for which ``|q| <= 2^f - 1`` and rounds ``c 2^(f - s)`` to nearest (ties
away from zero), saturating to ``[-2^f, 2^f - 1]``. A block is realised in one of two
forms:

- ``"df1"``: every section a stage of CMSIS-DSP's ``arm_biquad_cascade_df1_q15`` /
  ``_q31`` (:mod:`design.cmsis`): the stage's coefficients with CMSIS's sign of ``a1``,
  ``a2`` (``a_cmsis = -a``), one ``postShift`` for the block (the smallest ``s >= 0``
  above over all its coefficients; 1 for stable sections, ``|a1| < 2``), the gain as
  ``arm_scale_q15`` / ``_q31``'s ``(scaleFract, shift)``.
- ``"delta"`` (what ``filters.h`` recommends and result.json's ``q15`` / ``q31`` are):
  the sections with a pole or a zero within :data:`NEAR_ONE` of ``z = 1`` as
  delta-operator sections, the others as in ``"df1"``. In direct form a pair of roots
  at a distance ``d`` from ``z = 1`` moves by about ``sqrt(step)`` when its
  coefficients are rounded to ``step`` (Q15 with postShift 1: 2^-14, so ~8e-3): the
  VCM LQG controller's zero pair (radius 0.99864, ``d ~ 2e-3``) lands on ``z = 1``.
  With ``s = z - 1`` a section is

      H_i = (g2 s^2 + g1 s + g0) / (s^2 + b1 s + b0),
      b1 = 2 + a1,  b0 = 1 + a1 + a2,  g2 = b0_z,  g1 = 2 b0_z + b1_z,  g0 = b0_z + b1_z + b2_z

  (``b*_z`` the section's numerator above), and each of its five coefficients is stored
  with its own shift: near ``z = 1`` they are small and keep their relative precision,
  and so do the roots. The section runs on accumulators (:func:`design.cmsis.delta_q15`);
  an exact integrator is ``b1 = 1, b0 = 0``, exact in any format.

FIR taps share one shift per array (CMSIS's ``arm_fir_q15`` takes the integers, time
reversed, and the firmware applies ``2^s`` after it); every scalar (gain, ``alpha^N``)
has its own shift.

Only the coefficients are modelled; signal round-off and overflow depend on the
firmware's scaling. ``dualservo.firmware`` writes these blocks to ``filters.h`` and
``filters.mat``; ``validation.quantisation`` judges what the quantised coefficients do
to ``|S|``, the margins and the simulated closed loops.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

import control
import numpy as np
import scipy.linalg
import scipy.signal as sig
from numpy.typing import ArrayLike

from dualservo.design.errors import FirmwareError
from dualservo.design.lti import freqresp
from dualservo.design.margins import margin_grid

__all__ = [
    "FirmwareError",
    "Format",
    "Form",
    "FIXED_POINT_BITS",
    "FORMS",
    "NEAR_ONE",
    "FixedPoint",
    "fixed_point",
    "Df1Stages",
    "DeltaSections",
    "FixedSos",
    "SosBlock",
    "RdobBlock",
    "firmware_blocks",
    "doc_response",
    "response_errors",
    "unstable_sections",
    "block_grid",
    "delay_response",
    "ss_response",
    "SchurForm",
]

Format = Literal["float", "q15", "q31"]
FixedFormat = Literal["q15", "q31"]
Form = Literal["delta", "df1"]
FIXED_POINT_BITS: dict[FixedFormat, int] = {"q15": 15, "q31": 31}
FORMATS: tuple[Format, ...] = ("float", "q15", "q31")
FORMS: tuple[Form, ...] = ("delta", "df1")
# A section with a pole or a zero closer than this to z = 1 becomes a delta section in
# form "delta" (0.1 is ~400 Hz at the seed's 26.4 kHz; Q15's direct form already loses
# roots at ~8e-3, so the margin is wide).
NEAR_ONE = 0.1
# A block whose sections reproduce its filters.json realisation worse than this is refused.
_CONVERSION_TOLERANCE = 1e-6


# --------------------------------------------------------------------------- fixed point


@dataclass(frozen=True)
class FixedPoint:
    """Integers ``q`` with one shift: ``value ~ q * 2**(shift - frac_bits)``.

    Attributes
    ----------
    q : ndarray of int64
        Rounded (to nearest, ties away from zero) and saturated to
        ``[-2^frac_bits, 2^frac_bits - 1]``.
    shift : int
        Smallest integer for which the largest ``|value|`` fits (or the ``min_shift``
        :func:`fixed_point` was given).
    frac_bits : int
        15 (int16 storage) or 31 (int32).
    """

    q: np.ndarray
    shift: int
    frac_bits: int

    @property
    def value(self) -> np.ndarray:
        """The stored numbers as reals (what the firmware computes with)."""
        return self.q.astype(float) * 2.0 ** (self.shift - self.frac_bits)


def fixed_point(values: np.ndarray | float, frac_bits: int, *, min_shift: int | None = None) -> FixedPoint:
    """Quantise ``values`` with one shift (the format of the module docstring).

    Parameters
    ----------
    values : float or ndarray
        Coefficients sharing one shift.
    frac_bits : int
        ``f`` of ``Qf``: 15 (int16 storage) or 31 (int32).
    min_shift : int, optional
        The least shift allowed (0 for CMSIS's ``postShift``).

    Raises
    ------
    FirmwareError
        For a non-finite value.
    """
    v = np.asarray(values, float)
    if not np.all(np.isfinite(v)):
        raise FirmwareError(f"cannot quantise non-finite coefficients {v}")
    top = 2**frac_bits - 1
    biggest = float(np.max(np.abs(v))) if v.size else 0.0
    shift = 0 if biggest == 0 else int(np.frexp(biggest)[1])
    while _round_half_away(biggest * 2.0 ** (frac_bits - shift)) > top:
        shift += 1
    if min_shift is not None:
        shift = max(shift, min_shift)
    q = np.clip(_round_half_away(v * 2.0 ** (frac_bits - shift)), -top - 1, top).astype(np.int64)
    return FixedPoint(q, shift, frac_bits)


def _round_half_away(x):
    return np.sign(x) * np.floor(np.abs(x) + 0.5)


# --------------------------------------------------------------------------- fixed-point forms


def _to_delta(sections: np.ndarray) -> np.ndarray:
    """``[b1, b0, g2, g1, g0]`` (module docstring) of ``[b0, b1, b2, a1, a2]`` rows."""
    b0, b1, b2, a1, a2 = np.asarray(sections, float).T
    return np.column_stack([2 + a1, 1 + a1 + a2, b0, 2 * b0 + b1, b0 + b1 + b2])


def _from_delta(delta: np.ndarray) -> np.ndarray:
    """The inverse of :func:`_to_delta` (exact to double rounding of small numbers)."""
    beta1, beta0, g2, g1, g0 = np.asarray(delta, float).T
    return np.column_stack([g2, g1 - 2 * g2, g0 - g1 + g2, beta1 - 2, beta0 - beta1 + 1])


@dataclass(frozen=True)
class Df1Stages:
    """Sections as one CMSIS-DSP ``arm_biquad_cascade_df1`` instance.

    Attributes
    ----------
    index : tuple of int
        Which sections of the block, in order.
    coeffs : ndarray of int64
        ``pCoeffs``: q15 ``{b0, 0, b1, b2, a1, a2}`` (shape ``(6 n,)``), q31
        ``{b0, b1, b2, a1, a2}`` (``(5 n,)``), CMSIS's sign of ``a1``, ``a2``.
    post_shift : int
        ``postShift``: a coefficient ``c`` is ``coeffs * 2^(post_shift - f)``.
    frac_bits : int
    """

    index: tuple[int, ...]
    coeffs: np.ndarray
    post_shift: int
    frac_bits: int

    @classmethod
    def of(cls, sections: np.ndarray, index: tuple[int, ...], frac_bits: int) -> Df1Stages:
        rows = np.asarray(sections, float)[list(index)].reshape(-1, 5)
        cmsis = np.column_stack([rows[:, :3], -rows[:, 3:]])
        fx = fixed_point(cmsis, frac_bits, min_shift=0)
        q = fx.q.reshape(-1, 5)
        if frac_bits == 15:
            q = np.column_stack([q[:, :1], np.zeros((len(q), 1), np.int64), q[:, 1:]])
        return cls(tuple(index), q.ravel(), fx.shift, frac_bits)

    @property
    def stages(self) -> np.ndarray:
        """``(n, 5)`` integers ``[b0, b1, b2, a1, a2]`` (CMSIS's sign)."""
        q = self.coeffs.reshape(len(self.index), 6 if self.frac_bits == 15 else 5)
        return q[:, [0, 2, 3, 4, 5]] if self.frac_bits == 15 else q

    def values(self) -> np.ndarray:
        """``(n, 5)`` reals ``[b0, b1, b2, a1, a2]`` in scipy's sign."""
        v = self.stages.astype(float) * 2.0 ** (self.post_shift - self.frac_bits)
        return np.column_stack([v[:, :3], -v[:, 3:]]) if len(v) else np.zeros((0, 5))


@dataclass(frozen=True)
class DeltaSections:
    """Delta-operator sections (module docstring), each coefficient with its own shift.

    Attributes
    ----------
    index : tuple of int
        Which sections of the block, in order.
    coeffs, shifts : (n, 5) ndarray of int64
        ``[beta1, beta0, gamma2, gamma1, gamma0]``: ``c = coeffs * 2^(shifts - f)``.
    frac_bits : int
    """

    index: tuple[int, ...]
    coeffs: np.ndarray
    shifts: np.ndarray
    frac_bits: int

    @classmethod
    def of(cls, sections: np.ndarray, index: tuple[int, ...], frac_bits: int) -> DeltaSections:
        delta = _to_delta(np.asarray(sections, float)[list(index)].reshape(-1, 5))
        fx = [fixed_point(c, frac_bits) for c in delta.ravel()]
        shape = delta.shape
        return cls(
            tuple(index),
            np.array([int(x.q) for x in fx], np.int64).reshape(shape),
            np.array([x.shift for x in fx], np.int64).reshape(shape),
            frac_bits,
        )

    def values(self) -> np.ndarray:
        """``(n, 5)`` reals ``[b0, b1, b2, a1, a2]`` in scipy's sign."""
        if not self.index:
            return np.zeros((0, 5))
        return _from_delta(self.coeffs.astype(float) * 2.0 ** (self.shifts - self.frac_bits).astype(float))


@dataclass(frozen=True)
class FixedSos:
    """A :class:`SosBlock` in fixed point: ``scale``, then the ``df1`` stages (one CMSIS
    instance), then the ``delta`` sections (form ``"delta"`` only).

    Attributes
    ----------
    form : {"delta", "df1"}
    scale : FixedPoint
        The gain as ``arm_scale``'s ``scaleFract = scale.q``, ``shift = scale.shift``.
    df1 : Df1Stages
    delta : DeltaSections
        Empty (no index) in form ``"df1"`` or when no section is near ``z = 1``.
    """

    form: Form
    scale: FixedPoint
    df1: Df1Stages
    delta: DeltaSections

    @property
    def gain(self) -> float:
        return float(self.scale.value)

    def sections(self) -> np.ndarray:
        """``(n_sections, 5)`` reals ``[b0, b1, b2, a1, a2]`` in the block's order."""
        n = len(self.df1.index) + len(self.delta.index)
        out = np.zeros((n, 5))
        for part in (self.df1, self.delta):
            if part.index:
                out[list(part.index)] = part.values()
        return out

    def delta_values(self) -> np.ndarray:
        """``(n_sections, 5)`` reals ``[beta1, beta0, gamma2, gamma1, gamma0]`` in the
        block's order: the delta sections' stored numbers, the stages' exactly (sums of
        multiples of one power of two)."""
        out = _to_delta(self.sections())
        if self.delta.index:
            d = self.delta
            out[list(d.index)] = d.coeffs.astype(float) * 2.0 ** (d.shifts - d.frac_bits).astype(float)
        return out


# --------------------------------------------------------------------------- blocks as sections


def _section_roots(sections: np.ndarray) -> list[np.ndarray]:
    """Zeros and poles of every section ``[b0, b1, b2, a1, a2]`` (an empty array for a
    numerator that is a pure delay)."""
    out = []
    for b0, b1, b2, a1, a2 in np.asarray(sections, float):
        out.append(np.roots([b0, b1, b2]) if (b0 or b1) else np.array([]))
        out.append(np.roots([1.0, a1, a2]))
    return out


@dataclass(frozen=True)
class SosBlock:
    """``gain * z^-delay_samples * prod_i H_i(z)``, sections ``[b0, b1, b2, a1, a2]``.

    Attributes
    ----------
    name : str
        The filters.json block name.
    gain : float
        Overall gain (the numerators are scaled to ``max |b| = 1``).
    delay_samples : int
        Pure delay [samples], the block's own plus any its realisation implied.
    sections : (n_sections, 5) ndarray
        ``[b0, b1, b2, a1, a2]`` per section, ``a0 = 1``; a pure gain has one unit section.
    source : str
        The filters.json realisation it came from.
    """

    name: str
    gain: float
    delay_samples: int
    sections: np.ndarray
    source: str
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def near_one(self) -> tuple[int, ...]:
        """Sections with a pole or a zero within :data:`NEAR_ONE` of ``z = 1``."""
        if "near_one" not in self._cache:
            self._cache["near_one"] = tuple(
                i
                for i, row in enumerate(self.sections)
                if any(np.any(np.abs(r - 1) < NEAR_ONE) for r in _section_roots(row[None]))
            )
        return self._cache["near_one"]

    def fixed(self, fmt: FixedFormat, form: Form = "delta") -> FixedSos:
        """The block in ``fmt`` and ``form`` (module docstring)."""
        key = ("fixed", fmt, form)
        if key not in self._cache:
            bits = FIXED_POINT_BITS[fmt]
            delta = self.near_one if form == "delta" else ()
            rest = tuple(i for i in range(len(self.sections)) if i not in delta)
            self._cache[key] = FixedSos(
                form,
                fixed_point(self.gain, bits),
                Df1Stages.of(self.sections, rest, bits),
                DeltaSections.of(self.sections, delta, bits),
            )
        return self._cache[key]

    def coefficients(self, fmt: Format = "float", form: Form = "delta") -> tuple[float, np.ndarray]:
        """``(gain, sections)`` as the firmware in ``fmt`` and ``form`` has them."""
        if fmt == "float":
            return self.gain, self.sections
        key = ("values", fmt, form)
        if key not in self._cache:
            fx = self.fixed(fmt, form)
            self._cache[key] = (fx.gain, fx.sections())
        return self._cache[key]

    def dc_leading(self, fmt: Format = "float", form: Form = "delta") -> tuple[float, float]:
        """The leading term ``c s^k`` of the block about ``z = 1`` (``s = z - 1``), as
        ``(k, c)``: each section's lowest non-zero coefficients in ``s`` (module
        docstring), so that an exact integrator (``beta0 = 0``) or a zero that
        quantisation puts exactly on ``z = 1`` (``gamma0 = 0``) shows in ``k``; ``k`` is
        ``inf`` for a block that is zero."""
        if fmt == "float":
            gain, delta = self.gain, _to_delta(self.sections)
        else:
            fx = self.fixed(fmt, form)
            gain, delta = fx.gain, fx.delta_values()
        order, coef = 0.0, gain
        for beta1, beta0, g2, g1, g0 in delta:
            num = [(k, c) for k, c in enumerate((g0, g1, g2)) if c != 0]
            den = [(k, c) for k, c in enumerate((beta0, beta1, 1.0)) if c != 0]
            if not num or coef == 0:
                return float("inf"), 0.0
            order += num[0][0] - den[0][0]
            coef *= num[0][1] / den[0][1]
        return order, coef

    def f32_stages(self) -> np.ndarray:
        """``(n_sections, 5)`` float32 ``{b0, b1, b2, a1, a2}`` of ``arm_biquad_cascade_df1_f32``
        and ``arm_biquad_cascade_df2T_f32`` (CMSIS's sign), the gain folded into the
        first stage's numerator."""
        s = np.column_stack([self.sections[:, :3], -self.sections[:, 3:]])
        s[0, :3] *= self.gain
        return s.astype(np.float32)

    def response(
        self,
        f_hz: np.ndarray,
        dt: float,
        fmt: Format = "float",
        form: Form = "delta",
        *,
        unit_delay: np.ndarray | None = None,
    ) -> np.ndarray:
        """Frequency response on ``f_hz`` [Hz] with the coefficients of ``fmt``, ``form``;
        ``unit_delay``: ``z^-1`` on ``f_hz`` (:func:`delay_response`), if already computed."""
        g, s = self.coefficients(fmt, form)
        zi = delay_response(f_hz, dt, 1) if unit_delay is None else unit_delay
        h = g * _sections_response(s, zi)
        return h if not self.delay_samples else h * delay_response(f_hz, dt, self.delay_samples)

    def pole_radii(self, fmt: Format = "float", form: Form = "delta") -> np.ndarray:
        """Largest pole modulus of each section, shape (n_sections,)."""
        key = ("radii", fmt, form if fmt != "float" else "")
        if key not in self._cache:
            self._cache[key] = _pole_radii(self.coefficients(fmt, form)[1])
        return self._cache[key]


@dataclass(frozen=True)
class RdobBlock:
    """The enhanced RDOB's Q filter by its structure (eq. (36), design/rdob.py ``RdobQ``):

    ``d_hat[k] = alpha^N (n_q/d_q) d_hat[k - D_q] + (1 - alpha^N) (n_h/d_h) w[k - D_h]``,

    i.e. ``Q = (1 - alpha^N) z^-D_h (n_h/d_h) / (1 - alpha^N z^-D_q n_q/d_q)`` with
    ``D_q = N - advance_q``, ``D_h = N - m - advance_h``; ``n_q``, ``n_h`` are FIR taps,
    ``d_q``, ``d_h`` all-pole sections. ``h`` is ``q`` unless filters.json gives it.
    """

    name: str
    alpha: float
    period: int
    rel_degree: int
    advance_q: int
    advance_h: int
    q_taps: np.ndarray
    q_den: SosBlock
    h_taps: np.ndarray | None = None
    h_den: SosBlock | None = None
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def alpha_n(self) -> float:
        return self.alpha**self.period

    @property
    def delay_q(self) -> int:
        return self.period - self.advance_q

    @property
    def delay_h(self) -> int:
        return self.period - self.rel_degree - self.advance_h

    def scalars(self, fmt: Format = "float") -> tuple[float, float]:
        """``(alpha^N, 1 - alpha^N)`` as the firmware in ``fmt`` has them (each its own
        constant, as ``arm_scale``'s pair)."""
        pair = (self.alpha_n, 1.0 - self.alpha_n)
        if fmt == "float":
            return pair
        if ("scalars", fmt) not in self._cache:
            self._cache["scalars", fmt] = tuple(
                float(fixed_point(v, FIXED_POINT_BITS[fmt]).value) for v in pair
            )
        return self._cache["scalars", fmt]

    @property
    def dens(self) -> tuple[SosBlock, ...]:
        """The all-pole sections ``d_q`` (and ``d_h`` where ``h`` has its own)."""
        return (self.q_den,) if self.h_den is None else (self.q_den, self.h_den)

    def taps(self, which: Literal["q", "h"], fmt: Format = "float") -> np.ndarray:
        t = self.q_taps if which == "q" or self.h_taps is None else self.h_taps
        if fmt == "float":
            return t
        if (which, fmt) not in self._cache:
            self._cache[which, fmt] = fixed_point(t, FIXED_POINT_BITS[fmt]).value
        return self._cache[which, fmt]

    def q_response(
        self, f_hz: np.ndarray, dt: float, fmt: Format = "float", form: Form = "delta", *, unit_delay=None
    ) -> np.ndarray:
        """``n_q / d_q`` (the causal, delayed ``q``)."""
        zi = delay_response(f_hz, dt, 1) if unit_delay is None else unit_delay
        return _fir_response(self.taps("q", fmt), zi) * self.q_den.response(f_hz, dt, fmt, form, unit_delay=zi)

    def h_response(
        self, f_hz: np.ndarray, dt: float, fmt: Format = "float", form: Form = "delta", *, unit_delay=None
    ) -> np.ndarray:
        """``n_h / d_h`` (the causal, delayed numerator ``h``; ``q`` where there is none)."""
        zi = delay_response(f_hz, dt, 1) if unit_delay is None else unit_delay
        if self.h_taps is None or self.h_den is None:
            return self.q_response(f_hz, dt, fmt, form, unit_delay=zi)
        return _fir_response(self.taps("h", fmt), zi) * self.h_den.response(f_hz, dt, fmt, form, unit_delay=zi)

    def response(
        self, f_hz: np.ndarray, dt: float, fmt: Format = "float", form: Form = "delta", *, unit_delay=None
    ) -> np.ndarray:
        """``Q`` on ``f_hz`` [Hz] with the coefficients of ``fmt``, ``form``; ``unit_delay``:
        ``z^-1`` on ``f_hz``, if already computed."""
        zi = delay_response(f_hz, dt, 1) if unit_delay is None else unit_delay
        a_n, one_minus = self.scalars(fmt)
        num = one_minus * delay_response(f_hz, dt, self.delay_h) * self.h_response(f_hz, dt, fmt, form, unit_delay=zi)
        q = self.q_response(f_hz, dt, fmt, form, unit_delay=zi)
        return num / (1 - a_n * delay_response(f_hz, dt, self.delay_q) * q)

    def comb_loop_gain(self, f_hz: np.ndarray, dt: float, fmt: Format = "float", form: Form = "delta") -> float:
        """``max |alpha^N n_q/d_q|`` on ``f_hz``: below 1 (and stable ``d_q``) the
        recursion on ``d_hat`` is stable by the small-gain theorem."""
        return float(np.max(np.abs(self.scalars(fmt)[0] * self.q_response(f_hz, dt, fmt, form))))

    def pole_radii(self, fmt: Format = "float", form: Form = "delta") -> np.ndarray:
        return np.concatenate([d.pole_radii(fmt, form) for d in self.dens])

    def implementation(
        self, fmt: Format = "float", form: Form = "delta"
    ) -> tuple[float, np.ndarray, np.ndarray, int, np.ndarray, np.ndarray, int]:
        """The ring-buffer filters as ``fmt`` and ``form`` realise them, in the terms of
        :meth:`design.rdob.RdobQ.implementation`: ``(alpha^N, n_q, d_q, D_q, n_h, d_h,
        D_h)``, polynomials in ``z^-1`` with ``d[0] = 1``; the quantised ``1 - alpha^N``
        is folded into ``n_h`` (``n_h (1 - alpha^N)_q / (1 - (alpha^N)_q)``), the
        quantised ``q_den`` / ``h_den`` gains into ``n_q`` / ``n_h``."""
        a_n, one_minus = self.scalars(fmt)

        def rational(taps: np.ndarray, den: SosBlock) -> tuple[np.ndarray, np.ndarray]:
            g, s = den.coefficients(fmt, form)
            n, d = g * taps, np.ones(1)
            for b0, b1, b2, a1, a2 in s:
                n, d = np.convolve(n, [b0, b1, b2]), np.convolve(d, [1.0, a1, a2])
            return np.trim_zeros(n, "b"), np.trim_zeros(d, "b")

        nq, dq = rational(self.taps("q", fmt), self.q_den)
        if self.h_taps is None or self.h_den is None:
            nh, dh = nq, dq
        else:
            nh, dh = rational(self.taps("h", fmt), self.h_den)
        return a_n, nq, dq, self.delay_q, nh * (one_minus / (1.0 - a_n)), dh, self.delay_h


def delay_response(f_hz: np.ndarray, dt: float, n: int) -> np.ndarray:
    """``z^-n`` on ``f_hz`` [Hz], shape (n_f,), with ``z = exp(j 2 pi f dt)``, ``dt`` [s]."""
    return np.exp(-2j * np.pi * np.asarray(f_hz, float) * dt * n)


def _fir_response(taps: np.ndarray, zi: np.ndarray) -> np.ndarray:
    """``sum_k taps[k] z^-k`` from ``zi = z^-1``: Horner's rule over the taps for a grid,
    powers and one matrix product for the few points of a refinement (Horner is a Python
    loop over the taps)."""
    t = np.asarray(taps, float)
    zi = np.asarray(zi)
    if zi.size <= 64:
        return np.power.outer(zi, np.arange(t.size)) @ t
    return np.polyval(t[::-1], zi)


def _sections_response(sections: np.ndarray, zi: np.ndarray) -> np.ndarray:
    """``prod_i H_i`` from ``zi = z^-1``."""
    h = np.ones(np.shape(zi), complex)
    for b0, b1, b2, a1, a2 in sections:
        h *= (b0 + zi * (b1 + zi * b2)) / (1 + zi * (a1 + zi * a2))
    return h


def _pole_radii(sections: np.ndarray) -> np.ndarray:
    """Largest ``|z|`` of each section's poles, from the roots in ``s = z - 1`` (accurate
    for poles near ``z = 1``: an exact integrator gives exactly 1)."""
    out = []
    for beta1, beta0 in _to_delta(np.asarray(sections, float).reshape(-1, 5))[:, :2]:
        out.append(float(np.max(np.abs(1 + np.roots([1.0, beta1, beta0])))))
    return np.array(out)


def _zpk_sections(z: np.ndarray, p: np.ndarray, k: float) -> tuple[float, np.ndarray]:
    """``(gain, sections)`` of ``k prod(z - z_i)/prod(z - p_i)`` with ``len(z) == len(p)``."""
    # roots that are exactly 0 come back as ~1e-20 (ss2zpk) or, double, ~1e-8 (np.roots); a
    # root below 1e-7 changes a coefficient by less than a Q31 step, so it is made 0 and cancels
    zl, pl = ([0j if abs(r) < 1e-7 else complex(r) for r in np.asarray(v, complex)] for v in (z, p))
    # a zero and a pole both exactly at the origin cancel; they would only make unit sections
    while 0 in zl and 0 in pl:
        zl.remove(0)
        pl.remove(0)
    z, p = np.array(zl, complex), np.array(pl, complex)
    if not pl:
        return float(k), np.array([[1.0, 0.0, 0.0, 0.0, 0.0]])
    sos = sig.zpk2sos(np.array(z), np.array(p), k)
    return _normalise_sections(sos)


def _normalise_sections(sos: np.ndarray) -> tuple[float, np.ndarray]:
    """Divide by ``a0`` and scale each numerator to ``max |b| = 1``."""
    sos = np.asarray(sos, float).reshape(-1, 6)
    gain, rows = 1.0, []
    for b0, b1, b2, a0, a1, a2 in sos:
        b = np.array([b0, b1, b2]) / a0
        scale = float(np.max(np.abs(b)))
        if scale == 0:
            return 0.0, np.array([[1.0, 0.0, 0.0, 0.0, 0.0]])
        gain *= scale
        rows.append([*(b / scale), a1 / a0, a2 / a0])
    return gain, np.array(rows)


def _tf_zpk(num: np.ndarray, den: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Zeros, poles (in ``z``, equal in number), gain and pure delay of ``num(z^-1)/den(z^-1)``."""
    num, den = (
        np.trim_zeros(np.asarray(num, float), "b"),
        np.trim_zeros(np.asarray(den, float), "b"),
    )
    if not den.size or den[0] == 0:
        raise FirmwareError(
            f"the denominator {den.tolist()} must have a non-zero first coefficient"
        )
    nz = np.flatnonzero(num)
    if not nz.size:
        return np.array([]), np.array([]), 0.0, 0
    delay = int(nz[0])
    num = num[delay:]
    # num(z^-1)/den(z^-1) = (n0/d0) z^(len den - len num) prod(z - z_i)/prod(z - p_i)
    zeros, poles = np.roots(num), np.roots(den)
    extra = den.size - num.size
    zeros = np.concatenate([zeros, np.zeros(max(extra, 0))])
    poles = np.concatenate([poles, np.zeros(max(-extra, 0))])
    return zeros, poles, num[0] / den[0], delay


def _ss_zpk(A, B, C, D) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Zeros (padded with ``r`` at the origin), poles, gain and relative degree ``r`` of a
    SISO state space, without its transfer-function polynomials.

    The poles are the eigenvalues of ``A``, the zeros the finite generalised eigenvalues
    of the system pencil ``([[A, B], [C, D]], diag(I, 0))`` (Emami-Naeini & Van Dooren,
    Automatica 18 (1982) 415), both after balancing ``A``; the gain is fitted to the
    state space's own response on the unit circle. ``scipy.signal.ss2zpk`` goes through
    the characteristic polynomial, whose roots a 50-state controller (the MIMO LQG's
    C_v) loses to its coefficients' rounding: its sections were off by 1e2 relative.
    """
    A = np.asarray(A, float).reshape(len(A), -1) if len(A) else np.zeros((0, 0))
    d = float(np.asarray(D, float).item())
    if A.size == 0:
        return np.array([]), np.array([]), d, 0
    n = A.shape[0]
    A, T = scipy.linalg.matrix_balance(A, permute=False)
    B = np.linalg.solve(T, np.asarray(B, float).reshape(n, 1))
    C = np.asarray(C, float).reshape(1, n) @ T
    poles = np.linalg.eigvals(A)
    pencil = np.block([[A, B], [C, np.array([[d]])]])
    E = np.zeros_like(pencil)
    E[:n, :n] = np.eye(n)
    w = scipy.linalg.eigvals(pencil, E)
    # the pencil's infinite eigenvalues (n + 1 - #zeros of them) come back as inf or as
    # values of order 1/eps
    scale = max(1.0, float(np.max(np.abs(poles))))
    zeros = w[np.isfinite(w) & (np.abs(w) < 1e8 * scale)]
    r = poles.size - zeros.size
    z = np.exp(2j * np.pi * (np.arange(16) + 0.5) / 33)  # 16 points on the upper half circle
    h = (C @ np.linalg.solve(z[:, None, None] * np.eye(n) - A, np.broadcast_to(B, (z.size, n, 1))))[:, 0, 0] + d
    shape = np.prod(z[:, None] - zeros[None, :], axis=1) / np.prod(z[:, None] - poles[None, :], axis=1)
    k = float(np.real(np.vdot(shape, h) / np.vdot(shape, shape)))
    return np.concatenate([zeros, np.zeros(r)]), poles, k, r


def doc_response(block: dict, f_hz: np.ndarray) -> np.ndarray:
    """A filters.json block's frequency response on ``f_hz`` [Hz], from its own realisation."""
    dt = float(block["sample_time_s"])
    kind = block["realisation"]
    if kind == "ss":
        h = ss_response(block["A"], block["B"], block["C"], block["D"], f_hz, dt)
    elif kind == "tf":
        zi = delay_response(f_hz, dt, 1)
        h = _fir_response(block["num"], zi) / _fir_response(block["den"], zi)
    elif kind == "sos":
        s = np.asarray(block["sos"], float).reshape(-1, 6)
        h = _sections_response(
            np.column_stack([s[:, :3] / s[:, 3:4], s[:, 4:] / s[:, 3:4]]), delay_response(f_hz, dt, 1)
        )
    elif kind == "fir":
        h = _fir_response(_fir_taps(block), delay_response(f_hz, dt, 1))
    else:
        raise FirmwareError(f"unknown realisation {kind!r}; expected 'ss', 'tf', 'sos' or 'fir'")
    return h * delay_response(f_hz, dt, int(block.get("delay_samples", 0)))


def ss_response(
    A: ArrayLike,
    B: ArrayLike,
    C: ArrayLike,
    D: ArrayLike,
    f_hz: ArrayLike,
    dt: float,
    *,
    method: Literal["solve", "schur"] = "solve",
) -> np.ndarray:
    """``C (zI - A)^-1 B + D`` of a SISO system.

    ``"solve"``: :func:`design.lti.freqresp` (the Hessenberg form once, then a solve a
    frequency vectorised over the grid; as accurate for the controllers, whose states
    span many decades, as SLICOT's TB05AD). ``"schur"``: the complex Schur form
    ``A = Z T Z^H`` once, then one back-substitution in ``T`` vectorised over the
    frequencies, ``O(n^2)`` a frequency instead of ``O(n^3)``; for well-scaled systems
    such as the modal plants (it agrees with ``"solve"`` to ~1e-14 on them, and loses
    digits where ``|H|`` is far below ``|C| |B|``).

    Parameters
    ----------
    A, B, C, D : array_like, shapes (n, n), (n, 1), (1, n), (1, 1)
        Discrete state-space matrices; ``n = 0`` for a pure gain.
    f_hz : array_like, shape (n_f,)
        Frequencies [Hz].
    dt : float
        Sample time [s].
    method : {"solve", "schur"}

    Returns
    -------
    H : (n_f,) complex ndarray
    """
    f = np.atleast_1d(np.asarray(f_hz, float))
    d = float(np.asarray(D, float).item())
    A = np.asarray(A, float)
    if A.size == 0:
        return np.full(f.shape, d, complex)
    n = A.shape[0]
    B, C = np.asarray(B, float).reshape(n, 1), np.asarray(C, float).reshape(1, n)
    if method == "solve":
        return freqresp(control.ss(A, B, C, np.array([[d]]), dt), f)
    return SchurForm.of(A, B, C, D, dt).response(f)


@dataclass(frozen=True)
class SchurForm:
    """A discrete SISO system ``(A, B, C, D)`` in complex Schur form, ``A = Z T Z^H``:
    ``H(z) = c (zI - T)^-1 b + d`` with ``b = Z^H B``, ``c = C Z``, evaluated by one
    back-substitution in ``T`` (see :func:`ss_response`, ``method="schur"``); the
    decomposition is paid once for every later evaluation.

    Attributes
    ----------
    T : (n, n) complex ndarray
        Upper triangular.
    b, c : (n,) complex ndarray
    d : float
    dt : float
        Sample time [s].
    """

    T: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: float
    dt: float

    @classmethod
    def of(cls, A: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike, dt: float) -> SchurForm:
        A = np.asarray(A, float)
        n = A.shape[0]
        T, Z = scipy.linalg.schur(A, output="complex")
        b = Z.conj().T @ np.asarray(B, float).reshape(n)
        c = np.asarray(C, float).reshape(n) @ Z
        return cls(T, b, c, float(np.asarray(D, float).item()), float(dt))

    def response(self, f_hz: ArrayLike) -> np.ndarray:
        """``H`` on ``f_hz`` [Hz], shape (n_f,)."""
        f = np.atleast_1d(np.asarray(f_hz, float))
        z = np.exp(2j * np.pi * f * self.dt)
        T, n = self.T, self.T.shape[0]
        x = np.empty((n, f.size), complex)  # rows contiguous: each step one matrix-vector product
        for i in range(n - 1, -1, -1):
            x[i] = (self.b[i] + T[i, i + 1 :] @ x[i + 1 :]) / (z - T[i, i])
        return self.c @ x + self.d


def _fir_taps(block: dict) -> np.ndarray:
    for key in ("taps", "num", "b"):
        if key in block:
            return np.asarray(block[key], float)
    raise FirmwareError(f"a 'fir' block needs 'taps'; it has {sorted(block)}")


def _sos_block(name: str, block: dict) -> SosBlock:
    kind = block["realisation"]
    delay = int(block.get("delay_samples", 0))
    if kind == "sos":
        gain, sections = _normalise_sections(block["sos"])
        return SosBlock(name, gain, delay, sections, kind)
    if kind == "ss":
        z, p, k, extra = _ss_zpk(block["A"], block["B"], block["C"], block["D"])
    elif kind == "tf":
        z, p, k, extra = _tf_zpk(block["num"], block["den"])
    elif kind == "fir":
        z, p, k, extra = _tf_zpk(_fir_taps(block), np.ones(1))
    else:
        raise FirmwareError(
            f"block {name}: unknown realisation {kind!r}; expected 'ss', 'tf', 'sos' or 'fir'"
        )
    gain, sections = _zpk_sections(z, p, k)
    return SosBlock(name, gain, delay + extra, sections, kind)


def _all_pole(name: str, den: np.ndarray) -> SosBlock:
    den = np.asarray(den, float)
    z, p, k, _ = _tf_zpk(np.array([1.0]), den)
    gain, sections = _zpk_sections(z, p, k)
    return SosBlock(name, gain, 0, sections, "tf")


def _rdob_blocks(name: str, block: dict) -> list[RdobBlock]:
    """The RDOB Q of a filters.json ``structure``, for each advance of ``q`` it allows.

    With a numerator ``h`` of its own, ``structure["advance"]`` is the larger of the two
    advances; unless ``q_advance`` is given, every ``advance_q <= advance`` is a
    candidate, and the one that reproduces the block's tf is kept (:func:`firmware_blocks`).
    """
    st = block["structure"]
    q_num = np.asarray(st.get("q_delayed_num", [1.0]), float)
    q_den = np.asarray(st.get("q_delayed_den", [1.0]), float)
    advance = int(st["advance"]) if "q_delayed_num" in st or "h_delayed_num" in st else 0
    h_taps = h_den = None
    adv_h = None
    if "h_delayed_num" in st:
        d_h = np.asarray(st["h_delayed_den"], float)
        h_taps = np.asarray(st["h_delayed_num"], float) / d_h[0]
        h_den = _all_pole(name + "_h_den", d_h / d_h[0])
        adv_h = int(st.get("h_advance", st.get("advance_h", advance)))
    given = st.get("q_advance", st.get("advance_q"))
    if "q_delayed_num" not in st:
        adv_qs = [0]
    elif given is not None:
        adv_qs = [int(given)]
    else:
        adv_qs = [advance] + (list(range(advance)) if h_taps is not None else [])
    q_den_block = _all_pole(name + "_q_den", q_den / q_den[0])
    return [
        RdobBlock(
            name,
            float(st["alpha"]),
            int(st["period_samples"]),
            int(st["rel_degree"]),
            adv_q,
            adv_q if adv_h is None else adv_h,
            q_num / q_den[0],
            q_den_block,
            h_taps,
            h_den,
        )
        for adv_q in adv_qs
    ]


def response_errors(
    blk: SosBlock | RdobBlock,
    block: dict,
    f_hz: np.ndarray,
    fmt: FixedFormat,
    form: Form = "delta",
    *,
    reference: np.ndarray | None = None,
    quantised: np.ndarray | None = None,
) -> dict:
    """How far the ``fmt``, ``form`` coefficients take a block from its filters.json
    response on ``f_hz`` [Hz]: ``max |H_q/H - 1|`` and where, and
    ``max |H_q - H| / max |H|``. ``reference`` (:func:`doc_response`) and ``quantised``
    (``blk.response`` in ``fmt``, ``form``) on ``f_hz``, if already computed."""
    h = doc_response(block, f_hz) if reference is None else reference
    hq = blk.response(f_hz, float(block["sample_time_s"]), fmt, form) if quantised is None else quantised
    # a zero block (the parallel structure's P_m_hat) quantised to zero has no error
    rel = np.abs(np.divide(hq, h, out=np.ones(h.shape, complex), where=(h != 0) | (hq != 0)) - 1)
    i = int(np.argmax(rel))
    peak = float(np.max(np.abs(h)))
    return {
        "max_rel_response_error": float(rel[i]),
        "at_hz": float(f_hz[i]),
        "max_error_rel_peak": float(np.max(np.abs(hq - h))) / peak if peak > 0 else 0.0,
    }


def unstable_sections(blk: SosBlock | RdobBlock, fmt: FixedFormat, form: Form = "delta") -> list[dict]:
    """Sections whose poles leave the unit circle in ``fmt``, ``form`` (or reach it from
    inside): ``[{"section": i, "pole_radius": r, "pole_radius_quantised": r_q}]``."""
    pairs = zip(blk.pole_radii("float"), blk.pole_radii(fmt, form), strict=True)
    return [
        {"section": i, "pole_radius": float(r), "pole_radius_quantised": float(rq)}
        for i, (r, rq) in enumerate(pairs)
        if rq > 1 + 1e-12 or (rq >= 1 and r < 1)
    ]


def _check_block(name: str, fw: SosBlock | RdobBlock, block: dict, f_hz: np.ndarray) -> float:
    """Relative error of the exported double-precision form against filters.json."""
    dt = float(block["sample_time_s"])
    ref = doc_response(block, f_hz)
    err = float(np.max(np.abs(fw.response(f_hz, dt) - ref)) / max(np.max(np.abs(ref)), 1e-300))
    if not err < _CONVERSION_TOLERANCE:
        raise FirmwareError(
            f"block {name}: its {'structure' if isinstance(fw, RdobBlock) else 'sections'} "
            f"reproduce the filters.json realisation only to {err:.2e} (relative), expected "
            f"< {_CONVERSION_TOLERANCE:g}; an RDOB with a numerator h other than q needs "
            f"'h_delayed_num'/'h_delayed_den' in its structure"
        )
    return err


def _exported_block(label: str, name: str, block: dict, grid: np.ndarray) -> SosBlock | RdobBlock:
    if "structure" not in block:
        fw = _sos_block(name, block)
        _check_block(label, fw, block, grid)
        return fw
    first: FirmwareError | None = None
    for rdob in _rdob_blocks(name, block):
        try:
            _check_block(label, rdob, block, grid)
            return rdob
        except FirmwareError as exc:
            first = first or exc
    assert first is not None  # _rdob_blocks gives at least one form
    raise first


def firmware_blocks(
    filters_doc: dict, *, strict: bool = True
) -> tuple[dict[str, dict[str, SosBlock | RdobBlock]], dict[str, dict[str, str]]]:
    """Every block of every candidate as sections (RDOB Q filters by their structure),
    each checked against its filters.json realisation on a frequency grid.

    Returns
    -------
    blocks : dict
        By candidate, then block name.
    refused : dict
        By candidate, then block name: why a block could not be exported (only with
        ``strict=False``; such blocks are left out of ``blocks``).

    Raises
    ------
    FirmwareError
        With ``strict``, for an unknown realisation or a block the sections do not
        reproduce.
    """
    dt = float(filters_doc["sample_time_s"])
    grid = np.linspace(0.0, 0.5 / dt, 2049)[1:]
    out: dict[str, dict[str, SosBlock | RdobBlock]] = {}
    refused: dict[str, dict[str, str]] = {}
    for cand, blocks in filters_doc["candidates"].items():
        out[cand] = {}
        for name, block in blocks.items():
            try:
                fw = _exported_block(f"{cand}.{name}", name, block, grid)
            except (FirmwareError, KeyError, ValueError, np.linalg.LinAlgError) as exc:
                if strict:
                    raise FirmwareError(str(exc)) from exc
                refused.setdefault(cand, {})[name] = str(exc)
                continue
            out[cand][name] = fw
    return out, refused


# --------------------------------------------------------------------------- grids


def block_grid(dt: float, blocks: Mapping[str, SosBlock | RdobBlock]) -> np.ndarray:
    """Frequencies [Hz] resolving every section's poles and zeros, in double and in each
    fixed-point format and form: :func:`design.margins.margin_grid` (2000 log and 2000 linear
    points up to Nyquist, 32 around each root), for sample time ``dt`` [s]."""
    roots = []
    for blk in blocks.values():
        for sos_blk in [blk] if isinstance(blk, SosBlock) else blk.dens:
            for fmt in FORMATS:
                for form in FORMS if fmt != "float" else FORMS[:1]:
                    roots += _section_roots(sos_blk.coefficients(fmt, form)[1])
    return margin_grid(
        dt, poles=np.concatenate(roots) if roots else None, n_log=2000, n_lin=2000, per_pole=32
    )
