"""Feedback controllers a user brings: a VCM or PZT controller given as second-order
sections, a transfer function or a state space, used in place of the LQG/LTR recipe
(:class:`design.dualstage.LoopController`) and judged, exported and redesigned around
like it.

Conventions (those of MATLAB's ``tf2sos`` / ``dsp.BiquadFilter`` and ``scipy.signal``):
polynomials in powers of ``z^-1``, ``num = [b0, b1, ...]``, ``den = [a0, a1, ...]`` with
``a0 != 0``; a section row ``[b0, b1, b2, a0, a1, a2]``; the controller acts on
``e = -pes`` (the framework's sign), or on the PES itself with ``acts_on = "pes"``, in
which case its output is negated here so that the loop is the one the user ships.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import control
import numpy as np
import scipy.signal as sig

from dualservo.design.lti import gain as static_gain
from dualservo.design.lti import series

__all__ = ["GivenController", "given_controller"]

Form = Literal["sos", "tf", "ss"]


@dataclass(frozen=True)
class GivenController:
    """A discrete SISO feedback controller from ``e`` to ``u``, as the user gave it.

    Attributes
    ----------
    form : {"sos", "tf", "ss"}
        How it was given; the export keeps that realisation.
    coefficients : dict of str to ndarray
        As given, normalised (``a0 = 1`` in every section or denominator) and with the
        sign of ``acts_on`` applied: ``sos`` (rows of six) and ``gain``; ``num``, ``den``;
        or ``A``, ``B``, ``C``, ``D``.
    dt : float
        Sample time [s].
    source : str
        Where it came from ("inline" or a file name), for the report.
    """

    form: Form
    coefficients: dict[str, np.ndarray]
    dt: float
    source: str = "inline"

    def ss(self) -> control.StateSpace:
        """The controller as a discrete state space at :attr:`dt`."""
        c, dt = self.coefficients, self.dt
        if self.form == "ss":
            return control.ss(c["A"], c["B"], c["C"], c["D"], dt)
        if self.form == "tf":
            return _tf_ss(c["num"], c["den"], dt)
        sections = [_tf_ss(row[:3], row[3:], dt) for row in c["sos"]]
        return series(*sections, static_gain(float(c["gain"][0]), dt))

    @property
    def order(self) -> int:
        """Number of states."""
        return int(np.asarray(self.ss().A).shape[0])


def _tf_ss(num: np.ndarray, den: np.ndarray, dt: float) -> control.StateSpace:
    """``num(z^-1) / den(z^-1)`` as a state space (polynomials padded to one length, so
    that they read as descending powers of ``z``)."""
    n = max(num.size, den.size)
    b = np.concatenate([num, np.zeros(n - num.size)])
    a = np.concatenate([den, np.zeros(n - den.size)])
    if n == 1:
        return static_gain(float(b[0] / a[0]), dt)
    A, B, C, D = sig.tf2ss(b, a)
    return control.ss(A, B, C, D, dt)


def _vector(name: str, value) -> np.ndarray:
    v = np.asarray(value, dtype=float)
    if v.ndim != 1 or v.size == 0:
        raise ValueError(f"{name} must be a non-empty list of numbers, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} holds a value that is not finite")
    return v


def _matrix(name: str, value, shape: tuple[int | None, int | None]) -> np.ndarray:
    m = np.atleast_2d(np.asarray(value, dtype=float))
    if m.ndim != 2 or any(want is not None and got != want for got, want in zip(m.shape, shape, strict=True)):
        want = " x ".join("n" if s is None else str(s) for s in shape)
        raise ValueError(f"{name} has shape {m.shape[0]} x {m.shape[1]}, expected {want}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{name} holds a value that is not finite")
    return m


def given_controller(
    *,
    dt: float,
    sos=None,
    gain: float = 1.0,
    num=None,
    den=None,
    A=None,
    B=None,
    C=None,
    D=None,
    acts_on: Literal["e", "pes"] = "e",
    source: str = "inline",
) -> GivenController:
    """A :class:`GivenController` from exactly one of: ``sos`` (with ``gain``),
    ``num`` and ``den``, or ``A``, ``B``, ``C``, ``D``.

    Raises
    ------
    ValueError
        No form or more than one, a shape that does not fit (a section row of other than
        six numbers, a state space that is not SISO or whose sizes disagree), a zero
        leading denominator coefficient, a value that is not finite; the message names
        the key.
    """
    forms = [f for f, given in (("sos", sos is not None), ("tf", num is not None or den is not None),
                                ("ss", any(x is not None for x in (A, B, C, D)))) if given]
    if len(forms) != 1:
        raise ValueError("give exactly one of: sos (with gain), num and den, or A, B, C, D"
                         + (f"; got {' and '.join(forms)}" if forms else ""))
    sign = -1.0 if acts_on == "pes" else 1.0
    form: Form = forms[0]  # type: ignore[assignment]
    if form == "sos":
        rows = _matrix("sos", sos, (None, 6))
        if np.any(rows[:, 3] == 0):
            raise ValueError(f"sos: section {int(np.argmax(rows[:, 3] == 0)) + 1} has a0 = 0")
        rows = rows / rows[:, 3:4]
        if not np.isfinite(gain):
            raise ValueError("gain is not finite")
        coefficients = {"sos": rows, "gain": np.array([sign * float(gain)])}
    elif form == "tf":
        if num is None or den is None:
            raise ValueError("a transfer function needs both num and den")
        b, a = _vector("num", num), _vector("den", den)
        if a[0] == 0:
            raise ValueError("den: the leading coefficient a0 is 0 (polynomials are in powers of z^-1)")
        coefficients = {"num": sign * b / a[0], "den": a / a[0]}
    else:
        if any(x is None for x in (A, B, C, D)):
            raise ValueError("a state space needs all of A, B, C, D")
        a_m = _matrix("A", A, (None, None)) if np.size(A) else np.zeros((0, 0))
        n = a_m.shape[0]
        if a_m.shape != (n, n):
            raise ValueError(f"A has shape {a_m.shape[0]} x {a_m.shape[1]}, expected n x n")
        coefficients = {
            "A": a_m,
            "B": _matrix("B", B, (n, 1)) if n else np.zeros((0, 1)),
            "C": sign * (_matrix("C", C, (1, n)) if n else np.zeros((1, 0))),
            "D": sign * _matrix("D", D, (1, 1)),
        }
    c = GivenController(form, coefficients, float(dt), source)
    s = c.ss()
    if not all(np.all(np.isfinite(np.asarray(m, float))) for m in (s.A, s.B, s.C, s.D)):
        raise ValueError("its state-space realisation is not finite")
    return c
