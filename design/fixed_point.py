"""Filters as firmware runs them: every filters.json block as second-order sections, its
coefficients in fixed point, and the frequency responses of both.

Every block of filters.json becomes ``gain * z^-delay * prod_i H_i(z)`` with sections

    H_i(z) = (b0 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2),
    y[n] = b0 x[n] + b1 x[n-1] + b2 x[n-2] - a1 y[n-1] - a2 y[n-2],

each section's numerator scaled to ``max |b_i| = 1`` (its scale moves into ``gain``). The
RDOB Q filter of eq. (36) is not expanded into its ~N-order polynomial: it is kept by
its structure (``alpha``, ``N``, ``m``, the short zero-phase ``q`` as FIR taps over
all-pole sections, and the two delay-line lengths), as the simulator's ring buffers
implement it.

Fixed point ``Qf`` (``f = 15``: int16, ``f = 31``: int32): a coefficient ``c`` is stored
as an integer ``q`` and a shift ``s`` with ``c ~ q 2^(s - f)``; ``s`` is the smallest
integer for which ``|q| <= 2^f - 1``, ``q`` is ``c 2^(f - s)`` rounded to nearest (ties
away from zero) and saturated to ``[-2^f, 2^f - 1]``. A section shares one shift (its
``|a1|`` is up to 2, so with ``max |b| = 1`` the usual shift is 1: Q14 / Q30 storage);
FIR taps share one shift per array; every scalar (gain, ``alpha^N``) has its own.

Only the coefficients are modelled; signal round-off and overflow depend on the
firmware's scaling. ``dualservo.firmware`` writes these blocks to ``filters.h`` and
``filters.mat``; ``validation.quantisation`` judges what the quantised coefficients do
to ``|S|`` and to the margins.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

import control
import numpy as np
import scipy.signal as sig
from numpy.typing import ArrayLike

from dualservo.design.errors import FirmwareError
from dualservo.design.lti import freqresp
from dualservo.design.margins import margin_grid

__all__ = [
    "FirmwareError",
    "Format",
    "FIXED_POINT_BITS",
    "FixedPoint",
    "fixed_point",
    "SosBlock",
    "RdobBlock",
    "firmware_blocks",
    "doc_response",
    "response_errors",
    "unstable_sections",
    "block_grid",
    "delay_response",
    "ss_response",
]

Format = Literal["float", "q15", "q31"]
FixedFormat = Literal["q15", "q31"]
FIXED_POINT_BITS: dict[FixedFormat, int] = {"q15": 15, "q31": 31}
FORMATS: tuple[Format, ...] = ("float", "q15", "q31")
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
        Smallest integer for which the largest ``|value|`` fits.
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


def fixed_point(values: np.ndarray | float, frac_bits: int) -> FixedPoint:
    """Quantise ``values`` with one shift (the format of the module docstring).

    Parameters
    ----------
    values : float or ndarray
        Coefficients sharing one shift.
    frac_bits : int
        ``f`` of ``Qf``: 15 (int16 storage) or 31 (int32).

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
    q = np.clip(_round_half_away(v * 2.0 ** (frac_bits - shift)), -top - 1, top).astype(np.int64)
    return FixedPoint(q, shift, frac_bits)


def _round_half_away(x):
    return np.sign(x) * np.floor(np.abs(x) + 0.5)


# --------------------------------------------------------------------------- blocks as sections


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

    def fixed(self, fmt: Literal["q15", "q31"]) -> tuple[FixedPoint, list[FixedPoint]]:
        """The gain and every section in ``fmt`` (one shift per section)."""
        bits = FIXED_POINT_BITS[fmt]
        return fixed_point(self.gain, bits), [fixed_point(row, bits) for row in self.sections]

    def coefficients(self, fmt: Format = "float") -> tuple[float, np.ndarray]:
        """``(gain, sections)`` as the firmware in ``fmt`` has them."""
        if fmt == "float":
            return self.gain, self.sections
        if fmt not in self._cache:
            g, rows = self.fixed(fmt)
            self._cache[fmt] = (float(g.value), np.array([r.value for r in rows]))
        return self._cache[fmt]

    def response(self, f_hz: np.ndarray, dt: float, fmt: Format = "float") -> np.ndarray:
        """Frequency response on ``f_hz`` [Hz] with the coefficients of ``fmt``."""
        g, s = self.coefficients(fmt)
        return g * delay_response(f_hz, dt, self.delay_samples) * _sections_response(s, f_hz, dt)

    def pole_radii(self, fmt: Format = "float") -> np.ndarray:
        """Largest pole modulus of each section, shape (n_sections,)."""
        return _pole_radii(self.coefficients(fmt)[1])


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
        """``(alpha^N, 1 - alpha^N)`` as the firmware in ``fmt`` has them."""
        pair = (self.alpha_n, 1.0 - self.alpha_n)
        if fmt == "float":
            return pair
        if ("scalars", fmt) not in self._cache:
            self._cache["scalars", fmt] = tuple(
                float(fixed_point(v, FIXED_POINT_BITS[fmt]).value) for v in pair
            )
        return self._cache["scalars", fmt]

    def taps(self, which: Literal["q", "h"], fmt: Format = "float") -> np.ndarray:
        t = self.q_taps if which == "q" or self.h_taps is None else self.h_taps
        if fmt == "float":
            return t
        if (which, fmt) not in self._cache:
            self._cache[which, fmt] = fixed_point(t, FIXED_POINT_BITS[fmt]).value
        return self._cache[which, fmt]

    def q_response(self, f_hz: np.ndarray, dt: float, fmt: Format = "float") -> np.ndarray:
        """``n_q / d_q`` (the causal, delayed ``q``)."""
        return _fir_response(self.taps("q", fmt), f_hz, dt) * self.q_den.response(f_hz, dt, fmt)

    def h_response(self, f_hz: np.ndarray, dt: float, fmt: Format = "float") -> np.ndarray:
        """``n_h / d_h`` (the causal, delayed numerator ``h``; ``q`` where there is none)."""
        if self.h_taps is None or self.h_den is None:
            return self.q_response(f_hz, dt, fmt)
        return _fir_response(self.taps("h", fmt), f_hz, dt) * self.h_den.response(f_hz, dt, fmt)

    def response(self, f_hz: np.ndarray, dt: float, fmt: Format = "float") -> np.ndarray:
        """``Q`` on ``f_hz`` [Hz] with the coefficients of ``fmt``."""
        a_n, one_minus = self.scalars(fmt)
        num = one_minus * delay_response(f_hz, dt, self.delay_h) * self.h_response(f_hz, dt, fmt)
        return num / (1 - a_n * delay_response(f_hz, dt, self.delay_q) * self.q_response(f_hz, dt, fmt))

    def comb_loop_gain(self, f_hz: np.ndarray, dt: float, fmt: Format = "float") -> float:
        """``max |alpha^N n_q/d_q|`` on ``f_hz``: below 1 (and stable ``d_q``) the
        recursion on ``d_hat`` is stable by the small-gain theorem."""
        return float(np.max(np.abs(self.scalars(fmt)[0] * self.q_response(f_hz, dt, fmt))))

    def pole_radii(self, fmt: Format = "float") -> np.ndarray:
        dens = [self.q_den] + ([self.h_den] if self.h_den is not None else [])
        return np.concatenate([d.pole_radii(fmt) for d in dens])


def delay_response(f_hz: np.ndarray, dt: float, n: int) -> np.ndarray:
    """``z^-n`` on ``f_hz`` [Hz], shape (n_f,), with ``z = exp(j 2 pi f dt)``, ``dt`` [s]."""
    return np.exp(-2j * np.pi * np.asarray(f_hz, float) * dt * n)


def _fir_response(taps: np.ndarray, f_hz: np.ndarray, dt: float) -> np.ndarray:
    zi = delay_response(f_hz, dt, 1)
    return np.polyval(np.asarray(taps, float)[::-1], zi)


def _sections_response(sections: np.ndarray, f_hz: np.ndarray, dt: float) -> np.ndarray:
    zi = delay_response(f_hz, dt, 1)
    h = np.ones(zi.shape, complex)
    for b0, b1, b2, a1, a2 in sections:
        h *= (b0 + zi * (b1 + zi * b2)) / (1 + zi * (a1 + zi * a2))
    return h


def _pole_radii(sections: np.ndarray) -> np.ndarray:
    return np.array([max(np.abs(np.roots([1.0, a1, a2])), default=0.0) for *_, a1, a2 in sections])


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
    A = np.asarray(A, float).reshape(len(A), -1) if len(A) else np.zeros((0, 0))
    if A.size == 0:
        return np.array([]), np.array([]), float(np.asarray(D, float).item()), 0
    zeros, poles, k = sig.ss2zpk(
        A, np.asarray(B, float), np.asarray(C, float), np.asarray(D, float)
    )
    zeros, k = np.atleast_1d(zeros), float(np.squeeze(k))
    # relative degree r: k prod(z - z_i)/prod(z - p_i) = z^-r k z^r prod(z - z_i)/prod(z - p_i)
    r = poles.size - zeros.size
    return np.concatenate([zeros, np.zeros(r)]), poles, k, r


def doc_response(block: dict, f_hz: np.ndarray) -> np.ndarray:
    """A filters.json block's frequency response on ``f_hz`` [Hz], from its own realisation."""
    dt = float(block["sample_time_s"])
    kind = block["realisation"]
    if kind == "ss":
        h = ss_response(block["A"], block["B"], block["C"], block["D"], f_hz, dt)
    elif kind == "tf":
        h = _fir_response(block["num"], f_hz, dt) / _fir_response(block["den"], f_hz, dt)
    elif kind == "sos":
        s = np.asarray(block["sos"], float).reshape(-1, 6)
        h = _sections_response(
            np.column_stack([s[:, :3] / s[:, 3:4], s[:, 4:] / s[:, 3:4]]), f_hz, dt
        )
    elif kind == "fir":
        h = _fir_response(_fir_taps(block), f_hz, dt)
    else:
        raise FirmwareError(f"unknown realisation {kind!r}; expected 'ss', 'tf', 'sos' or 'fir'")
    return h * delay_response(f_hz, dt, int(block.get("delay_samples", 0)))


def ss_response(
    A: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike, f_hz: ArrayLike, dt: float
) -> np.ndarray:
    """``C (zI - A)^-1 B + D`` of a SISO block: by batched solves (cheaper than
    python-control for a small block, or for the few frequencies of a margin
    refinement), by python-control for a block of more than 16 states on more than 64.

    Parameters
    ----------
    A, B, C, D : array_like, shapes (n, n), (n, 1), (1, n), (1, 1)
        Discrete state-space matrices; ``n = 0`` for a pure gain.
    f_hz : array_like, shape (n_f,)
        Frequencies [Hz].
    dt : float
        Sample time [s].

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
    if f.size > 64 and n > 16:
        # a large block on many frequencies (a lifted 56-state plant on a 25 000-point
        # grid: batched n x n solves took 1.2 GB and seconds a call): python-control's
        # (slycot tb05ad: A to Hessenberg form once, then a compiled solve a frequency)
        return freqresp(control.ss(A, B, C, np.array([[d]]), dt), f)
    z = np.exp(2j * np.pi * f * dt)
    out = np.empty(f.size, complex)
    for a in range(0, f.size, 8192):  # chunks bound the n x n systems held at once
        zz = z[a:a + 8192]
        x = np.linalg.solve(zz[:, None, None] * np.eye(n) - A, np.broadcast_to(B, (zz.size, n, 1)))
        out[a:a + 8192] = (C @ x)[:, 0, 0]
    return out + d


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
    blk: SosBlock | RdobBlock, block: dict, f_hz: np.ndarray, fmt: Literal["q15", "q31"]
) -> dict:
    """How far the ``fmt`` coefficients take a block from its filters.json response on
    ``f_hz`` [Hz]: ``max |H_q/H - 1|`` and where, and ``max |H_q - H| / max |H|``."""
    h, hq = doc_response(block, f_hz), blk.response(f_hz, float(block["sample_time_s"]), fmt)
    # a zero block (the parallel structure's P_m_hat) quantised to zero has no error
    rel = np.abs(np.divide(hq, h, out=np.ones(h.shape, complex), where=(h != 0) | (hq != 0)) - 1)
    i = int(np.argmax(rel))
    peak = float(np.max(np.abs(h)))
    return {
        "max_rel_response_error": float(rel[i]),
        "at_hz": float(f_hz[i]),
        "max_error_rel_peak": float(np.max(np.abs(hq - h))) / peak if peak > 0 else 0.0,
    }


def unstable_sections(blk: SosBlock | RdobBlock, fmt: Literal["q15", "q31"]) -> list[dict]:
    """Sections whose poles leave the unit circle in ``fmt`` (or reach it from inside):
    ``[{"section": i, "pole_radius": r, "pole_radius_quantised": r_q}]``."""
    pairs = zip(blk.pole_radii("float"), blk.pole_radii(fmt), strict=True)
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
    fixed-point format: :func:`design.margins.margin_grid` (2000 log and 2000 linear
    points up to Nyquist, 32 around each root), for sample time ``dt`` [s]."""
    roots = []
    for blk in blocks.values():
        for sos_blk in (
            [blk] if isinstance(blk, SosBlock) else [b for b in (blk.q_den, blk.h_den) if b]
        ):
            for fmt in FORMATS:
                for b0, b1, b2, a1, a2 in sos_blk.coefficients(fmt)[1]:
                    roots += [
                        np.roots([b0, b1, b2]) if (b0 or b1) else np.array([]),
                        np.roots([1.0, a1, a2]),
                    ]
    return margin_grid(
        dt, poles=np.concatenate(roots) if roots else None, n_log=2000, n_lin=2000, per_pole=32
    )
