"""Stability margins of one design over a whole plant set, as one call.

:func:`design.margins.margins` reads one SISO loop at a time, evaluating the exact
response through python-control at every grid point and at every Brent iterate: about
1.6 s per plant case of the seed design (three loops of 14 000 points, some 200 single
point evaluations each), and the plant set's 54 cases recompute the same controllers
54 times and the same plant for each of its three loop gains.

Here the work is shared:

* **distinct plant responses once**: a case's VCM and PZT models differ from another
  case's only by a loop gain when their modes agree, and a loop gain is a scalar on the
  response; each distinct modal plant's exact ZOH response is evaluated from its 2x2
  modal blocks (:class:`ZohResponse`), O(modes) a frequency;
* **controller responses once**, through a pole-residue form checked against
  python-control's (SLICOT) evaluation at the poles and across the band
  (:func:`siso_response`), the RDOB factors of eq. (29)/(34) in closed form;
* **every crossing of every loop of every case refined together**: the sign changes of
  ``log|L|`` (gain crossings) and of ``Im L`` with ``Re L < 0`` (phase crossings) on one
  grid that resolves every plant's and controller's lightly damped poles and the RDOB
  combs, each bracket solved by the ITP method (a safeguarded regula falsi), all
  brackets a step at a time (one vectorised evaluation a step).

The loops are those of the seed's Table 2 and of CONTRACT: ``vcm`` the VCM loop
``C_v P_v``, ``pzt`` the PZT loop ``C_m P_m`` (RDOBs inside the controllers, eq. (29),
(34)) and ``pes`` the loop broken at the PES, eq. (7),
``L = C_v P_v (1 + P_m_hat C_m) + C_m P_m``, whose return difference is the
denominator of the exact sensitivity (8).

The reading of each crossing is that of :func:`design.margins.margins` (gain margin
``-20 log10 |L|`` at a phase crossing, phase margin ``180 + angle L`` wrapped to
``(-180, 180]`` at a gain crossing, a crossing at Nyquist where ``L`` is real and
negative there); ``tests/test_margin_set.py`` holds the two to each other on every
case of the seed design's plant set.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import control
import numpy as np
import scipy.linalg as sla
from threadpoolctl import threadpool_limits

from dualservo.design.dualstage import DualStageDesign, LoopController
from dualservo.design.filters import notch_bank
from dualservo.design.lti import gain
from dualservo.design.margins import Crossing, Margins, margin_grid
from dualservo.design.plants import ModalPlant, Plant, PlantCase, continuous_ss, discretize, split_delay
from dualservo.design.rdob import DisturbanceObserver, equivalent_controller_response

__all__ = [
    "Loop",
    "LOOPS",
    "SisoResponse",
    "siso_response",
    "SeriesResponse",
    "series_response",
    "ZohResponse",
    "DiscreteResponse",
    "zoh_response",
    "ControllerResponses",
    "controller_responses",
    "MarginRequirement",
    "MarginViolation",
    "WorstMargin",
    "CaseMargins",
    "MarginSet",
    "margin_set",
    "PlantSetResponses",
    "plant_set_responses",
]

Loop = Literal["vcm", "pzt", "pes"]
LOOPS: tuple[Loop, ...] = ("vcm", "pzt", "pes")

# Refinement of a crossing: as design.margins (Brent to 1e-10 Hz, 1e-13 relative).
XTOL_HZ = 1e-10
RTOL = 1e-13
MAX_STEPS = 200
# a crossing function (log|L|, or Im L / |L|) this close to 0 is 0 to the responses' accuracy
# (at slopes of 0.01-0.1 a hertz it puts the crossing within 1e-8 Hz)
FTOL = 1e-10
# matrix entries a vectorised Hessenberg solve holds at a time (frequencies x n^2)
CHUNK = 2**20


# --------------------------------------------------------------------------- responses
@dataclass(frozen=True)
class SisoResponse:
    """``H(z) = D + C (zI - A)^-1 B`` of a discrete SISO system, evaluated fast.

    ``method == "pole_residue"``: ``H(z) = D + sum_i r_i / (z - p_i)`` from the
    eigen-decomposition of ``A``, O(n) a frequency; ``"hessenberg"``: a solve a
    frequency on the Hessenberg form ``A = Q H Q'`` (Laub, IEEE TAC 26 (1981) 407, as
    SLICOT's ``TB05AD`` that python-control calls), O(n^2), when the eigenvectors are
    too ill-conditioned for the pole-residue form (a Jordan block: the rigid body's
    double pole at 1, a nominal inverse's poles at 0); ``"static"``: ``D``.

    Attributes
    ----------
    dt : float
        Sample time [s].
    poles : (n,) complex ndarray
        Eigenvalues of ``A``.
    residues : (n,) complex ndarray
        ``r_i`` of the pole-residue form (empty for the other methods).
    H, b, c : (n, n), (n,), (n,) ndarray
        The Hessenberg realisation ``(Q' A Q, Q' B, C Q)``.
    d : float
        ``D``.
    """

    dt: float
    method: Literal["pole_residue", "hessenberg", "static"]
    poles: np.ndarray
    residues: np.ndarray
    H: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: float

    def __call__(self, f_hz: np.ndarray) -> np.ndarray:
        f = np.asarray(f_hz, float)
        z = np.exp(2j * np.pi * f * self.dt)
        if self.method == "static":
            return np.full(f.shape, complex(self.d))
        if self.method == "pole_residue":
            out = np.full(z.shape, complex(self.d))
            for p, r in zip(self.poles, self.residues):  # a pole at a time: temporaries of the grid's size
                out += r / (z - p)
            return out
        return _hessenberg_response(self.H, self.b, self.c, self.d, z.reshape(-1)).reshape(f.shape)


def _hessenberg_response(H: np.ndarray, b: np.ndarray, c: np.ndarray, d: float, z: np.ndarray) -> np.ndarray:
    """``d + c (zI - H)^-1 b`` for an upper Hessenberg ``H`` at every ``z``: Gaussian
    elimination of the subdiagonal with partial pivoting between the two rows involved,
    then back substitution; vectorised over frequencies (stored last, contiguous) in
    chunks."""
    n = H.shape[0]
    if n == 1:
        return d + c[0] * b[0] / (z - H[0, 0])
    if n == 2:  # the adjugate: no pivoting to do
        det = (z - H[0, 0]) * (z - H[1, 1]) - H[0, 1] * H[1, 0]
        x0 = ((z - H[1, 1]) * b[0] + H[0, 1] * b[1]) / det
        x1 = (H[1, 0] * b[0] + (z - H[0, 0]) * b[1]) / det
        return d + c[0] * x0 + c[1] * x1
    out = np.empty(z.shape, complex)
    diag = np.arange(n)
    chunk = max(64, CHUNK // (n * n))  # a chunk's matrices ~16 MB: in cache, not in swap
    for s in range(0, z.size, chunk):
        zz = z[s : s + chunk]
        M = np.broadcast_to(-H[:, :, None], (n, n, zz.size)).astype(complex)
        M[diag, diag, :] += zz
        x = np.broadcast_to(b[:, None].astype(complex), (n, zz.size)).copy()
        for k in range(n - 1):
            swap = np.abs(M[k + 1, k]) > np.abs(M[k, k])
            if np.any(swap):
                top = np.where(swap, M[k + 1, k:], M[k, k:])
                bot = np.where(swap, M[k, k:], M[k + 1, k:])
                xt = np.where(swap, x[k + 1], x[k])
                xb = np.where(swap, x[k], x[k + 1])
            else:
                top, bot, xt, xb = M[k, k:], M[k + 1, k:], x[k], x[k + 1]
            lk = bot[0] / top[0]
            M[k, k:], M[k + 1, k:] = top, bot - lk * top
            x[k], x[k + 1] = xt, xb - lk * xt
        for k in range(n - 1, -1, -1):
            acc = x[k] - np.einsum("jm,jm->m", M[k, k + 1 :], x[k + 1 :]) if k < n - 1 else x[k]
            x[k] = acc / M[k, k]
        out[s : s + chunk] = c @ x + d
    return out


def _check_points(poles: np.ndarray, dt: float) -> np.ndarray:
    """Frequencies [Hz] to check a pole-residue form at: across the band and around
    every pole near the unit circle (where it loses accuracy first)."""
    nyq = 0.5 / dt
    pts = [np.logspace(0, np.log10(nyq), 48)]
    p = poles[(np.abs(poles) > 0.5) & (np.imag(poles) >= 0)]
    if p.size:
        f0 = np.abs(np.angle(p)) / (2 * np.pi * dt)
        bw = np.maximum((1 - np.minimum(np.abs(p), 1.0)) / (2 * np.pi * dt), 1e-3)
        pts.append((f0[:, None] + bw[:, None] * np.array([-3.0, -1.0, 0.5, 2.0])[None, :]).ravel())
    f = np.concatenate(pts)
    return np.unique(f[(f >= 1.0) & (f <= nyq)])


def siso_response(sys: control.StateSpace, *, rtol: float = 1e-7) -> SisoResponse:
    """A fast evaluator of ``sys``'s frequency response (see :class:`SisoResponse`).

    The pole-residue form is used when it agrees with the Hessenberg solve to ``rtol``
    relative at 48 points across the band and four around every pole within 0.5 of the
    unit circle; otherwise the Hessenberg solve.

    Parameters
    ----------
    sys : control.StateSpace
        Discrete SISO system.
    rtol : float
        Agreement the pole-residue form must reach [-]. 1e-7 relative on a loop moves a
        gain margin by 1e-6 dB and a crossing by well under 1e-4 Hz; the seed's
        cheap-control LQG blocks (eigenvector condition ~3e7) reach 3e-9, the MIMO LQG
        of design.feedback 2e-9 to 5e-8 (on a dense grid, not only the check points), a
        Jordan block does not and takes the Hessenberg solve.
    """
    dt = float(sys.dt)
    A, B, C, D = (np.asarray(m, float) for m in (sys.A, sys.B, sys.C, sys.D))
    if D.shape != (1, 1):
        raise ValueError(f"siso_response needs a SISO system, got {D.shape[0]} outputs and {D.shape[1]} inputs")
    d = float(D.item())
    n = sys.nstates
    e = np.zeros(0, complex)
    if n == 0:
        return SisoResponse(dt, "static", e, e, np.zeros((0, 0)), np.zeros(0), np.zeros(0), d)
    A, B, C = A.reshape(n, n), B.reshape(n, 1), C.reshape(1, n)
    # a diagonal similarity first (LAPACK's balancing, without permutation): the MIMO
    # LQG's eigenvector condition drops from ~1e6 to ~30 with it
    A, T = sla.matrix_balance(A, permute=False)
    B, C = B / np.diag(T)[:, None], C * np.diag(T)[None, :]
    Hh, Q = sla.hessenberg(A, calc_q=True)
    lam, V = np.linalg.eig(A)
    hess = SisoResponse(dt, "hessenberg", lam, e, Hh, (Q.T @ B)[:, 0], (C @ Q)[0], d)
    try:
        res = (C @ V)[0] * np.linalg.solve(V, B.astype(complex))[:, 0]
    except np.linalg.LinAlgError:
        return hess
    pr = replace(hess, method="pole_residue", residues=res)
    f = _check_points(lam, dt)
    ref, got = hess(f), pr(f)
    if np.all(np.isfinite(got)) and float(np.max(np.abs(got - ref) / np.maximum(np.abs(ref), 1e-300))) <= rtol:
        return pr
    return hess


@dataclass(frozen=True)
class SeriesResponse:
    """The product of :class:`SisoResponse` blocks (a controller in series form, each
    block evaluated on its own realisation, which keeps each well conditioned), times
    ``closed_form`` where the controller gives its response as a function (a
    :class:`design.feedback.DecoupledController`), whose poles ``closed_form_poles``
    the search grid resolves."""

    blocks: tuple[SisoResponse, ...]
    closed_form: Callable[[np.ndarray], np.ndarray] | None = None
    closed_form_poles: np.ndarray | None = None

    @property
    def poles(self) -> np.ndarray:
        parts = [b.poles for b in self.blocks]
        if self.closed_form_poles is not None:
            parts.append(self.closed_form_poles)
        return np.concatenate(parts) if parts else np.zeros(0, complex)

    def __call__(self, f_hz: np.ndarray) -> np.ndarray:
        out = np.ones(np.shape(f_hz), complex) if self.closed_form is None else self.closed_form(f_hz)
        for b in self.blocks:
            out *= b(f_hz)
        return out


def series_response(*systems: control.StateSpace) -> SeriesResponse:
    """:class:`SeriesResponse` of ``systems`` in series."""
    return SeriesResponse(tuple(siso_response(s) for s in systems))


def _controller_response(design: DualStageDesign, which: Literal["vcm", "pzt"]) -> SeriesResponse:
    """A loop's bare controller as its series blocks when it is a
    :class:`design.dualstage.LoopController` (LQG, desired dynamics, each notch,
    shaping, gain), else as one block."""
    ctl = design.vcm if which == "vcm" else design.pzt
    evaluator = getattr(ctl, "response_evaluator", None)
    if evaluator is not None:  # a controller that gives its response in closed form
        sys = design.bare_controller(which)
        return SeriesResponse((), evaluator(), np.linalg.eigvals(np.asarray(sys.A, float)) if sys.nstates else None)
    if isinstance(ctl, LoopController):
        dt = design.dt
        blocks = [ctl.ltr.controller, ctl.desired, *(notch_bank((n,), dt) for n in ctl.notches)]
        if ctl.shaping is not None:
            blocks.append(ctl.shaping)
        blocks.append(gain(ctl.loop_gain, dt))
        return series_response(*blocks)
    return series_response(design.bare_controller(which))


@dataclass(frozen=True)
class ZohResponse:
    """The exact ZOH response of a :class:`design.plants.ModalPlant` from its modal blocks.

    :func:`design.plants.discretize` forms the same model as one state space; its
    state matrix is block diagonal (one 2x2 block a mode or rigid body, plus the delay
    states), so the response is a sum over the blocks, each inverted in closed form,
    times the whole-sample delay ``z^-d`` and, for a fractional delay, the held input's
    second part ``Gamma_1 z^-1``::

        H(z) = z^-d ( sum_i c_i (zI - Phi_i)^-1 (g0_i + g1_i z^-1) + D z^-f )

    with ``f = 1`` for a fractional delay (the static gain reads the stored input) and
    0 otherwise. The loop gain is included.
    """

    dt: float
    phi: np.ndarray  # (n_blocks, 2, 2)
    g0: np.ndarray  # (n_blocks, 2)
    g1: np.ndarray  # (n_blocks, 2)
    c: np.ndarray  # (n_blocks, 2)
    d: float
    delay_samples: int
    fractional: bool

    def poles(self) -> np.ndarray:
        """The discrete poles of the modal blocks (the delay states' zeros left out)."""
        return np.linalg.eigvals(self.phi).ravel() if self.phi.size else np.zeros(0, complex)

    def __call__(self, f_hz: np.ndarray) -> np.ndarray:
        f = np.asarray(f_hz, float)
        zi = np.exp(-2j * np.pi * f * self.dt)
        z = 1.0 / zi
        out = np.full(f.shape, complex(self.d)) * (zi if self.fractional else 1.0)
        if self.phi.size:
            # every block at once: (n_blocks, n_f); adj(zI - Phi) = [[z - d, b], [c, z - a]]
            a, b, c, d = (self.phi[:, i, j][:, None] for i, j in ((0, 0), (0, 1), (1, 0), (1, 1)))
            u0 = self.g0[:, 0, None] + self.g1[:, 0, None] * zi
            u1 = self.g0[:, 1, None] + self.g1[:, 1, None] * zi
            det = (z - a) * (z - d) - b * c
            x0 = ((z - d) * u0 + b * u1) / det
            x1 = (c * u0 + (z - a) * u1) / det
            out += np.sum(self.c[:, 0, None] * x0 + self.c[:, 1, None] * x1, axis=0)
        if self.delay_samples:
            out *= np.exp(-2j * np.pi * f * self.dt * self.delay_samples)
        return out


def _expm(M: np.ndarray) -> np.ndarray:
    """``exp(M)`` of a stack ``(k, n, n)`` of small matrices: scaling to norm <= 1/2,
    Taylor to order 18 (truncation below 1e-22 relative), squaring back. scipy's
    ``expm`` costs milliseconds a 3x3 matrix, too much for a call per plant case."""
    norm = np.max(np.sum(np.abs(M), axis=-2), axis=-1)
    s = np.maximum(0, np.ceil(np.log2(np.maximum(norm, 1e-300) / 0.5))).astype(int)
    X = M / (2.0**s)[:, None, None]
    eye = np.broadcast_to(np.eye(M.shape[-1]), M.shape)
    E, term = eye.copy(), eye.copy()
    for j in range(1, 19):
        term = term @ X / j
        E = E + term
    for i in range(int(s.max()) if s.size else 0):
        sq = s > i
        E[sq] = E[sq] @ E[sq]
    return E


def _zoh_blocks(A: np.ndarray, B: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """``(e^{A_i t}, int_0^t e^{A_i s} ds B_i)`` of a stack of 2x2 blocks ``A`` ``(k, 2, 2)``
    with inputs ``B`` ``(k, 2)`` (Van Loan's augmented exponential, as
    :func:`design.plants.discretize`; ``B`` scaled to unit norm for it, then back)."""
    k = A.shape[0]
    scale = np.maximum(np.linalg.norm(B, axis=1), 1e-300)
    M = np.zeros((k, 3, 3))
    M[:, :2, :2] = A * t
    M[:, :2, 2] = B / scale[:, None] * t
    E = _expm(M)
    return E[:, :2, :2], E[:, :2, 2] * scale[:, None]


@dataclass(frozen=True)
class DiscreteResponse:
    """The response of the model :func:`design.plants.discretize` forms, for a plant
    without the modal blocks :class:`ZohResponse` needs (a :class:`design.plants.StatePlant`)
    or whose input is multirate (lifted to the PES rate): one :class:`SisoResponse`."""

    response: SisoResponse

    def poles(self) -> np.ndarray:
        """The discrete model's poles."""
        return self.response.poles

    def __call__(self, f_hz: np.ndarray) -> np.ndarray:
        return self.response(f_hz)


PlantResponse = ZohResponse | DiscreteResponse


# Memos of what a design's optimisation asks again at every point: the plant set's
# models and their responses on a fixed grid (the variance grid, the harmonics), the RDOB
# terms there. Keyed by value (plants) or by identity and grid (evaluators, RDOBs: the
# object is held in the entry, so its id is not reused while cached); bounded.
_MEMO_SIZE = 512
_zoh_memo: dict[tuple[Plant, float], PlantResponse] = {}
_unit_memo: dict[Plant, Plant] = {}
_grid_memo: dict[tuple, tuple[object, np.ndarray, object]] = {}


def _bounded(memo: dict) -> dict:
    if len(memo) >= _MEMO_SIZE:
        memo.clear()
    return memo


def _on_grid(obj: object, tag: str, f: np.ndarray, compute: Callable[[], object]) -> object:
    """``compute()``, the response of the fixed ``obj`` on the grid ``f``, memoised."""
    key = (id(obj), tag, f.size, hash(f.tobytes()))
    hit = _grid_memo.get(key)
    if hit is not None and hit[0] is obj and np.array_equal(hit[1], f):
        return hit[2]
    value = compute()
    for a in value if isinstance(value, tuple) else (value,):
        if isinstance(a, np.ndarray):
            a.setflags(write=False)  # shared by every later call
    _bounded(_grid_memo)[key] = (obj, f.copy(), value)
    return value


def zoh_response(plant: Plant, dt: float) -> PlantResponse:
    """The :class:`ZohResponse` of ``plant`` at sample time ``dt`` [s] (the model of
    :func:`design.plants.discretize`, delay split the same way); a
    :class:`DiscreteResponse` of that model for a state-space plant or a multirate input.
    Memoised by value (plants are frozen); an unhashable plant is formed every call."""
    try:
        key = (plant, float(dt))
        hit = _zoh_memo.get(key)
    except TypeError:  # a multirate filter without a hash
        return _zoh_response(plant, dt)
    if hit is None:
        hit = _bounded(_zoh_memo)[key] = _zoh_response(plant, dt)
    return hit


def _zoh_response(plant: Plant, dt: float) -> PlantResponse:
    if not isinstance(plant, ModalPlant) or plant.multirate is not None:
        return DiscreteResponse(siso_response(discretize(plant, dt)))
    A, B, C, D = continuous_ss(plant)
    n = A.shape[0]
    d, theta = split_delay(plant.input_delay_s, dt)
    blocks = n // 2
    Ab = np.array([A[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] for i in range(blocks)]).reshape(blocks, 2, 2)
    Bb = B[:, 0].reshape(blocks, 2)
    c = C[0].reshape(blocks, 2)
    g1 = np.zeros((blocks, 2))
    if theta == 0.0:
        phi, g0 = _zoh_blocks(Ab, Bb, dt)
    else:
        phi, _ = _zoh_blocks(Ab, Bb, dt)
        phi_a, g0 = _zoh_blocks(Ab, Bb, dt - theta)
        _, g_t = _zoh_blocks(Ab, Bb, theta)
        g1 = np.einsum("kij,kj->ki", phi_a, g_t)
    return ZohResponse(float(dt), phi, g0, g1, c, float(D.item()), d, theta != 0.0)


@dataclass(frozen=True)
class ControllerResponses:
    """A design's controller-side responses, evaluators built once: ``C_v`` (or
    ``C_v,eq`` of eq. (29)), ``C_m`` (or ``C_m,eq`` of eq. (34)) and ``P_m_hat``."""

    dt: float
    cv0: SeriesResponse
    cm0: SeriesResponse | None
    pm_hat: SisoResponse | None
    vcm_dob: DisturbanceObserver | None
    pzt_dob: DisturbanceObserver | None
    vcm_dob_inverse: SisoResponse | None
    pzt_dob_inverse: SisoResponse | None

    @property
    def dual_stage(self) -> bool:
        return self.cm0 is not None

    def _eq(self, c0: np.ndarray, dob: DisturbanceObserver | None, inverse: SisoResponse | None,
            f: np.ndarray) -> np.ndarray:
        if dob is None or inverse is None:
            return c0
        terms: tuple[np.ndarray, np.ndarray] = _on_grid(  # type: ignore[assignment]
            dob, "q, inverse", f, lambda: (dob.q_filter.response(f, self.dt), inverse(f)))
        q, inv = terms
        zm = np.exp(-2j * np.pi * f * self.dt * dob.rel_degree)
        return equivalent_controller_response(c0, q, inv, zm)

    def vcm(self, f_hz: np.ndarray) -> np.ndarray:
        """``C_v`` (``C_v,eq`` with the VCM RDOB) on ``f_hz`` [Hz]."""
        f = np.asarray(f_hz, float)
        return self._eq(self.cv0(f), self.vcm_dob, self.vcm_dob_inverse, f)

    def pzt(self, f_hz: np.ndarray) -> np.ndarray:
        """``C_m`` (``C_m,eq`` with the PZT RDOB) on ``f_hz`` [Hz]."""
        if self.cm0 is None:
            raise ValueError("a single-stage design has no PZT controller")
        f = np.asarray(f_hz, float)
        return self._eq(self.cm0(f), self.pzt_dob, self.pzt_dob_inverse, f)

    def __call__(self, f_hz: np.ndarray) -> dict[str, np.ndarray]:
        """``{"cv", "cm", "pm_hat"}`` on ``f_hz`` [Hz] (the last two for dual stage),
        as :meth:`design.dualstage.DualStageDesign.responses`."""
        out = {"cv": self.vcm(f_hz)}
        if self.cm0 is not None and self.pm_hat is not None:
            out["cm"] = self.pzt(f_hz)
            out["pm_hat"] = self.pm_hat(np.asarray(f_hz, float))
        return out


def controller_responses(design: DualStageDesign) -> ControllerResponses:
    """The :class:`ControllerResponses` of ``design``."""
    dual = design.dual_stage
    vd, pd = design.vcm_dob, design.pzt_dob
    return ControllerResponses(
        design.dt,
        _controller_response(design, "vcm"),
        _controller_response(design, "pzt") if dual else None,
        siso_response(design.pm_hat) if dual and design.pm_hat is not None else None,
        vd, pd if dual else None,
        None if vd is None else siso_response(vd.inverse),
        None if (pd is None or not dual) else siso_response(pd.inverse),
    )


# --------------------------------------------------------------------------- results
@dataclass(frozen=True)
class MarginRequirement:
    """``|GM| >= gain_margin_db`` at every phase crossing and ``|PM| >= phase_margin_deg``
    at every gain crossing, of every loop in ``loops`` [dB, deg]."""

    gain_margin_db: float = 4.0
    phase_margin_deg: float = 30.0
    loops: tuple[Loop, ...] = LOOPS


@dataclass(frozen=True)
class MarginViolation:
    """A crossing that breaks a :class:`MarginRequirement`: where and by how much.

    ``kind`` is ``"gain"`` (a phase crossing whose ``|GM|`` [dB] is short) or
    ``"phase"`` (a gain crossing whose ``|PM|`` [deg] is short); ``required`` the
    magnitude asked for."""

    case: str
    loop: Loop
    kind: Literal["gain", "phase"]
    freq_hz: float
    margin: float
    required: float

    def __str__(self) -> str:
        unit = "dB" if self.kind == "gain" else "deg"
        return (f"{self.case}: {self.loop} loop {self.kind} margin {self.margin:+.2f} {unit} at "
                f"{self.freq_hz:.1f} Hz (|.| >= {self.required:g} {unit} asked)")


@dataclass(frozen=True)
class WorstMargin:
    """The least ``|GM|`` and the least ``|PM|`` of one loop over a plant set, each with
    the crossing's frequency and the case where it occurs (CONTRACT's ``W``)."""

    gain_margin_db: float
    gain_margin_hz: float
    gain_margin_case: str
    phase_margin_deg: float
    phase_margin_hz: float
    phase_margin_case: str

    def as_dict(self) -> dict[str, float | str]:
        return {"gain_margin_db": self.gain_margin_db, "gain_margin_hz": self.gain_margin_hz,
                "phase_margin_deg": self.phase_margin_deg, "phase_margin_hz": self.phase_margin_hz,
                "gain_margin_case": self.gain_margin_case, "phase_margin_case": self.phase_margin_case}


@dataclass(frozen=True)
class CaseMargins:
    """Every crossing of each loop of one case (``loops`` by name, as :class:`Margins`)."""

    label: str
    loops: dict[str, Margins]


@dataclass(frozen=True)
class MarginSet:
    """The margins of one design over a plant set.

    Attributes
    ----------
    cases : tuple of CaseMargins
        Every case's loops, in the set's order.
    grid_points : int
        Points of the common crossover-search grid.
    distinct_plants : int
        Distinct plant responses evaluated (cases that differ by a loop gain share one).
    refinement_steps : int
        ITP steps until every crossing met its tolerance.
    """

    cases: tuple[CaseMargins, ...]
    grid_points: int
    distinct_plants: int
    refinement_steps: int

    @property
    def loops(self) -> tuple[Loop, ...]:
        return tuple(x for x in LOOPS if self.cases and x in self.cases[0].loops)

    def case(self, label: str) -> CaseMargins:
        return next(c for c in self.cases if c.label == label)

    def worst(self, loop: Loop) -> WorstMargin:
        """The least ``|GM|`` and ``|PM|`` of ``loop`` over every crossing of every case
        (NaN and an empty case label where the loop has no crossing of that kind)."""
        gm = [(abs(x.margin), x, c.label) for c in self.cases for x in c.loops[loop].phase_crossings]
        pm = [(abs(x.margin), x, c.label) for c in self.cases for x in c.loops[loop].gain_crossings]
        g = min(gm, key=lambda t: t[0]) if gm else None
        p = min(pm, key=lambda t: t[0]) if pm else None
        nan = float("nan")
        return WorstMargin(g[1].margin if g else nan, g[1].freq_hz if g else nan, g[2] if g else "",
                           p[1].margin if p else nan, p[1].freq_hz if p else nan, p[2] if p else "")

    def worst_margins(self) -> dict[str, dict]:
        """result.json ``worst_margins``: ``{loop: W}`` for every loop evaluated."""
        return {loop: self.worst(loop).as_dict() for loop in self.loops}

    def violations(self, requirement: MarginRequirement) -> tuple[MarginViolation, ...]:
        """Every crossing of the required loops that breaks ``requirement``."""
        out = []
        for c in self.cases:
            for loop in requirement.loops:
                m = c.loops.get(loop)
                if m is None:
                    continue
                for x in m.phase_crossings:
                    if abs(x.margin) < requirement.gain_margin_db:
                        out.append(MarginViolation(c.label, loop, "gain", x.freq_hz, x.margin,
                                                   requirement.gain_margin_db))
                for x in m.gain_crossings:
                    if abs(x.margin) < requirement.phase_margin_deg:
                        out.append(MarginViolation(c.label, loop, "phase", x.freq_hz, x.margin,
                                                   requirement.phase_margin_deg))
        return tuple(out)

    def shortfall(self, requirement: MarginRequirement) -> dict[str, float]:
        """The least ``|GM| - required`` [dB] and ``|PM| - required`` [deg] over the
        required loops and every case (negative: the requirement is broken), for an
        optimiser's constraints."""
        g, p = np.inf, np.inf
        for c in self.cases:
            for loop in requirement.loops:
                m = c.loops.get(loop)
                if m is None:
                    continue
                g = min([g, *(abs(x.margin) - requirement.gain_margin_db for x in m.phase_crossings)])
                p = min([p, *(abs(x.margin) - requirement.phase_margin_deg for x in m.gain_crossings)])
        return {"gain_margin_db": float(g), "phase_margin_deg": float(p)}


# --------------------------------------------------------------------------- the call
def _distinct(plants: Sequence[Plant]) -> tuple[list[Plant], np.ndarray, np.ndarray]:
    """The distinct plants at loop gain 1, each case's index into them and its loop gain."""
    keys: dict[Plant, int] = {}
    index, gains = [], []
    for p in plants:
        k = _unit_gain(p)
        index.append(keys.setdefault(k, len(keys)))
        gains.append(p.loop_gain)
    return list(keys), np.array(index, int), np.array(gains, float)


def _unit_gain(p: Plant) -> Plant:
    """``p`` at loop gain 1 (memoised: forming a plant checks its realisation)."""
    try:
        hit = _unit_memo.get(p)
    except TypeError:
        return replace(p, loop_gain=1.0)
    if hit is None:
        hit = _bounded(_unit_memo)[p] = replace(p, loop_gain=1.0)
    return hit


class _BaseLoops:
    """The loops of the plant set at loop gain 1: a case's loop is a *base loop* times a
    scalar, its loop gain.

    A base loop is one of ``("vcm", v)``: ``C_v P_v``, ``("pzt", m)``: ``C_m P_m`` and
    ``("pes", v, m, rho)``: ``C_v P_v (1 + P_m_hat C_m) + rho C_m P_m`` for the distinct
    VCM plant ``v``, PZT plant ``m`` (at loop gain 1) and the ratio ``rho`` of the
    case's PZT to VCM loop gains; the case's scalar is its VCM loop gain (``"vcm"``,
    ``"pes"``) or its PZT loop gain (``"pzt"``).
    """

    def __init__(self, ctrl: ControllerResponses, vcm: list[PlantResponse], pzt: list[PlantResponse],
                 keys: list[tuple[int, int, int, float]]):
        self.ctrl, self.vcm, self.pzt = ctrl, vcm, pzt
        k = np.array(keys, float).reshape(-1, 4)
        self.code, self.v, self.m, self.rho = k[:, 0].astype(int), k[:, 1].astype(int), k[:, 2].astype(int), k[:, 3]

    @staticmethod
    def _plants(models: list[PlantResponse], which: np.ndarray, f: np.ndarray) -> np.ndarray:
        out = np.zeros(f.shape, complex)
        for j, model in enumerate(models):
            sel = which == j
            if np.any(sel):
                out[sel] = model(f[sel])
        return out

    def at(self, base: np.ndarray, f: np.ndarray) -> np.ndarray:
        """Base loop ``base[i]`` at ``f[i]`` [Hz]."""
        r = self.ctrl(f)
        code = self.code[base]
        lv = r["cv"] * self._plants(self.vcm, np.where(code != 1, self.v[base], -1), f)
        if not self.ctrl.dual_stage:
            return lv
        lm = r["cm"] * self._plants(self.pzt, np.where(code != 0, self.m[base], -1), f)
        pes = lv * (1 + r["pm_hat"] * r["cm"]) + self.rho[base] * lm
        return np.choose(code, [lv, lm, pes])

    def on_grid(self, f: np.ndarray) -> np.ndarray:
        """``(n_base, n_f)``: every base loop on ``f``, each plant and controller response once."""
        r = self.ctrl(f)
        pv = [m(f) for m in self.vcm]
        pm = [m(f) for m in self.pzt]
        out = np.empty((self.code.size, f.size), complex)
        for i, (code, v, m, rho) in enumerate(zip(self.code, self.v, self.m, self.rho)):
            if code == 0:
                out[i] = r["cv"] * pv[v]
            elif code == 1:
                out[i] = r["cm"] * pm[m]
            else:
                out[i] = r["cv"] * pv[v] * (1 + r["pm_hat"] * r["cm"]) + rho * r["cm"] * pm[m]
        return out


def _itp(fun, a: np.ndarray, b: np.ndarray, fa: np.ndarray, fb: np.ndarray) -> tuple[np.ndarray, int]:
    """Roots of ``fun`` in every bracket ``[a_i, b_i]`` (``a < b``, ``fa``, ``fb`` of
    opposite signs), all brackets a step at a time, by the ITP method (interpolate,
    truncate, project: Oliveira and Takahashi, ACM TOMS 47 (2020) 5): regula falsi
    steps kept within the bisection's worst case, so that no bracket takes more than
    ``log2(width / tol) + 1`` steps, and superlinear where the function is smooth.
    Tolerance ``XTOL_HZ + RTOL |x|`` on the bracket, as Brent's in design.margins, or
    a function value within ``FTOL`` of 0 (below which its sign is rounding).

    ``fun(idx, x)`` evaluates the function of brackets ``idx`` at ``x``."""
    a, b = a.copy(), b.copy()
    # orient every bracket so that f(a) < 0 < f(b)
    flip = fa > 0
    ya, yb = np.where(flip, -fa, fa), np.where(flip, -fb, fb)
    sgn = np.where(flip, -1.0, 1.0)
    eps = 0.5 * (XTOL_HZ + RTOL * np.abs(b))
    n_max = np.ceil(np.log2(np.maximum((b - a) / (2 * eps), 1.0))).astype(int) + 1
    k1 = 0.2 / np.maximum(b - a, 1e-300)
    root = np.where(ya == 0, a, np.where(yb == 0, b, 0.5 * (a + b)))
    active = np.nonzero((ya != 0) & (yb != 0) & (b - a > 2 * eps))[0]
    j = 0
    while active.size and j < MAX_STEPS:
        ai, bi, yai, ybi = a[active], b[active], ya[active], yb[active]
        w = bi - ai
        x_half = 0.5 * (ai + bi)
        r = eps[active] * 2.0 ** (n_max[active] - j) - 0.5 * w
        delta = k1[active] * w * w
        x_f = (ybi * ai - yai * bi) / (ybi - yai)
        sigma = np.sign(x_half - x_f)
        x_t = np.where(delta <= np.abs(x_half - x_f), x_f + sigma * delta, x_half)
        x = np.where(np.abs(x_t - x_half) <= r, x_t, x_half - sigma * r)
        x = np.clip(x, ai, bi)
        y = sgn[active] * fun(active, x)
        up = y > 0
        lo = y < 0
        b[active] = np.where(up, x, bi)
        yb[active] = np.where(up, y, ybi)
        a[active] = np.where(lo, x, ai)
        ya[active] = np.where(lo, y, yai)
        exact = np.abs(y) <= FTOL
        root[active] = np.where(exact, x, 0.5 * (a[active] + b[active]))
        j += 1
        active = active[~exact & (b[active] - a[active] > 2 * eps[active])]
    return root, j


def margin_set(
    design: DualStageDesign,
    cases: Sequence[PlantCase],
    dt: float,
    *,
    loops: Sequence[Loop] = LOOPS,
    grid_hz: np.ndarray | None = None,
    f_min_hz: float = 1.0,
) -> MarginSet:
    """Every crossing of every loop of ``design`` on every case of ``cases``.

    Parameters
    ----------
    design : DualStageDesign
        The design (RDOBs included in the controllers, as Table 2 measures the loops).
    cases : sequence of PlantCase
        The plant set (full-order modal models; a single-stage design ignores ``pzt``).
    dt : float
        PES sample time [s] (the design's).
    loops : sequence of {"vcm", "pzt", "pes"}
        The loops to read; single stage: ``"pzt"`` is left out and ``"pes"`` is the VCM loop.
    grid_hz : ndarray, optional
        The crossover-search grid [Hz]; default :func:`design.margins.margin_grid` with
        the poles of every distinct plant and of the controllers, plus the RDOB combs.
    f_min_hz : float
        Lowest frequency searched [Hz].

    Returns
    -------
    MarginSet
        Every case's crossings, with the worst per loop and the requirement checks.

    Notes
    -----
    Runs with one BLAS thread: its matrices are 2x2 to 20x20, on which threads only
    cost (0.37 s against 0.9 s wall for the seed's 54 cases, measured under load).
    """
    with threadpool_limits(1):
        return _margin_set(design, cases, dt, loops=loops, grid_hz=grid_hz, f_min_hz=f_min_hz)


def _margin_set(design: DualStageDesign, cases: Sequence[PlantCase], dt: float, *, loops: Sequence[Loop],
                grid_hz: np.ndarray | None, f_min_hz: float) -> MarginSet:
    if abs(design.dt - dt) > 1e-15 * dt:
        raise ValueError(f"the design's sample time {design.dt} is not the plant set's {dt}")
    if not cases:
        raise ValueError("margin_set needs at least one plant case")
    dual = design.dual_stage
    wanted = [x for x in loops if dual or x != "pzt"]
    if not wanted:
        raise ValueError(f"no loop to read among {list(loops)} for a single-stage design")
    ctrl = controller_responses(design)
    n = len(cases)
    vd, vi, vg = _distinct([c.vcm for c in cases])
    vcm = [zoh_response(p, dt) for p in vd]
    pzt: list[PlantResponse] = []
    pi, pg = np.zeros(n, int), np.ones(n)
    if dual:
        if any(c.pzt is None for c in cases):
            raise ValueError("a dual-stage design's plant set needs a PZT model in every case")
        pd, pi, pg = _distinct([c.pzt for c in cases if c.pzt is not None])
        pzt = [zoh_response(p, dt) for p in pd]

    # each wanted loop of each case: (base loop, scalar); single stage: "pes" is "vcm"
    keys: dict[tuple[int, int, int, float], int] = {}
    base_of: dict[str, np.ndarray] = {}
    scalar_of: dict[str, np.ndarray] = {}
    for name in wanted:
        code = 0 if (name == "vcm" or not dual) else (1 if name == "pzt" else 2)
        bases, scalars = np.empty(n, int), np.empty(n)
        for k in range(n):
            key = ((0, int(vi[k]), -1, 1.0) if code == 0 else (1, -1, int(pi[k]), 1.0) if code == 1
                   else (2, int(vi[k]), int(pi[k]), float(pg[k] / vg[k])))
            bases[k] = keys.setdefault(key, len(keys))
            scalars[k] = vg[k] if code != 1 else pg[k]
        base_of[name], scalar_of[name] = bases, scalars
    ev = _BaseLoops(ctrl, vcm, pzt, list(keys))

    if grid_hz is None:
        poles = [m.poles() for m in vcm + pzt] + [ctrl.cv0.poles]
        if ctrl.cm0 is not None:
            poles.append(ctrl.cm0.poles)
        parts = [margin_grid(dt, poles=np.concatenate(poles), f_min_hz=f_min_hz)]
        for dob in (design.vcm_dob, design.pzt_dob if dual else None):
            if dob is not None:
                parts.append(dob.grid_hz(dt))
        grid_hz = np.unique(np.concatenate(parts))
    f = np.asarray(grid_hz, float)
    f = f[f >= f_min_hz]
    nyq = 0.5 / dt
    H = ev.on_grid(f)  # (n_base, n_f)

    # Brackets (base loop, log of the scalar, grid index): a phase crossing of g L is one
    # of L (g > 0), so once a base loop (log g = 0 there); a gain crossing of g L is
    # |L| = 1/g, once a distinct (base loop, g).
    pairs = sorted({(int(b), float(g)) for name in wanted for b, g in zip(base_of[name], scalar_of[name])})
    logm = np.log(np.abs(H))
    gb, gg, gi = [], [], []
    for base, scalar in pairs:
        s_ = np.sign(logm[base] + np.log(scalar))
        (i,) = np.nonzero(s_[:-1] * s_[1:] < 0)
        gb.append(np.full(i.size, base))
        gg.append(np.full(i.size, np.log(scalar)))
        gi.append(i)
    s_ = np.sign(H.imag)
    pb, pidx = np.nonzero((s_[:, :-1] * s_[:, 1:] < 0) & ~((H.real[:, :-1] >= 0) & (H.real[:, 1:] >= 0)))
    B_ = np.concatenate([*gb, pb]).astype(int)
    LG = np.concatenate([*gg, np.zeros(pb.size)])
    I_ = np.concatenate([*gi, pidx]).astype(int)
    K_ = np.concatenate([np.zeros(B_.size - pb.size, int), np.ones(pb.size, int)])  # 0 gain, 1 phase

    def value(kind: np.ndarray, log_g: np.ndarray, v: np.ndarray) -> np.ndarray:
        # log|g L| (gain crossings), Im L / |L| = sin(angle L) (phase crossings): both O(1)
        return np.where(kind == 0, np.log(np.abs(v)) + log_g, v.imag / np.abs(v))

    def fun(idx: np.ndarray, x: np.ndarray) -> np.ndarray:
        return value(K_[idx], LG[idx], ev.at(B_[idx], x))

    root, steps = _itp(fun, f[I_], f[I_ + 1], value(K_, LG, H[B_, I_]), value(K_, LG, H[B_, I_ + 1]))
    v = ev.at(B_, root) if root.size else np.zeros(0, complex)
    pm_deg = (np.degrees(np.angle(v)) % 360.0) - 180.0
    lm_root = np.log10(np.abs(v))
    # at Nyquist a real rational loop is real: a phase crossing where it is negative there
    vn = ev.at(np.arange(len(keys)), np.full(len(keys), nyq))
    nyq_crossing = (f[-1] >= nyq * (1 - 1e-12)) & (vn.real < 0) & (np.abs(vn.imag) <= 1e-9 * np.abs(vn))
    nyq_crossing &= ~np.isin(np.arange(len(keys)), B_[(K_ == 1) & (np.abs(root - nyq) <= 1e-9 * nyq)])

    by_base: dict[int, list[int]] = {}
    for j in np.argsort(root, kind="stable"):
        by_base.setdefault(int(B_[j]), []).append(int(j))
    out = []
    for k, case in enumerate(cases):
        per: dict[str, Margins] = {}
        for name in wanted:
            base, g = int(base_of[name][k]), float(scalar_of[name][k])
            lg = np.log(g)
            js = by_base.get(base, [])
            gx = [Crossing(float(root[j]), float(pm_deg[j])) for j in js if K_[j] == 0 and LG[j] == lg]
            px = [Crossing(float(root[j]), float(-20 * (lm_root[j] + np.log10(g)))) for j in js
                  if K_[j] == 1 and v[j].real < 0]
            if nyq_crossing[base]:
                px.append(Crossing(float(nyq), float(-20 * np.log10(g * abs(vn[base])))))
            per[name] = _margins(gx, px)
        out.append(CaseMargins(case.label, per))
    return MarginSet(tuple(out), int(f.size), len(vcm) + len(pzt), steps)


def _margins(gain_x: list[Crossing], phase_x: list[Crossing]) -> Margins:
    """:class:`Margins` of the crossings, the least ``|margin|`` of each kind reported."""
    nan = float("nan")
    g = min(phase_x, key=lambda c: abs(c.margin)) if phase_x else None
    p = min(gain_x, key=lambda c: abs(c.margin)) if gain_x else None
    return Margins(g.margin if g else nan, g.freq_hz if g else nan, p.margin if p else nan,
                   p.freq_hz if p else nan, tuple(phase_x), tuple(gain_x))


@dataclass(frozen=True)
class PlantSetResponses:
    """A design's closed loops over a plant set on a grid, each response evaluated once.

    Attributes
    ----------
    f_hz : (n_f,) ndarray
        The grid [Hz].
    sensitivity : (n_cases, n_f) complex ndarray
        ``S = 1 / (1 + L_pes)``, eq. (8) with the RDOBs (the PES per unit output disturbance).
    pzt_displacement : (n_cases, n_f) complex ndarray
        ``T_ym = -P_m C_m S``, the PZT displacement per unit output disturbance (zeros
        for single stage).
    vcm_plant : (n_cases, n_f) complex ndarray
        ``P_v`` of each case (the force disturbance enters through it).
    """

    f_hz: np.ndarray
    sensitivity: np.ndarray
    pzt_displacement: np.ndarray
    vcm_plant: np.ndarray


def plant_set_responses(design: DualStageDesign, cases: Sequence[PlantCase], dt: float,
                        f_hz: np.ndarray) -> PlantSetResponses:
    """The sensitivity and the PZT's share of every case of ``cases`` on ``f_hz`` [Hz]:
    the controllers once, each distinct plant once, loop gains as scalars (as
    :func:`margin_set`)."""
    with threadpool_limits(1):
        f = np.asarray(f_hz, float)
        ctrl = controller_responses(design)
        r = ctrl(f)
        vd, vi, vg = _distinct([c.vcm for c in cases])
        pv = np.array([_plant_on_grid(p, dt, f) for p in vd])[vi] * vg[:, None]
        if not design.dual_stage:
            s = 1 / (1 + r["cv"][None] * pv)
            return PlantSetResponses(f, s, np.zeros_like(s), pv)
        if any(c.pzt is None for c in cases):
            raise ValueError("a dual-stage design's plant set needs a PZT model in every case")
        pd, pi, pg = _distinct([c.pzt for c in cases if c.pzt is not None])
        pm = np.array([_plant_on_grid(p, dt, f) for p in pd])[pi] * pg[:, None]
        lm = r["cm"][None] * pm
        s = 1 / (1 + r["cv"][None] * pv * (1 + r["pm_hat"] * r["cm"])[None] + lm)
        return PlantSetResponses(f, s, -lm * s, pv)


def _plant_on_grid(plant: Plant, dt: float, f: np.ndarray) -> np.ndarray:
    """``plant``'s ZOH response on ``f``, memoised for a grid asked again."""
    model = zoh_response(plant, dt)
    return _on_grid(model, "plant", f, lambda: model(f))  # type: ignore[return-value]
