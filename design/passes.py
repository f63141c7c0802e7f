"""The redesign of the RDOB numerators around a design, as optimisation passes.

:func:`redesign_data` fixes what every pass reads (grid, plant set and its responses,
NRRO weights and RRO power, the limits backed off a hair); :func:`loop_problem` poses
one loop's convex problem (:mod:`design.redesign`, :mod:`design.convex`) with the
other loop fixed and the robust plants chosen; :func:`convex_redesign` runs the
block-coordinate sequential convex passes on the exact sensitivity (30);
:func:`refine_design` refines the result to low-order IIR numerators
(:mod:`design.refine`).

The joint redesign of both loops is not jointly convex (the sensitivity is the
product of the two loops' factors); it is solved by block-coordinate passes, each
loop's problem convex with the other loop fixed (``RedesignSettings.sweeps``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal, ParamSpec, TypeVar

import control
import numpy as np
from threadpoolctl import threadpool_limits

from dualservo.design.convex import ConvexResult, QLimits, RdobDesignProblem, cosine_basis, evaluate_h, solve_rdob_q
from dualservo.design.dualstage import DualStageDesign
from dualservo.design.errors import DesignError, InfeasibleError, SolverError
from dualservo.design.filters import zero_phase_from_causal
from dualservo.design.grids import check_grid
from dualservo.design.lti import PeakSearch, freqresp, resolve_peaks
from dualservo.design.redesign import LoopResponses, dob_to_redesign, numerator_bound, rdob_problem, with_numerator
from dualservo.design.refine import RefineResult, refine_numerator

__all__ = [
    "RedesignSettings",
    "RedesignData",
    "LoopStep",
    "LoopRefinement",
    "LimitBrokenError",
    "redesign_data",
    "loop_problem",
    "plant_set",
    "resolved_peak",
    "convex_redesign",
    "refine_design",
    "BACK_OFF_DB",
    "BACK_OFF_REL",
    "backed_off",
]

Loop = Literal["vcm", "pzt"]
Objective = Literal["pes_variance", "pes_variance_worst", "harmonic_attenuation"]

# Every limit is solved a hair inside its stated value (dB limits by BACK_OFF_DB, the
# others by BACK_OFF_REL relative) so that the point the solver returns, within its
# tolerances, satisfies the limit as checked.
BACK_OFF_DB = 0.01
BACK_OFF_REL = 1e-3
MAX_PASSES = 6
# relative improvement of the exact objective below which the passes stop (0.5 % of the
# variance is 0.25 % of the 3 sigma; on the joint problem a third pass gained 0.001 %)
PASS_TOLERANCE = 5e-3
OBJECTIVE_KEY = {"pes_variance": "pes_variance", "pes_variance_worst": "pes_variance_worst",
                 "harmonic_attenuation": "harmonic_max_abs_s"}
# offsets [Hz] around an unresolved sensitivity peak added to the grid (both sides)
PEAK_OFFSETS_HZ = np.array([0.0, 0.05, 0.1, 0.2, 0.4, 0.8, 1.6, 3.2, 6.4])


_P = ParamSpec("_P")
_R = TypeVar("_R")


def _one_blas_thread(fn: Callable[_P, _R]) -> Callable[_P, _R]:
    """Run ``fn`` with one BLAS thread. Its linear algebra is many small matrices (the
    plant set's frequency responses, by slycot, on grids of thousands of points), which
    OpenBLAS's threads slow down: redesign_joint's redesign_inputs took 11.9 s (7.9 s of
    processor time) with them and 5.0 s (3.3 s) with one, on 2 cores at load 5.5."""
    @functools.wraps(fn)
    def one_thread(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        with threadpool_limits(1, user_api="blas"):
            return fn(*args, **kwargs)
    return one_thread


class LimitBrokenError(DesignError):
    """A pass's point breaks a limit on the exact sensitivity (30); ``constraints``
    names the limits."""

    def __init__(self, message: str, constraints: tuple[str, ...] = ()):
        super().__init__(message)
        self.constraints = constraints


@dataclass(frozen=True)
class RedesignSettings:
    """How the numerators are redesigned (the problem file's ``[redesign]``).

    Attributes
    ----------
    loops : tuple of {"vcm", "pzt"}
        The RDOB numerators to redesign, in the order they are solved.
    objective : {"pes_variance", "pes_variance_worst", "harmonic_attenuation"}
        Predicted PES variance on the nominal plant [track^2], its mean over the
        nominal and the ``worst_plants`` plants, or the largest ``|S|`` at the harmonics.
    worst_plants : int
        How many plants (those worst for the reference design) the robust objective
        averages and the peak-sensitivity limit also covers [-].
    vcm_half_taps, pzt_half_taps : int
        ``K`` of each loop's zero-phase FIR numerator (``2K + 1`` taps) [samples].
    low_band_hz : float
        Upper edge of the band the PZT is kept out of [Hz].
    solver : str
        The conic solver (cvxpy name).
    sweeps : int
        Block-coordinate passes over the loops [-].
    solve_approximation : bool
        Also solve each loop under approximation (31), for comparison (reported only).
    refine_loops : tuple of {"vcm", "pzt"} or None
        The loops :func:`refine_design` refines (None: all of ``loops``).
    refine_order, refine_max_iter, refine_pole_radius : int, int, float
        Order of ``G`` in ``h = G(z) G(1/z)``, IPOPT's iteration limit, largest pole radius.
    """

    loops: tuple[Loop, ...]
    objective: Objective = "pes_variance"
    worst_plants: int = 6
    vcm_half_taps: int = 24
    pzt_half_taps: int = 60
    low_band_hz: float = 720.0
    solver: str = "CLARABEL"
    sweeps: int = 1
    solve_approximation: bool = True
    refine_loops: tuple[Loop, ...] | None = None
    refine_order: int = 4
    refine_max_iter: int = 300
    refine_pole_radius: float = 0.9

    def half_taps(self, loop: Loop) -> int:
        return self.vcm_half_taps if loop == "vcm" else self.pzt_half_taps


@dataclass(frozen=True)
class RedesignData:
    """What every pass reads: the grid, the nominal plants and the plant set with their
    responses, the disturbance data on the grid, and the limits as solved.

    Attributes
    ----------
    f : (n_f,) ndarray
        The design grid [Hz] (with points around every unresolved sensitivity peak).
    f_harm, rro_power : (n_k,) ndarray
        The RRO harmonics [Hz] and the RRO power at each [track^2].
    weight : (n_f,) ndarray
        NRRO quadrature weights on ``f`` for the nominal plant [track^2 per unit |S|^2].
    pv, pm : control.StateSpace
        Nominal discrete VCM and PZT plants (``pm`` None for single stage).
    plants : list of (control.StateSpace, control.StateSpace or None)
        The plant set's discrete ``(P_v, P_m)``.
    plant_responses : list of ((n_f,) ndarray, (n_f,) ndarray or None)
        Their responses on ``f``.
    plant_weights : list of (n_f,) ndarray
        NRRO weights on ``f``, plant by plant.
    limits : QLimits
        The limits as stated, with the back-off ``BACK_OFF_DB`` / ``BACK_OFF_REL`` they are solved with.
    gamma, vcm_gamma : float, float or None
        The bound on the mismatch term of (30) as solved, and a tighter one for the VCM
        loop (None: ``gamma``).
    """

    f: np.ndarray
    f_harm: np.ndarray
    rro_power: np.ndarray
    weight: np.ndarray
    pv: control.StateSpace
    pm: control.StateSpace | None
    plants: list[tuple[control.StateSpace, control.StateSpace | None]]
    plant_responses: list[tuple[np.ndarray, np.ndarray | None]]
    plant_weights: list[np.ndarray]
    limits: QLimits
    gamma: float
    vcm_gamma: float | None = None

    def gamma_for(self, loop: Loop) -> float:
        """The mismatch bound of ``loop``'s problem [-]."""
        return self.vcm_gamma if (loop == "vcm" and self.vcm_gamma is not None) else self.gamma

    def limits_for(self, loop: Loop) -> QLimits:
        """The limits of ``loop``'s problem: the low-band share is the PZT loop's."""
        return self.limits if loop == "pzt" else self.limits.without("pzt_low_band_share")

    def nominal(self, design: DualStageDesign, f: np.ndarray | None = None) -> LoopResponses:
        """``design`` on the nominal plant, on ``f`` (default the design grid)."""
        return LoopResponses(design, self.pv, self.pm if design.dual_stage else None, self.f if f is None else f)

    @functools.cached_property
    def check_f(self) -> np.ndarray:
        """The check grid of the design grid (:func:`design.grids.check_grid`) [Hz]."""
        return check_grid(self.f, self.pv.dt)

    @functools.cached_property
    def _check_responses(self) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """The plant set's ``(P_v, P_m)`` on :attr:`check_f`, once for every design."""
        return [(freqresp(a, self.check_f), None if b is None else freqresp(b, self.check_f)) for a, b in self.plants]

    def on_check_grid(self, design: DualStageDesign) -> list[LoopResponses]:
        """``design`` on every plant of the set, on :attr:`check_f`: where the limits the
        problems impose at the design grid's points are checked between them too."""
        on = self.nominal(design, self.check_f)
        dual = design.dual_stage
        return [on.for_plant(pv, pm if dual else None, (ra, rb if dual else None))
                for (pv, pm), (ra, rb) in zip(self.plants, self._check_responses)]


def backed_off(limits: QLimits) -> QLimits:
    """The limits solved a hair inside their values (``BACK_OFF_DB``, ``BACK_OFF_REL``)."""
    return replace(limits, back_off_db=BACK_OFF_DB, back_off_rel=BACK_OFF_REL)


@_one_blas_thread
def redesign_data(
    baseline: DualStageDesign,
    pv: control.StateSpace,
    pm: control.StateSpace | None,
    plants: list[tuple[control.StateSpace, control.StateSpace | None]],
    f: np.ndarray,
    *,
    harmonics_hz: np.ndarray,
    rro_power: np.ndarray,
    nrro_weight: Callable[[np.ndarray, np.ndarray], np.ndarray],
    limits: QLimits,
    gamma: float,
    vcm_gamma: float | None = None,
) -> RedesignData:
    """The data of a redesign around ``baseline``, limits as stated (they are backed off here).

    Parameters
    ----------
    baseline : DualStageDesign
        The design the redesign starts from; its sensitivity peaks on the plant set that
        ``f`` does not resolve (more than 0.1 dB above the grid's value) get grid points.
    pv, pm : control.StateSpace
        Nominal discrete plants (``pm`` None for single stage).
    plants : list of (control.StateSpace, control.StateSpace or None)
        The plant set, discrete.
    f : (n_f,) ndarray
        The base design grid [Hz] (:func:`design.grids.harmonic_grid`).
    harmonics_hz, rro_power : (n_k,) ndarray
        The RRO harmonics [Hz] and the RRO power at each [track^2].
    nrro_weight : callable
        ``nrro_weight(f_hz, pv_response) -> (n,) ndarray``: the NRRO quadrature weights
        [track^2] on ``f_hz`` given the VCM plant's response there (the force enters through it).
    limits : QLimits
        The problem's limits (CONTRACT names and units).
    gamma, vcm_gamma : float, float or None
        The mismatch bound of (30) [-], and a tighter one for the VCM loop.
    """
    # The plant set's responses on the grid, once: every loop problem and check reuses them.
    responses = [(freqresp(a, f), None if b is None else freqresp(b, f)) for a, b in plants]
    extra = _peak_points(baseline, pv, pm, plants, responses, f)
    if extra.size:
        f_all = np.unique(np.concatenate([f, extra]))
        new = ~np.isin(f_all, f)  # only the added points are evaluated

        def merged(sys: control.StateSpace, on_f: np.ndarray) -> np.ndarray:
            out = np.empty(f_all.size, complex)
            out[~new], out[new] = on_f, freqresp(sys, f_all[new])
            return out
        # a single-stage set has no PZT response (rb None where b is None)
        responses = [(merged(a, ra), None if rb is None else merged(b, rb))
                     for (a, b), (ra, rb) in zip(plants, responses)]
        f = f_all
    return RedesignData(
        f, harmonics_hz, rro_power, nrro_weight(f, freqresp(pv, f)), pv, pm, plants, responses,
        [nrro_weight(f, pv_f) for pv_f, _ in responses], backed_off(limits), gamma * (1 - BACK_OFF_REL),
        None if vcm_gamma is None else vcm_gamma * (1 - BACK_OFF_REL),
    )


def resolved_peak(design: DualStageDesign, r: LoopResponses) -> PeakSearch:
    """The two largest ``|S|`` peaks of ``design`` on ``r``'s plant, refined off ``r``'s grid."""
    pv, pm = r.pv_sys, r.pm_sys
    return resolve_peaks(lambda x: np.abs(LoopResponses(design, pv, pm, x).sensitivity()), r.f,
                         values=np.abs(r.sensitivity()), top=2)


def _peak_points(design: DualStageDesign, pv, pm, plants, responses, f: np.ndarray) -> np.ndarray:
    """Grid points around every sensitivity peak of ``design`` on the plant set that the
    grid does not resolve (refined more than 0.1 dB above its grid value): the lightly
    damped closed loops of the thin-margin plants peak within a hertz."""
    nominal = LoopResponses(design, pv, pm if design.dual_stage else None, f)
    nyq = 0.5 / design.dt
    out = []
    for (a, b), resp in zip(plants, responses):
        ps = resolved_peak(design, nominal.for_plant(a, b if design.dual_stage else None, resp))
        for fp, mp, mg in zip(ps.f_hz, ps.magnitude, ps.grid_magnitude):
            if mp > mg * 10 ** (0.1 / 20):
                out.append(fp + np.concatenate([-PEAK_OFFSETS_HZ[:0:-1], PEAK_OFFSETS_HZ]))
    if not out:
        return np.zeros(0)
    x = np.concatenate(out)
    return x[(x > 0) & (x < nyq)]


def plant_set(data: RedesignData, nominal: LoopResponses) -> list[LoopResponses]:
    """``nominal``'s design on every plant of the set (the cached plant responses)."""
    dual = nominal.dual
    return [nominal.for_plant(pv, pm if dual else None, resp)
            for (pv, pm), resp in zip(data.plants, data.plant_responses)]


def _robust_plants(data: RedesignData, reference: DualStageDesign, count: int) -> list[tuple[int, np.ndarray]]:
    """``(index, NRRO weight)`` of the ``count`` plants with the largest predicted NRRO
    variance under ``reference``."""
    ref_set = plant_set(data, data.nominal(reference))
    var = [float(np.sum(w * np.abs(x.sensitivity()) ** 2)) for w, x in zip(data.plant_weights, ref_set)]
    order = np.argsort(var)[::-1][:count]
    return [(int(i), data.plant_weights[i]) for i in order]


def loop_problem(data: RedesignData, settings: RedesignSettings, design: DualStageDesign, loop: Loop,
                 reference: DualStageDesign | None = None, *, robust: bool = True) -> RdobDesignProblem:
    """The convex problem of ``loop``'s numerator with the rest of ``design`` fixed,
    its waterbed and low-band limits measured against ``reference`` (the baseline);
    ``robust`` False skips choosing the robust objective's plants (not needed to check)."""
    nominal = data.nominal(design)
    plants = plant_set(data, nominal)
    chosen = None
    # The robust plants: for the robust objective, and for the peak |S| limit on the
    # plants whose sensitivity peaks far above the nominal's.
    if robust and (settings.objective == "pes_variance_worst" or data.limits.peak_sensitivity_db is not None):
        chosen = _robust_plants(data, reference or design, settings.worst_plants)
    return rdob_problem(
        design, loop, nominal, plants, weight=data.weight, harmonics_hz=data.f_harm, rro_power=data.rro_power,
        n_taps=settings.half_taps(loop), gamma=data.gamma_for(loop),
        low_band_hz=settings.low_band_hz if design.dual_stage else None, reference=reference,
        objective_plants=chosen,
    )


@dataclass(frozen=True)
class LoopStep:
    """One loop's solve: the problem it was posed on and what came back.

    ``exact`` and ``start`` are the specifications (:func:`design.convex.evaluate_h`,
    exact sensitivity (30)) at the chosen point and at the start; ``approx`` those of the
    solve under approximation (31), if asked; ``note`` why the passes stopped."""

    loop: Loop
    sweep: int
    problem: RdobDesignProblem
    result: ConvexResult
    exact: dict[str, float] = field(default_factory=dict)
    start: dict[str, float] = field(default_factory=dict)
    passes: int = 1
    approx: dict[str, float] | None = None
    note: str = ""


def _numerator_values(
    pb: RdobDesignProblem, design: DualStageDesign, loop: Loop
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``h`` of ``design``'s ``loop`` RDOB on the problem's main, harmonic and midway grids."""
    q = dob_to_redesign(design, loop).q_filter
    h, hh, hm = (np.real(q.h_response(f, design.dt)) for f in (pb.f_hz, pb.f_harm, pb.f_mid))
    return h, hh, hm


def _coefficient_values(pb: RdobDesignProblem, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``h`` of the cosine coefficients ``c`` on the problem's main, harmonic and midway grids."""
    h, hh, hm = (cosine_basis(f, pb.dt, pb.n_taps) @ c for f in (pb.f_hz, pb.f_harm, pb.f_mid))
    return h, hh, hm


def _violations(values: dict[str, float], limits: QLimits, tol: float = 1e-3) -> list[str]:
    """Names of the limits ``values`` (exact) break, beyond ``tol`` (relative), and the
    mismatch bound."""
    share = limits.solved("pzt_low_band_share")
    out = limits.without("pzt_low_band_share").broken(values, tol)
    if share is not None and values.get("pzt_low_band_share", 0.0) > share * (1 + tol):
        out.append("pzt_low_band_share")
    if values.get("max_h_over_bound", 0.0) > 1 + tol:
        out.append("mismatch_bound")
    return out


def _solve(pb: RdobDesignProblem, limits: QLimits, settings: RedesignSettings) -> ConvexResult:
    # an inaccurate end is verified: convex_redesign checks every exact limit and records it
    return solve_rdob_q(pb, limits, objective=settings.objective, solver=settings.solver, allow_inaccurate=True)


@dataclass(frozen=True)
class _OffGrid:
    """The check grid's points off a loop problem's main grid (:func:`design.grids.check_grid`)
    and the mismatch bound on the numerator there, as solved (backed off)."""

    f: np.ndarray
    bound: np.ndarray

    @classmethod
    def of(cls, data: RedesignData, design: DualStageDesign, loop: Loop, pb: RdobDesignProblem) -> _OffGrid:
        off = ~np.isin(data.check_f, pb.f_hz)
        bound = numerator_bound(design, loop, data.on_check_grid(design), data.gamma_for(loop))
        return cls(data.check_f[off], bound[off])

    def seeds(self, pb: RdobDesignProblem) -> np.ndarray:
        """Indices of the points to impose the bound at before any solve: those farther than
        ``SEED_GAP / (n T)`` from the main grid's nearest point (``n`` the numerator's
        cosine terms, ``T`` the sample period), in a gap wide enough for it to swing, where
        the bound bites or nearly (below ``1 / (1 - GENERATION_MARGIN)``: the box ``h <= 1``
        imposed there keeps it)."""
        grid = np.sort(pb.f_hz)
        i = np.clip(np.searchsorted(grid, self.f), 1, grid.size - 1)
        gap = np.minimum(np.abs(self.f - grid[i - 1]), np.abs(grid[i] - self.f))
        wide = gap > SEED_GAP / (pb.n_taps * pb.dt)
        return np.flatnonzero(wide & (self.bound < 1 / (1 - GENERATION_MARGIN)))

    def to_add(self, pb: RdobDesignProblem, c: np.ndarray) -> np.ndarray:
        """Indices of the points to impose the bound at: none while ``c``'s numerator keeps
        within the bound as stated (the solved one relaxed by its back-off) everywhere;
        otherwise every point where it comes within ``GENERATION_MARGIN`` of the solved one."""
        ratio = np.abs(cosine_basis(self.f, pb.dt, pb.n_taps) @ c) / self.bound
        if not np.any(ratio > 1 / (1 - BACK_OFF_REL)):
            return np.zeros(0, int)
        return np.flatnonzero(ratio > 1 - GENERATION_MARGIN)


# Constraint generation for the mismatch bound, which the problem imposes at the main
# grid's points: a long FIR numerator can swing beyond it between them (redesign_joint's
# 401-tap PZT numerator reached -0.44 and 1.30 where the grid's points were 70 Hz apart,
# its mismatch term 0.761 against the 0.75 limit). After a solve that breaks it on the
# check grid, the points within GENERATION_MARGIN of it are added and the pass solved
# again, at most GENERATION_ROUNDS times.
GENERATION_ROUNDS = 4
GENERATION_MARGIN = 0.05
# The points seeded before the first solve (:meth:`_OffGrid.seeds`): those farther than
# SEED_GAP / (n T) from the main grid where the bound bites. By Bernstein's inequality a
# numerator of n cosine terms with |h| <= 1 moves by at most 2 pi SEED_GAP = 0.39 over
# that distance; redesign_joint's PZT numerator (n = 200) broke the bound in a 67 Hz gap
# of its grid (4007-4074 Hz), against SEED_GAP / (n T) = 8.2 Hz. Seeding them saves a
# solve of that 401-tap pass; the generation still catches any other point.
SEED_GAP = 1 / 16


def _solve_generated(pb0: RdobDesignProblem, point: tuple[np.ndarray, np.ndarray, np.ndarray], limits: QLimits,
                     settings: RedesignSettings, off: _OffGrid) -> tuple[ConvexResult, RdobDesignProblem]:
    """One pass linearised at ``point``, solved again with points of ``off`` added to the
    problem (:meth:`_OffGrid.to_add`) until its numerator keeps within the mismatch bound
    between the grid's points too (or :data:`GENERATION_ROUNDS`); returns the last solve
    and the problem with those points (for the next passes)."""
    res = _solve(pb0.linearised_at(*point), limits, settings)
    for _ in range(GENERATION_ROUNDS):
        idx = off.to_add(pb0, res.coefficients)
        idx = idx[~np.isin(off.f[idx], pb0.f_extra)]  # the points not imposed yet
        if not idx.size:
            break
        pb0 = replace(pb0, f_extra=np.concatenate([pb0.f_extra, off.f[idx]]),
                      h_bound_extra=np.concatenate([pb0.h_bound_extra, off.bound[idx]]))
        res = _solve(pb0.linearised_at(*point), limits, settings)
    return res, pb0


@_one_blas_thread
def convex_redesign(data: RedesignData, settings: RedesignSettings, start: DualStageDesign,
                    name: str) -> tuple[DualStageDesign, list[LoopStep]]:
    """Block-coordinate convex passes over ``settings.loops``, from ``start``.

    Each loop's problem is first solved under approximation (31) (reported, not
    used), then on the exact sensitivity (30) by sequential convex passes: linearised
    at the current numerator (the design's own at the first pass), with the peak,
    waterbed and low-band cones inner approximations, so every pass is feasible for
    the exact constraints; passes stop when the exact objective improves by less than
    ``PASS_TOLERANCE`` or after ``MAX_PASSES``. Each pass keeps the mismatch bound between
    the main grid's points too, on :func:`design.grids.check_grid`, by constraint
    generation (:func:`_solve_generated`), seeded with the points in the grid's wide gaps
    where the bound bites (:meth:`_OffGrid.seeds`).

    Returns
    -------
    design : DualStageDesign
        ``start`` with the redesigned numerators, named ``name``.
    steps : list of LoopStep
        One record per loop and sweep.

    Raises
    ------
    InfeasibleError
        A loop's problem is infeasible (``constraints`` names the limits involved).
    SolverError
        A first pass does not end optimal (or optimal-inaccurate).
    LimitBrokenError
        A pass's point breaks a limit on the exact sensitivity.
    """
    design, steps = start, []
    for sweep in range(settings.sweeps):
        for i, loop in enumerate(settings.loops):
            limits = data.limits_for(loop)
            if sweep == 0:
                # The waterbed budget (against the baseline) is shared out over the first
                # pass: loop i may use (i + 1) / n of it, so a later loop is not left with
                # an empty feasible set where an earlier one used it all.
                limits = replace(limits, waterbed_budget=(i + 1, len(settings.loops)))
            pb0 = loop_problem(data, settings, design, loop, reference=start)
            off = _OffGrid.of(data, design, loop, pb0)
            seeds = off.seeds(pb0)
            pb0 = replace(pb0, f_extra=off.f[seeds], h_bound_extra=off.bound[seeds])
            point = _numerator_values(pb0, design, loop)
            began = evaluate_h(pb0, *point, exact=True)
            approx = None
            if settings.solve_approximation:
                try:
                    approx = _solve(pb0, limits, settings)
                except DesignError:
                    pass
            key = OBJECTIVE_KEY[settings.objective]
            best, best_obj, k = None, began.get(key, np.inf) if key != "harmonic_max_abs_s" else np.inf, 0
            best_exact: dict[str, float] = {}
            stopped = ""
            for k in range(MAX_PASSES):
                try:
                    res, pb0 = _solve_generated(pb0, point, limits, settings, off)
                except (InfeasibleError, SolverError):
                    if best is None:
                        raise
                    # A later pass that ends inaccurate is not used: the last accurate
                    # pass stands, and the record says why the passes stopped.
                    stopped = f"pass {k + 1} ended inaccurate; pass {k} kept"
                    break
                point = _coefficient_values(pb0, res.coefficients)
                exact = evaluate_h(pb0, *point, exact=True)
                broken = _violations(exact, limits)
                if broken:
                    raise LimitBrokenError(f"{loop} loop, pass {k + 1}: the exact sensitivity (30) breaks "
                                           f"{', '.join(broken)}", tuple(broken))
                obj = exact[key]
                if res.status != "optimal":
                    stopped = (stopped + "; " if stopped else "") + (
                        f"pass {k + 1} ended {res.status}: its point was checked against every limit "
                        "on the exact sensitivity (30)")
                improved = best is None or obj < best_obj * (1 - PASS_TOLERANCE)
                if best is None or obj < best_obj:
                    best, best_obj, best_exact = res, obj, exact
                if not improved:
                    break
            assert best is not None  # MAX_PASSES >= 1 and a first pass either raises or sets it
            steps.append(LoopStep(loop, sweep, pb0, best, exact=best_exact, start=began, passes=k + 1,
                                  approx=None if approx is None else approx.achieved, note=stopped))
            design = with_numerator(design, loop, best.coefficients, name)
    return design, steps


@dataclass(frozen=True)
class LoopRefinement:
    """One loop's refinement: the problem it was posed on and IPOPT's result."""

    loop: Loop
    result: RefineResult
    problem: RdobDesignProblem


@_one_blas_thread
def refine_design(data: RedesignData, settings: RedesignSettings, start: DualStageDesign, baseline: DualStageDesign,
                  name: str) -> tuple[DualStageDesign, list[LoopRefinement]]:
    """CasADi/IPOPT refinement of each redesigned loop's numerator, from ``start``
    (the convex design), to ``h = G(z) G(1/z)`` with ``G`` of order
    ``settings.refine_order``; a loop with no feasible IIR keeps its convex FIR."""
    design, out = start, []
    loops = settings.loops
    if settings.refine_loops is not None:
        loops = tuple(x for x in settings.loops if x in settings.refine_loops)
    for loop in loops:
        pb = loop_problem(data, settings, design, loop, reference=baseline)
        dob = dob_to_redesign(design, loop)
        res = refine_numerator(
            pb, _numerator_values(pb, design, loop), order=settings.refine_order, r_max=settings.refine_pole_radius,
            limits=data.limits_for(loop), objective=settings.objective, max_iter=settings.refine_max_iter,
        )
        out.append(LoopRefinement(loop, res, pb))
        if not res.feasible:
            # Neither IPOPT's point nor its start meets every limit: the loop keeps its
            # convex FIR numerator (feasible by construction); the record says so.
            design = replace(design, name=name)
            continue
        b, a = res.numerator.ba()
        h = zero_phase_from_causal(b, a, max_advance=dob.q_filter.period - dob.q_filter.rel_degree - 1, tol=1e-10,
                                   label=f"refined |G|^2, G of order {settings.refine_order}")
        design = with_numerator(design, loop, h, name)
    return design, out
