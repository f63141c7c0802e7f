"""Convex, frequency-sampled redesign of the RDOB Q filters (cvxpy, Clarabel).

The periodic structure of eq. (36) is kept and its numerator made the decision:

    Q = (1 - a^N) h z^-(N-m) / (1 - a^N q z^-N),

with ``q`` the baseline's pole shaping (fixed) and ``h`` a zero-phase FIR,
``h(w) = c_0 + 2 sum_k c_k cos(k w)`` ("numerators over a fixed pole basis"). Then
``1 - z^-m Q = 1 - g(w) h(w)`` with ``g = (1 - a^N) e^{-jNw} / (1 - a^N q e^{-jNw})``
is affine in ``c``, so is the sensitivity under approximation (31),
``S ~ S_0 (1 - g h)``, and every specification below is a second-order cone:

* objective: expected PES variance ``sum_i w_i |S_i|^2 Phi_i`` over the NRRO
  spectra plus ``sum_k p_k |S(f_k)|^2`` at the RRO harmonics; or the deepest
  attenuation at the harmonics;
* ``waterbed_amplification_db``: ``|S/S_base| <= limit`` midway between harmonics;
* ``peak_sensitivity_db``: ``|S| <= limit`` on the grid;
* ``mismatch_bound``: ``|Q M_p S_0,p| <= gamma`` on every plant ``p`` of the set, the
  term eq. (30) adds to (31) (small gain: the approximation holds and the loop stays
  stable); linear in ``|h|`` because ``h`` is real;
* PZT stroke: predicted 3 sigma of the PZT displacement and its RRO-driven peak,
  with the transfer ``T_ym ~ -P_m (C_m + Q/K_m) S_0`` (PZT loop) or
  ``-P_m C_m S_0 (1 - g h)`` (VCM loop), affine in ``c``;
* ``pzt_low_band_share``: ``|T_ym| <= beta |1 - S_base|`` below the band edge.

Every solve's status is checked; an infeasible problem names the constraints
involved (found by dropping groups), an inaccurate one is an error.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar, Literal

import cvxpy as cp
import numpy as np

from dualservo.design.errors import InfeasibleError, SolverError

__all__ = ["QLimits", "RdobDesignProblem", "RobustPlants", "StrokeTransfer", "ConvexResult", "solve_rdob_q",
           "cosine_basis", "cosine_fit", "fir_from_coefficients", "evaluate", "evaluate_h"]


@dataclass(frozen=True)
class QLimits:
    """Upper limits of a Q-filter problem, each named as CONTRACT names the constraint
    with its unit in the name (None: not imposed), and the back-off with which they are
    solved.

    The ``mismatch_bound`` of (30) is not here: it is part of the problem itself
    (:attr:`RdobDesignProblem.h_bound`, assembled with its ``gamma``).

    Attributes
    ----------
    waterbed_amplification_db : float or None
        ``max 20 log10 |S / S_base|`` midway between harmonics [dB].
    peak_sensitivity_db : float or None
        ``max 20 log10 |S|`` on the grid, nominal and robust plants [dB].
    pzt_stroke_3sigma_pct, pzt_stroke_peak_pct : float or None
        Predicted PZT displacement: 3 sigma, and RRO peak plus 3 sigma [%TP].
    pzt_low_band_share : float or None
        ``max |T_ym| / |1 - S_base|`` below the problem's ``low_band_hz`` [-].
    back_off_db, back_off_rel : float
        Each limit is solved this far inside its value: dB limits by ``back_off_db``
        [dB], the others by the fraction ``back_off_rel`` [-] (see :meth:`solved`).
    waterbed_budget : (int, int)
        ``(k, n)``: the problem may use ``k / n`` of the (backed-off) waterbed limit, the
        share a block-coordinate pass gives loop ``k`` of ``n``.
    """

    waterbed_amplification_db: float | None = None
    peak_sensitivity_db: float | None = None
    pzt_stroke_3sigma_pct: float | None = None
    pzt_stroke_peak_pct: float | None = None
    pzt_low_band_share: float | None = None
    back_off_db: float = 0.0
    back_off_rel: float = 0.0
    waterbed_budget: tuple[int, int] = (1, 1)

    NAMES: ClassVar[tuple[str, ...]] = ("waterbed_amplification_db", "peak_sensitivity_db", "pzt_stroke_3sigma_pct",
                                        "pzt_stroke_peak_pct", "pzt_low_band_share")

    def items(self) -> list[tuple[str, float]]:
        """``(name, limit)`` of the limits imposed, as stated."""
        return [(k, v) for k in self.NAMES if (v := getattr(self, k)) is not None]

    def without(self, name: str) -> QLimits:
        """The same limits with ``name`` dropped."""
        if name not in self.NAMES:
            raise ValueError(f"no limit named {name!r}; the limits are {', '.join(self.NAMES)}")
        dropped: dict[str, Any] = {name: None}
        return replace(self, **dropped)

    def solved(self, name: str) -> float | None:
        """The limit ``name`` as the problem imposes it: backed off, and in the problem's
        own units (a %TP stroke limit in track)."""
        v = getattr(self, name)
        if v is None:
            return None
        if name == "waterbed_amplification_db":
            k, n = self.waterbed_budget
            return (v - self.back_off_db) * k / n
        if name.endswith("_db"):
            return v - self.back_off_db
        if name.endswith("_pct"):
            return v * 0.01 * (1 - self.back_off_rel)
        return v * (1 - self.back_off_rel)

    def broken(self, values: dict[str, float], tol: float) -> list[str]:
        """Names of the limits that ``values`` (keyed alike, in the names' units) exceed
        beyond their solved value by more than ``tol`` times ``max(1, |limit|)``, both
        taken in the problem's own units (track for the stroke limits)."""
        out = []
        for name, _ in self.items():
            if name not in values:
                continue
            lim = self.solved(name)
            assert lim is not None  # items() lists the limits imposed
            v = values[name] / 100 if name.endswith("_pct") else values[name]
            if v > lim + tol * max(1.0, abs(lim)):
                out.append(name)
        return out


def cosine_basis(f_hz: np.ndarray, dt: float, n_taps: int) -> np.ndarray:
    """``(n_f, n_taps + 1)`` matrix with columns ``1, 2 cos(w), ..., 2 cos(K w)``."""
    w = 2 * np.pi * np.asarray(f_hz) * dt
    k = np.arange(n_taps + 1)
    B = 2 * np.cos(np.outer(w, k))
    B[:, 0] = 1.0
    return B


def cosine_fit(f_hz: np.ndarray, h: np.ndarray, dt: float, n_taps: int) -> np.ndarray:
    """Least-squares cosine coefficients ``c`` (``(n_taps + 1,)``) of the zero-phase FIR
    whose response ``h(w) = c_0 + 2 sum_k c_k cos(k w)`` is nearest the real ``h`` on
    ``f_hz`` [Hz] (sample time ``dt`` [s])."""
    return np.linalg.lstsq(cosine_basis(f_hz, dt, n_taps), np.asarray(h, float), rcond=None)[0]


def fir_from_coefficients(c: np.ndarray) -> np.ndarray:
    """Symmetric FIR taps ``[c_K, ..., c_1, c_0, c_1, ..., c_K]`` of ``h``."""
    c = np.asarray(c, float)
    return np.concatenate([c[:0:-1], c])


@dataclass(frozen=True)
class StrokeTransfer:
    """PZT displacement per unit output disturbance, ``T_ym = (a + b h) / (1 + beta h)``
    (``beta`` the problem's; 0 under approximation (31)), on the main grid and at the
    RRO harmonics (complex, ``(n_f,)`` and ``(n_harm,)``)."""

    a: np.ndarray
    b: np.ndarray
    a_harm: np.ndarray
    b_harm: np.ndarray


@dataclass(frozen=True)
class RobustPlants:
    """The plants of the set whose predicted PES variance the robust objective
    ``pes_variance_worst`` averages with the nominal's, and on which the peak
    sensitivity is limited too; each array ``(P, n_f)`` (``_harm``: ``(P, n_harm)``).

    Attributes
    ----------
    s0, s0_harm : complex ``S_0`` of each plant on the main grid and at the harmonics.
    weight : NRRO quadrature weights of each plant [track^2 per unit |S|^2].
    beta, beta_harm : each plant's ``beta`` of (30), so that the robust terms use the
        plant's exact sensitivity.
    """

    s0: np.ndarray
    s0_harm: np.ndarray
    weight: np.ndarray
    beta: np.ndarray
    beta_harm: np.ndarray

    @property
    def count(self) -> int:
        """``P``, the number of plants."""
        return self.s0.shape[0]


@dataclass(frozen=True)
class RdobDesignProblem:
    """One loop's Q-filter redesign on a frequency grid (all arrays ``(n_f,)``).

    Attributes
    ----------
    f_hz, dt : grid [Hz] and sample time [s].
    g : complex ``(1 - a^N) e^{-jNw} / (1 - a^N q e^{-jNw})``.
    s0 : complex sensitivity without this RDOB (nominal plant, the other RDOB in place).
    weight : ``(1/pi) dw_i Phi_i``, NRRO quadrature weights [track^2 per unit |S|^2].
    f_harm, g_harm, s0_harm, p_harm : the RRO harmonics, ``g`` and ``S_0`` there and
        the RRO power of each [track^2].
    s_base_mid, f_mid : baseline ``|S|`` midway between harmonics, and ``g``/``S_0`` there.
    h_bound : ``|h(w)| <= h_bound(w)`` from the mismatch bound on every plant (inf: none).
    n_taps : ``K``; ``h`` has ``2K + 1`` taps and borrows ``K`` steps.
    beta, beta_mid, beta_harm : the exact sensitivity (30) is ``S_0 (1 - g h) / (1 + beta h)``
        and ``T_ym = (a + b h) / (1 + beta h)``; approximation (31) sets ``beta = 0``.
    one_minus_s_base : complex ``1 - S_base`` on the main grid, the reference of the
        low-band share.
    ym : the PZT displacement's transfer (dual stage only; None: no stroke limits).
    low_band_hz : band edge of ``pzt_low_band_share`` [Hz] (None: not imposed).
    at : numerator values on the three grids at which the exact problem is linearised
        (None: approximation (31)).
    robust : the plants of the robust objective and of the peak limit (None: the
        nominal only).
    f_extra, h_bound_extra : points off the main grid [Hz] where only the box
        ``0 <= h <= 1`` and the mismatch bound ``|h| <= h_bound_extra`` are imposed (the
        check grid's points where a solve broke them; :func:`design.passes.convex_redesign`).
    """

    f_hz: np.ndarray
    dt: float
    g: np.ndarray
    s0: np.ndarray
    weight: np.ndarray
    f_harm: np.ndarray
    g_harm: np.ndarray
    s0_harm: np.ndarray
    p_harm: np.ndarray
    f_mid: np.ndarray
    g_mid: np.ndarray
    s0_mid: np.ndarray
    s_base_mid: np.ndarray
    h_bound: np.ndarray
    n_taps: int
    beta: np.ndarray
    beta_mid: np.ndarray
    beta_harm: np.ndarray
    one_minus_s_base: np.ndarray
    ym: StrokeTransfer | None = None
    low_band_hz: float | None = None
    nonnegative: bool = True
    at: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    robust: RobustPlants | None = None
    f_extra: np.ndarray = field(default_factory=lambda: np.zeros(0))
    h_bound_extra: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def robust_plants(self, objective: str) -> RobustPlants:
        """:attr:`robust`, which ``objective`` needs; a :class:`ValueError` if the problem
        was assembled without them."""
        if self.robust is None:
            raise ValueError(f"objective {objective!r} needs the problem's robust plants "
                             "(assemble it with objective_plants)")
        return self.robust

    def plant_lower_bounds(self, h) -> list:
        """Affine lower bounds of the robust plants' ``|1 + beta_p h|``
        (:func:`_tangent_bound`; 1 under (31)); empty without robust plants."""
        if self.robust is None:
            return []
        if self.at is None:
            return [1.0] * self.robust.count
        return [_tangent_bound(bp, self.at[0], h)[1] for bp in self.robust.beta]

    def linearised_at(self, h: np.ndarray, hh: np.ndarray, hm: np.ndarray) -> RdobDesignProblem:
        """The problem posed on the exact sensitivity (30), linearised at the numerator
        values ``h, hh, hm`` (main, harmonic, midway grids); see :func:`solve_rdob_q`."""
        return replace(self, at=(np.asarray(h, float), np.asarray(hh, float), np.asarray(hm, float)))

    def _denominator(self, grid: int, h):
        """``(|1 + beta h_0|, Re(u* (1 + beta h)))`` on one grid, ``u`` the phase of
        ``1 + beta h_0``: the frozen magnitude (stroke, harmonic attenuation) and the affine lower bound
        of ``|1 + beta h|`` (constraints). Under (31): ``(1, 1)``."""
        if self.at is None:
            return 1.0, 1.0
        return _tangent_bound((self.beta, self.beta_harm, self.beta_mid)[grid], self.at[grid], h)


def _tangent_bound(beta: np.ndarray, h0: np.ndarray, h):
    """``(|d0|, Re(u* (1 + beta h)))`` with ``d0 = 1 + beta h0``, ``u = d0 / |d0|``: the
    magnitude at ``h0`` and the affine function of ``h`` below ``|1 + beta h|``
    everywhere (``Re(u* z) <= |z|`` for ``|u| = 1``), equal to it at ``h0``."""
    d0 = 1 + beta * h0
    u = d0 / np.abs(d0)
    return np.abs(d0), np.real(np.conj(u)) + cp.multiply(np.real(np.conj(u) * beta), h)


@dataclass(frozen=True)
class ConvexResult:
    """What was asked (limits) and what was got (coefficients, values, solver report).

    ``duals`` are each constraint group's multipliers, per unit of the limit as named,
    in the order the cones are posed; the peak-sensitivity and low-band cones are posed
    only at the points where they can bind (:func:`_may_bind`), the others' multipliers
    being zero."""

    coefficients: np.ndarray
    taps: np.ndarray
    objective: float
    status: str
    solver: str
    solve_time_s: float
    iterations: int | None
    limits: QLimits
    achieved: dict[str, float]
    duals: dict[str, np.ndarray] = field(default_factory=dict)
    deferred: tuple[str, ...] = ()


# Clarabel's QDLDL factorisation, one thread, at most 3 refinement steps a solve.
# Clarabel's default method ("auto") is its supernodal LDL, faer, on every core. On
# redesign_joint's 401-tap PZT pass (2887 points, 1 robust plant; benchmarks/bench_redesign.py)
# QDLDL took 4.6 s, faer 8.9 s on one thread and 13.4 s on every core, the optimum the same
# to 1.3e-9 relative; on every other redesign problem's passes the two were within 0.3 s of each other.
# (The benchmark that chose faer labelled the defaults QDLDL; with clarabel 0.11, as
# installed, they are faer on every core.)
SOLVER_OPTIONS = {"CLARABEL": {"direct_solve_method": "qdldl", "max_threads": 1, "iterative_refinement_max_iter": 3}}


def _affine(g: np.ndarray, h):
    """Re/Im of ``1 - g h`` as cvxpy expressions."""
    return 1 - cp.multiply(g.real, h), -cp.multiply(g.imag, h)


def solve_rdob_q(
    pb: RdobDesignProblem,
    limits: QLimits | None = None,
    *,
    objective: Literal["pes_variance", "pes_variance_worst", "harmonic_attenuation"] = "pes_variance",
    solver: str = "CLARABEL",
    verbose: bool = False,
    allow_inaccurate: bool = False,
    solver_options: dict | None = None,
    defer: bool = False,
) -> ConvexResult:
    """Solve the SOCP under ``limits`` (and the problem's own mismatch bound ``h_bound``);
    raise :class:`InfeasibleError` naming the constraint groups that make it infeasible,
    :class:`SolverError` on any other non-optimal status.

    ``allow_inaccurate``: return an ``optimal_inaccurate`` end (its ``status`` says so)
    for the caller to verify, instead of raising. ``solver_options``: passed to the
    solver (default :data:`SOLVER_OPTIONS` for it). ``defer`` (off by default, see
    :data:`DEFER_BELOW`): first solve without the
    peak, stroke and low-band limits if all are well inside their values at the
    linearisation point, and keep that solution if it meets them strictly
    (:data:`DEFER_BELOW`); the optimum is the same. The ``solve_time_s`` and
    ``iterations`` reported are the sums over the solves."""
    limits = QLimits() if limits is None else limits
    groups = _build(pb, objective, limits)
    c, obj, cons = groups["_c"], groups["_objective"], groups["_constraints"]
    # Scale the objective to about 1 at h = 0 (the variances are ~1e-3 track^2); the
    # objective and the duals are reported unscaled.
    scale = _objective_scale(pb, objective)
    opts = SOLVER_OPTIONS.get(solver, {}) if solver_options is None else solver_options
    deferred = _deferrable(pb, limits) if defer else ()
    solve_time, iterations = 0.0, 0
    while True:
        kept = [x for name, v in cons.items() if _group(name) not in deferred for x in v]
        prob = cp.Problem(cp.Minimize(scale * obj), groups["_definitions"] + kept)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # an inaccurate end is raised below, by status
                prob.solve(solver=solver, verbose=verbose, **opts)
        except cp.error.SolverError as exc:
            if deferred:
                deferred = ()  # the whole problem, as posed, decides
                continue
            # A numerical failure is often a feasible set that is empty or has no interior:
            # name the constraint groups whose removal alone lets the solve succeed.
            names = _culprits(pb, objective, limits, solver, strict=True)
            hint = f" (it succeeds without: {', '.join(names)}; the limits leave little or no room)" if names else ""
            raise SolverError(f"{solver} failed on the Q-filter problem{hint}: {exc}", "solver_error") from exc
        stats = prob.solver_stats
        solve_time += float(stats.solve_time or 0.0)
        iterations += int(stats.num_iters or 0)
        # (a problem without some limits that is infeasible is infeasible with them too)
        if prob.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            raise InfeasibleError(
                "the Q-filter problem is infeasible", _culprits(pb, objective, limits, solver)
            )
        if deferred and prob.status != cp.OPTIMAL:
            deferred = ()  # only an accurate optimum without them stands for the optimum with them
            continue
        if prob.status != cp.OPTIMAL and not (allow_inaccurate and prob.status == cp.OPTIMAL_INACCURATE):
            raise SolverError(f"{solver} ended with status {prob.status!r} on the Q-filter problem", str(prob.status))
        cv = np.asarray(c.value, float)
        # A limit left out holds strictly at the optimum without it: then that point is
        # the optimum with it too. Any other is put back and the problem solved again.
        if all(r <= 1 - DEFER_MARGIN for n, r in _inner_ratios(pb, limits, cv).items() if n in deferred):
            break
        deferred = ()
    # shadow prices per unit of each limit as named (the stroke cones are in track, their limits in %TP);
    # a limit left out is inactive at the optimum: its dual is zero
    duals = {name: np.concatenate([np.zeros(x.size) if _group(name) in deferred else _flat(x.dual_value) for x in v]
                                  or [np.zeros(0)]) / scale / (100 if name.endswith("_pct") else 1)
             for name, v in cons.items() if v or name in ("peak_sensitivity_db", "pzt_low_band_share")}
    return ConvexResult(
        cv, fir_from_coefficients(cv), float(prob.value) / scale, prob.status, solver,
        solve_time, iterations, limits, evaluate(pb, cv), duals, deferred,
    )


# Limits a solve may leave out: the peak, stroke and low-band limits when every one of
# them is well inside its value at the linearisation point (its convex constraint below
# DEFER_BELOW of its limit there). The solution without them stands only if it is an
# accurate optimum and each holds there below 1 - DEFER_MARGIN of its limit (then it is
# the optimum with them too); otherwise the whole problem is solved. All or none: on
# redesign_joint's PZT problem Clarabel solved it without all three in 34 iterations
# instead of 49, the optimum the same to 1e-9, but without the stroke and low-band cones
# alone it failed. Off by default: on redesign_joint the optimum moved by 1.7e-9 relative,
# and the refinement from it (IPOPT stopped at its 60 iterations) then ended infeasible and
# kept the convex FIR, where from the whole problem's optimum it gives an IIR (PES 3 sigma
# 9.154 %TP): the refinement, not the convex optimum, is that sensitive.
# Since the peak and low-band cones are posed only where they can bind (_may_bind), the
# whole problem has fewer of them and the saving is smaller: on the small PZT problem of
# tests/test_redesign.py it is none (23 iterations deferred, 22 whole).
DEFER_BELOW = 0.9
DEFER_MARGIN = 1e-6
_STROKE = ("pzt_stroke_peak_epigraph", "pzt_stroke_peak_pct", "pzt_stroke_3sigma_pct")


def _group(name: str) -> str:
    """The deferrable unit a constraint group belongs to (the stroke limits share variables)."""
    return "pzt_stroke" if name in _STROKE else name


def _deferrable(pb: RdobDesignProblem, limits: QLimits) -> tuple[str, ...]:
    """The limits well inside their value at the problem's linearisation point (none
    under approximation (31), which has no point)."""
    if pb.at is None:
        return ()
    h, hh, hm = pb.at
    ratios = _inner_ratios(pb, limits, h=h, hh=hh, hm=hm)
    return tuple(ratios) if all(r < DEFER_BELOW for r in ratios.values()) else ()


def _inner_ratios(pb: RdobDesignProblem, limits: QLimits, c: np.ndarray | None = None, *,
                  h: np.ndarray | None = None, hh: np.ndarray | None = None,
                  hm: np.ndarray | None = None) -> dict[str, float]:
    """Each deferrable limit's convex constraint (as :func:`_build` poses it, with the
    denominators of the linearisation point) as the largest ratio of its left side to its
    right at coefficients ``c`` (or numerator values ``h, hh``): 1 on the boundary,
    inf where the affine lower bound of a denominator is not positive."""
    if c is not None:
        h, hh = cosine_basis(pb.f_hz, pb.dt, pb.n_taps) @ c, cosine_basis(pb.f_harm, pb.dt, pb.n_taps) @ c
    assert h is not None and hh is not None

    def ratio(lhs: np.ndarray, rhs: np.ndarray) -> float:
        rhs = np.broadcast_to(rhs, lhs.shape)
        return float(np.max(np.where(rhs > 0, lhs / np.where(rhs > 0, rhs, 1.0), np.inf))) if lhs.size else 0.0

    def low(beta: np.ndarray, h0: np.ndarray, x: np.ndarray) -> np.ndarray:
        if pb.at is None:
            return np.ones_like(x)
        d0 = 1 + beta * h0
        u = d0 / np.abs(d0)
        return np.real(np.conj(u)) + np.real(np.conj(u) * beta) * x

    out: dict[str, float] = {}
    h0 = None if pb.at is None else pb.at[0]
    peak_db = limits.solved("peak_sensitivity_db")
    if peak_db is not None:
        lim = 10 ** (peak_db / 20)
        rows = [(pb.s0, pb.beta)] + ([] if pb.robust is None else list(zip(pb.robust.s0, pb.robust.beta)))
        out["peak_sensitivity_db"] = max(
            ratio(np.abs(s0 * (1 - pb.g * h)), lim * low(beta, h0 if h0 is not None else h, h)) for s0, beta in rows)
    s3, speak = limits.solved("pzt_stroke_3sigma_pct"), limits.solved("pzt_stroke_peak_pct")
    share = limits.solved("pzt_low_band_share")
    if pb.ym is not None:
        den = 1.0 if pb.at is None else np.abs(1 + pb.beta * pb.at[0])
        den_h = 1.0 if pb.at is None else np.abs(1 + pb.beta_harm * pb.at[1])
        y = pb.ym.a + pb.ym.b * h
        sigma3 = 3 * float(np.sqrt(np.sum(pb.weight * np.abs(y / den) ** 2)))
        if s3 is not None or speak is not None:
            r = 0.0 if s3 is None else sigma3 / s3
            if speak is not None:
                peak = float(np.sum(np.sqrt(2 * pb.p_harm) / den_h * np.abs(pb.ym.a_harm + pb.ym.b_harm * hh)))
                r = max(r, (peak + sigma3) / speak)
            out["pzt_stroke"] = r
        if share is not None and pb.low_band_hz is not None:
            sel = pb.f_hz <= pb.low_band_hz
            out["pzt_low_band_share"] = ratio(np.abs(y[sel]), share * np.abs(pb.one_minus_s_base[sel])
                                              * low(pb.beta, h0 if h0 is not None else h, h)[sel])
    return out


def _plant_variances(pb: RdobDesignProblem, robust: RobustPlants, s, sh, h, hh, *, exact: bool) -> dict[str, float]:
    """Predicted PES variance on the nominal and the robust plants: their mean (the
    ``pes_variance_worst`` objective) and their largest."""
    # |1 + beta_p h| of each robust plant on the main and harmonic grids (ones under (31))
    hx, hhx = (h, hh) if exact else (0 * h, 0 * hh)
    den, den_h = np.abs(1 + robust.beta * hx), np.abs(1 + robust.beta_harm * hhx)
    v = [float(np.sum(pb.weight * np.abs(s) ** 2) + np.sum(pb.p_harm * np.abs(sh) ** 2))]
    peak = 0.0
    for s0p, s0hp, wp, dp, dhp in zip(robust.s0, robust.s0_harm, robust.weight, den, den_h):
        sp = s0p * (1 - pb.g * h) / dp
        peak = max(peak, float(np.max(np.abs(sp))))
        v.append(float(np.sum(wp * np.abs(sp) ** 2)
                       + np.sum(pb.p_harm * np.abs(s0hp * (1 - pb.g_harm * hh) / dhp) ** 2)))
    return {"pes_variance_worst": float(np.mean(v)), "pes_variance_max": float(np.max(v)),
            "peak_sensitivity_db_plants": float(20 * np.log10(max(peak, 1e-300)))}


def _objective_scale(pb: RdobDesignProblem, objective: str) -> float:
    if objective == "harmonic_attenuation":
        return 1.0
    v = evaluate(pb, np.zeros(pb.n_taps + 1))["pes_variance"]
    return 1.0 / v if v > 0 else 1.0


def _flat(dual) -> np.ndarray:
    """A constraint's dual as one vector (a cone's dual comes as a list of parts)."""
    if isinstance(dual, (list, tuple)):
        return np.concatenate([_flat(d) for d in dual]) if dual else np.zeros(0)
    return np.atleast_1d(np.asarray(dual, float)).ravel()


def _ratio_epigraph(xr, xi, beta: np.ndarray, h, h0: np.ndarray):
    """``t >= (xr^2 + xi^2) / l(h)`` elementwise, ``l(h) = |d0|^2 + 2 Re(conj(d0) beta)(h - h0)``
    with ``d0 = 1 + beta h0``: the tangent at ``h0`` of ``|1 + beta h|^2``, convex in real
    ``h``, hence below it everywhere. So ``sum t`` bounds ``sum |x|^2 / |1 + beta h|^2``
    from above and equals it at ``h0``. Returns ``(t, rotated second-order cone)``."""
    d0 = 1 + beta * h0
    # divided through by |d0|^2 (then l = 1 at h0), which keeps the cones well scaled
    ell = 1 + cp.multiply(2 * np.real(np.conj(d0) * beta) / np.abs(d0) ** 2, h - h0)
    r = 2 / np.abs(d0)
    t = cp.Variable(beta.size)
    return t, cp.SOC(t + ell, cp.vstack([cp.multiply(r, xr), cp.multiply(r, xi), t - ell]), axis=0)


def _majorised(pb: RdobDesignProblem, at: tuple[np.ndarray, np.ndarray, np.ndarray], k: float, sr, si, shr, shi,
               h, hh, objective: str):
    """The PES-variance objective on the exact sensitivity (30), times ``k``, as a
    majoriser touching it at the linearisation point ``at`` (:func:`_ratio_epigraph` on
    every grid point of the nominal and, for ``pes_variance_worst``, the robust plants'
    mean); returns ``(objective / k, cones)``."""
    rk = np.sqrt(k)
    rows = [(sr, si, shr, shi, pb.weight, pb.beta, pb.beta_harm)]
    if objective == "pes_variance_worst":
        robust = pb.robust_plants(objective)
        re, im = _affine(pb.g, h)
        hr, hi = _affine(pb.g_harm, hh)
        for s0p, s0hp, wp, bp, bhp in zip(robust.s0, robust.s0_harm, robust.weight, robust.beta, robust.beta_harm):
            rows.append((cp.multiply(s0p.real, re) - cp.multiply(s0p.imag, im),
                         cp.multiply(s0p.imag, re) + cp.multiply(s0p.real, im),
                         cp.multiply(s0hp.real, hr) - cp.multiply(s0hp.imag, hi),
                         cp.multiply(s0hp.imag, hr) + cp.multiply(s0hp.real, hi), wp, bp, bhp))
    total, cones = 0, []
    for xr, xi, xhr, xhi, w, beta, beta_h in rows:
        a, b = rk * np.sqrt(w), rk * np.sqrt(pb.p_harm)
        t, cone = _ratio_epigraph(cp.multiply(a, xr), cp.multiply(a, xi), beta, h, at[0])
        th, cone_h = _ratio_epigraph(cp.multiply(b, xhr), cp.multiply(b, xhi), beta_h, hh, at[1])
        total = total + cp.sum(t) + cp.sum(th)
        cones += [cone, cone_h]
    return total / (k * len(rows)), cones


def _build(pb: RdobDesignProblem, objective: str, limits: QLimits) -> dict:
    waterbed_db, peak_db = limits.solved("waterbed_amplification_db"), limits.solved("peak_sensitivity_db")
    s3, speak = limits.solved("pzt_stroke_3sigma_pct"), limits.solved("pzt_stroke_peak_pct")
    share = limits.solved("pzt_low_band_share")
    B = cosine_basis(pb.f_hz, pb.dt, pb.n_taps)
    c = cp.Variable(pb.n_taps + 1, name="c")
    Bh = cosine_basis(pb.f_harm, pb.dt, pb.n_taps)
    Bm = cosine_basis(pb.f_mid, pb.dt, pb.n_taps)
    # h on the main grid as a variable of its own, defined by one dense block h = B c:
    # every cone below then touches one entry of h instead of all of c, and the KKT
    # matrix has 1/30 of the nonzeros (a solve about 10x faster, the same optimum).
    h = cp.Variable(pb.f_hz.size, name="h")
    # and likewise on the harmonic and midway grids
    hh = cp.Variable(pb.f_harm.size, name="h_harm")
    hm = cp.Variable(pb.f_mid.size, name="h_mid")
    definitions = [h == B @ c, hh == Bh @ c, hm == Bm @ c]
    # Exact S = S0 (1 - g h) / (1 + beta h). Objective: majorised (below). Stroke:
    # |1 + beta h| frozen at the linearisation point (checked exactly after the pass).
    # Peak, waterbed, low-band share: |1 + beta h| replaced by its affine lower bound,
    # so these cones are an inner (safe) approximation.
    den, low = pb._denominator(0, h)
    den_h, _ = pb._denominator(1, hh)
    _, low_m = pb._denominator(2, hm)
    re, im = _affine(pb.g, h)
    s0r, s0i = pb.s0.real, pb.s0.imag
    # S = s0 (1 - g h): Re/Im
    sr = cp.multiply(s0r, re) - cp.multiply(s0i, im)
    si = cp.multiply(s0i, re) + cp.multiply(s0r, im)
    hr, hi = _affine(pb.g_harm, hh)
    shr = cp.multiply(pb.s0_harm.real, hr) - cp.multiply(pb.s0_harm.imag, hi)
    shi = cp.multiply(pb.s0_harm.imag, hr) + cp.multiply(pb.s0_harm.real, hi)
    if objective in ("pes_variance", "pes_variance_worst") and pb.at is not None:
        # On the exact sensitivity: each term |x|^2 / |1 + beta h|^2 majorised by
        # |x|^2 / l(h), l the tangent of |1 + beta h|^2 at the linearisation point, so a
        # pass is a majorise-minimise step that sees how h moves the denominator (the
        # thin-margin plants' peaks move with it; a frozen |1 + beta h| hid that).
        k = _objective_scale(pb, objective)
        obj, parts = _majorised(pb, pb.at, k, sr, si, shr, shi, h, hh, objective)
        definitions += parts
    elif objective in ("pes_variance", "pes_variance_worst"):
        # Under approximation (31) every denominator is 1: a sum of squares.
        terms = [sr, si, shr, shi]
        weights = [np.sqrt(pb.weight)] * 2 + [np.sqrt(pb.p_harm)] * 2
        if objective == "pes_variance_worst":
            robust = pb.robust_plants(objective)
            # The mean over the nominal and the listed plants (those worst for the
            # baseline) of the predicted PES variance |S_0,p (1 - g h)|^2 weighted.
            for s0p, s0hp, wp in zip(robust.s0, robust.s0_harm, robust.weight):
                terms += [cp.multiply(s0p.real, re) - cp.multiply(s0p.imag, im),
                          cp.multiply(s0p.imag, re) + cp.multiply(s0p.real, im),
                          cp.multiply(s0hp.real, hr) - cp.multiply(s0hp.imag, hi),
                          cp.multiply(s0hp.imag, hr) + cp.multiply(s0hp.real, hi)]
                weights += [np.sqrt(wp)] * 2 + [np.sqrt(pb.p_harm)] * 2
        # one cone for all of it (separate sums of squares end inaccurate in Clarabel)
        obj = cp.sum_squares(cp.hstack([cp.multiply(w, x) for w, x in zip(weights, terms)])) / (len(terms) // 4)
    else:
        t = cp.Variable(name="t")
        obj = t
    cons: dict[str, list] = {}
    if objective == "harmonic_attenuation":
        cons["harmonic_attenuation"] = [
            cp.SOC(t * np.broadcast_to(den_h, pb.f_harm.shape), cp.vstack([shr, shi]), axis=0)
        ]
    box = []
    if pb.nonnegative:
        box += [h >= 0, h <= 1]
    hx = None
    if pb.f_extra.size:
        # the box and the mismatch bound off the main grid, where a long FIR swung beyond
        # them between the grid's points (one dense block, as h's)
        hx = cp.Variable(pb.f_extra.size, name="h_extra")
        definitions.append(hx == cosine_basis(pb.f_extra, pb.dt, pb.n_taps) @ c)
        if pb.nonnegative:
            box += [hx >= 0, hx <= 1]
    cons["h_range"] = box
    if waterbed_db is not None:
        mr, mi = _affine(pb.g_mid, hm)
        lim = 10 ** (waterbed_db / 20) * pb.s_base_mid / np.abs(pb.s0_mid)
        cons["waterbed_amplification_db"] = [cp.SOC(cp.multiply(lim, low_m) if pb.at is not None else lim,
                                                    cp.vstack([mr, mi]), axis=0)]
    if peak_db is not None:
        # on the nominal and the robust plants (the thin-margin ones peak far above the
        # nominal), at the points where the limit can bind (:func:`_may_bind`)
        lim = 10 ** (peak_db / 20)
        rows = [(pb.s0, pb.beta, low)]
        if pb.robust is not None:
            rows += list(zip(pb.robust.s0, pb.robust.beta, pb.plant_lower_bounds(h)))
        cons["peak_sensitivity_db"] = []
        for s0p, bp, low_p in rows:
            pts = _may_bind(pb, s0p, s0p * (1 - pb.g), *(lim * e for e in _bound_ends(pb, bp)))
            if pts.size:
                spr = cp.multiply(s0p.real[pts], re[pts]) - cp.multiply(s0p.imag[pts], im[pts])
                spi = cp.multiply(s0p.imag[pts], re[pts]) + cp.multiply(s0p.real[pts], im[pts])
                rhs = lim * low_p[pts] if pb.at is not None else np.full(pts.size, lim)
                cons["peak_sensitivity_db"].append(cp.SOC(rhs, cp.vstack([spr, spi]), axis=0))
    if np.any(np.isfinite(pb.h_bound)):
        # The mismatch bound of (30), only where the bound bites: with 0 <= h <= 1 a bound above 1 is implied, and
        # the huge bounds where the mismatch vanishes would spoil the conditioning.
        finite = pb.h_bound < (1.0 if pb.nonnegative else np.inf)
        if np.any(finite):
            cons["mismatch_bound"] = [cp.abs(h[finite]) <= pb.h_bound[finite]]
    if hx is not None:
        finite = pb.h_bound_extra < (1.0 if pb.nonnegative else np.inf)
        if np.any(finite):
            cons.setdefault("mismatch_bound", []).append(cp.abs(hx[finite]) <= pb.h_bound_extra[finite])
    if pb.ym is not None and (s3 is not None or speak is not None or share is not None):
        ya = pb.ym.a + 0j
        yb = pb.ym.b + 0j
        yr = ya.real + cp.multiply(yb.real, h)
        yi = ya.imag + cp.multiply(yb.imag, h)
        w = np.sqrt(pb.weight) / den
        sigma3 = 3 * cp.norm(cp.hstack([cp.multiply(w, yr), cp.multiply(w, yi)]))
        if speak is None:
            if s3 is not None:
                cons["pzt_stroke_3sigma_pct"] = [sigma3 <= s3]
        else:
            yhr = pb.ym.a_harm.real + cp.multiply(pb.ym.b_harm.real, hh)
            yhi = pb.ym.a_harm.imag + cp.multiply(pb.ym.b_harm.imag, hh)
            amp = np.sqrt(2 * pb.p_harm)  # sinusoid amplitude of each harmonic
            # Epigraph form (better conditioned than a sum of norms): |T_ym(f_k)| <= t_k,
            # 3 sigma <= u, sum_k A_k t_k + u <= limit; the 3-sigma limit is then u <= s3
            # (the same set, and one cone over the grid instead of two).
            tk = cp.Variable(pb.f_harm.size, name="t_harm")
            u = cp.Variable(name="u_3sigma")
            cons["pzt_stroke_peak_epigraph"] = [cp.SOC(tk, cp.vstack([yhr, yhi]), axis=0), sigma3 <= u]
            cons["pzt_stroke_peak_pct"] = [cp.sum(cp.multiply(amp / den_h, tk)) + u <= speak]
            if s3 is not None:
                cons["pzt_stroke_3sigma_pct"] = [u <= s3]
        if share is not None and pb.low_band_hz is not None:
            ref = share * np.abs(pb.one_minus_s_base)
            lo0, lo1 = _bound_ends(pb, pb.beta)
            pts = _may_bind(pb, ya, ya + yb, ref * lo0, ref * lo1)
            pts = pts[pb.f_hz[pts] <= pb.low_band_hz]
            cons["pzt_low_band_share"] = [cp.SOC(cp.multiply(ref[pts], low[pts]) if pb.at is not None else ref[pts],
                                                 cp.vstack([yr[pts], yi[pts]]), axis=0)] if pts.size else []
    return {"_c": c, "_objective": obj, "_constraints": cons, "_definitions": definitions}


def _bound_ends(pb: RdobDesignProblem, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The affine lower bound of ``|1 + beta h|`` the cones use (:func:`_tangent_bound`
    at the linearisation point) at ``h = 0`` and ``h = 1`` on the main grid; ones under
    approximation (31)."""
    if pb.at is None:
        one = np.ones(pb.f_hz.size)
        return one, one
    d0 = 1 + beta * pb.at[0]
    u = d0 / np.abs(d0)
    return np.real(np.conj(u)), np.real(np.conj(u) * (1 + beta))


def _may_bind(pb: RdobDesignProblem, x0: np.ndarray, x1: np.ndarray, r0: np.ndarray, r1: np.ndarray) -> np.ndarray:
    """Indices of the main-grid points where a cone ``|x(h)| <= r(h)``, with ``x``
    (complex) and ``r`` affine in the real numerator value ``h`` and ``x0, x1, r0, r1``
    their values at ``h = 0`` and ``h = 1``, can bind for some ``0 <= h <= 1``.

    ``|x(h)|`` is convex in ``h``, so on ``[0, 1]`` it is largest at an end, and ``r(h)``
    is smallest at an end: where ``max(|x0|, |x1|) <= min(r0, r1)`` the cone holds for
    every ``h`` the box ``h_range`` admits, and leaving it out leaves the feasible set,
    hence the optimum, as it is. On redesign_vcm_q's grid (3068 points, nominal and six
    robust plants) 188 of the 21 476 peak-sensitivity cones can bind. Without the box
    (``nonnegative`` false) every point is kept."""
    if not pb.nonnegative:
        return np.arange(np.size(x0))
    can = np.maximum(np.abs(x0), np.abs(x1)) > (1 - 1e-9) * np.minimum(r0, r1)
    return np.flatnonzero(can)


def _culprits(pb: RdobDesignProblem, objective: str, limits: QLimits, solver: str, *,
              strict: bool = False) -> tuple[str, ...]:
    """Constraint groups whose removal alone makes the problem feasible (``strict``:
    only those, possibly none; otherwise all groups when no single one does)."""
    options = [name for name, _ in limits.items()]
    if np.any(np.isfinite(pb.h_bound)):
        options.append("mismatch_bound")
    names = []
    for drop in options:
        if drop == "mismatch_bound":
            g = _build(replace(pb, h_bound=np.full(pb.h_bound.shape, np.inf),
                               h_bound_extra=np.full(pb.h_bound_extra.shape, np.inf)), objective, limits)
        else:
            g = _build(pb, objective, limits.without(drop))
        constraints = g["_definitions"] + [x for v in g["_constraints"].values() for x in v]
        prob = cp.Problem(cp.Minimize(g["_objective"]), constraints)
        try:
            prob.solve(solver=solver)
        except cp.error.SolverError:
            continue
        if prob.status == cp.OPTIMAL:
            names.append(drop)
    if strict:
        return tuple(names)
    return tuple(names) or tuple(options)


def evaluate(pb: RdobDesignProblem, c: np.ndarray, *, exact: bool = False) -> dict[str, float]:
    """The specifications at coefficients ``c`` on the problem's grids, under
    approximation (31) or (``exact``) with the exact sensitivity (30)."""
    n = pb.n_taps
    return evaluate_h(pb, cosine_basis(pb.f_hz, pb.dt, n) @ c, cosine_basis(pb.f_harm, pb.dt, n) @ c,
                      cosine_basis(pb.f_mid, pb.dt, n) @ c, exact=exact)


def evaluate_h(
    pb: RdobDesignProblem, h: np.ndarray, hh: np.ndarray, hm: np.ndarray, *, exact: bool = False
) -> dict[str, float]:
    """The specifications for numerator values ``h``, ``hh``, ``hm`` on the main, harmonic
    and midway grids."""
    one = np.ones_like
    den = (1 + pb.beta * h) if exact else one(h)
    den_h = (1 + pb.beta_harm * hh) if exact else one(hh)
    den_m = (1 + pb.beta_mid * hm) if exact else one(hm)
    s = pb.s0 * (1 - pb.g * h) / den
    sh = pb.s0_harm * (1 - pb.g_harm * hh) / den_h
    sm = pb.s0_mid * (1 - pb.g_mid * hm) / den_m
    out = {
        "pes_variance": float(np.sum(pb.weight * np.abs(s) ** 2) + np.sum(pb.p_harm * np.abs(sh) ** 2)),
        "nrro_variance": float(np.sum(pb.weight * np.abs(s) ** 2)),
        "waterbed_amplification_db": float(np.max(20 * np.log10(np.abs(sm) / pb.s_base_mid))),
        "peak_sensitivity_db": float(np.max(20 * np.log10(np.abs(s)))),
        "harmonic_max_abs_s": float(np.max(np.abs(sh))),
        **(_plant_variances(pb, pb.robust, s, sh, h, hh, exact=exact) if pb.robust is not None else {}),
        "max_h_over_bound": float(np.max(np.abs(h) / pb.h_bound)) if np.any(np.isfinite(pb.h_bound)) else 0.0,
    }
    if "peak_sensitivity_db_plants" in out:
        out["peak_sensitivity_db"] = max(out["peak_sensitivity_db"], out["peak_sensitivity_db_plants"])
    if pb.ym is not None:
        y = (pb.ym.a + pb.ym.b * h) / den
        yh = (pb.ym.a_harm + pb.ym.b_harm * hh) / den_h
        if pb.low_band_hz is not None:
            sel = pb.f_hz <= pb.low_band_hz
            out["pzt_low_band_share"] = float(np.max(np.abs(y[sel]) / np.abs(pb.one_minus_s_base[sel])))
        # in %TP, as CONTRACT names the stroke constraints
        out["pzt_stroke_3sigma_pct"] = float(300 * np.sqrt(np.sum(pb.weight * np.abs(y) ** 2)))
        out["pzt_stroke_rro_peak_pct"] = float(100 * np.sum(np.sqrt(2 * pb.p_harm) * np.abs(yh)))
        out["pzt_stroke_peak_pct"] = out["pzt_stroke_rro_peak_pct"] + out["pzt_stroke_3sigma_pct"]
    return out
