"""Frequency data of a Q-filter redesign: from a dual-stage design, its plant set and
the disturbance spectra (given as arrays) to a :class:`design.convex.RdobDesignProblem`,
and back from the optimum to a design with the new Q filter."""

from __future__ import annotations

import copy
from dataclasses import replace
from typing import Literal

import control
import numpy as np

from dualservo.design.convex import RdobDesignProblem, RobustPlants, StrokeTransfer, fir_from_coefficients
from dualservo.design.dualstage import DualStageDesign
from dualservo.design.errors import DesignError
from dualservo.design.filters import ZeroPhaseFilter
from dualservo.design.grids import midway_grid
from dualservo.design.loop import sensitivity
from dualservo.design.lti import freqresp
from dualservo.design.rdob import DisturbanceObserver

__all__ = ["LoopResponses", "dob_to_redesign", "mismatch_term", "numerator_bound", "rdob_problem", "with_numerator"]


class LoopResponses:
    """Frequency responses of one design on one plant: everything eq. (8), (29), (30),
    (34), (35) need, on a grid."""

    def __init__(self, design: DualStageDesign, pv: control.StateSpace, pm: control.StateSpace | None, f: np.ndarray):
        dt = design.dt
        self.design, self.pv_sys, self.pm_sys = design, pv, pm
        self.f = f
        self.z = np.exp(2j * np.pi * f * dt)
        self.pv = freqresp(pv, f)
        self.cv0 = freqresp(design.bare_controller("vcm"), f)
        self.dual = design.dual_stage
        if self.dual:
            self.pm = freqresp(pm, f)
            self.cm0 = freqresp(design.bare_controller("pzt"), f)
            self.pmh = freqresp(design.pm_hat, f)
        self.vdob, self.mdob = design.vcm_dob, design.pzt_dob
        self.cv = self.cv0 if self.vdob is None else self.vdob.equivalent_response(self.cv0, f, dt)
        if self.dual:
            self.cm = self.cm0 if self.mdob is None else self.mdob.equivalent_response(self.cm0, f, dt)

    def at(self, f: np.ndarray) -> LoopResponses:
        """The same design and plant on another grid."""
        return LoopResponses(self.design, self.pv_sys, self.pm_sys, f)

    def for_plant(self, pv: control.StateSpace, pm: control.StateSpace | None,
                  responses: tuple[np.ndarray, np.ndarray | None] | None = None) -> LoopResponses:
        """The same design and grid on another plant (controller responses reused);
        ``responses`` the plant's ``(P_v, P_m)`` on this grid if already computed."""
        out = copy.copy(self)
        out.pv_sys, out.pm_sys = pv, pm
        pv_f, pm_f = responses if responses is not None else (freqresp(pv, self.f), None)
        out.pv = pv_f
        if self.dual:
            out.pm = pm_f if pm_f is not None else freqresp(pm, self.f)
        return out

    def sensitivity(self, cv: np.ndarray | None = None, cm: np.ndarray | None = None) -> np.ndarray:
        """Eq. (8) with the given (or the design's) controllers."""
        cv = self.cv if cv is None else cv
        if not self.dual:
            return sensitivity(cv, self.pv)
        return sensitivity(cv, self.pv, self.cm if cm is None else cm, self.pm, self.pmh)

    def pzt_displacement(self, cv: np.ndarray | None = None, cm: np.ndarray | None = None) -> np.ndarray:
        """``T_ym = -P_m C_m S`` per unit output disturbance."""
        if not self.dual:
            return np.zeros_like(self.f, dtype=complex)
        cm = self.cm if cm is None else cm
        return -self.pm * cm * self.sensitivity(cv, cm)


def _g(dob: DisturbanceObserver, f: np.ndarray, dt: float) -> np.ndarray:
    q = dob.q_filter
    w = 2 * np.pi * f * dt
    E = np.exp(-1j * w * q.period)
    return (1 - q.alpha_n) * E / (1 - q.alpha_n * q.q_response(f, dt) * E)


def _factors(dob: DisturbanceObserver, f: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The plant-independent factors of ``dob`` on ``f``: ``z^-m``, ``g`` and ``P_n^-1``."""
    m = dob.q_filter.rel_degree
    return np.exp(-2j * np.pi * f * dt * m), _g(dob, f, dt), freqresp(dob.inverse, f)


def _loop_parts(loop: Literal["vcm", "pzt"], r: LoopResponses, zm: np.ndarray, g: np.ndarray, pn_inv: np.ndarray):
    """``(S_0, g, M_p, a, b)`` of ``loop``'s RDOB on ``r``'s plant and grid: the sensitivity
    with this RDOB off, ``g``, the mismatch factor of (30) and ``T_ym = a + b h``;
    ``zm, g, pn_inv`` from :func:`_factors` on the same grid."""
    if loop == "vcm":
        s0 = r.sensitivity(cv=r.cv0)
        if r.dual:
            lm = r.cm * r.pm
            M = (r.pv * pn_inv - zm) * (1 + lm) + r.pv * pn_inv * r.cm * (r.pmh - r.pm)
            a = -r.pm * r.cm * s0
            b = -a * g
        else:
            M = r.pv * pn_inv - zm
            a = b = np.zeros_like(r.f, dtype=complex)
    else:
        s0 = r.sensitivity(cm=r.cm0)
        lv = r.cv * r.pv
        M = (1 + lv) * (r.pm * pn_inv - zm) + lv * pn_inv * (r.pmh - r.pm)
        # T_ym ~ -P_m (C_m + Q P_n^-1) S_0 with Q = g h z^m
        a = -r.pm * r.cm0 * s0
        b = -r.pm * pn_inv * (g / zm) * s0
    return s0, g, M, a, b


def _mismatch_factors(loop: Literal["vcm", "pzt"], plants: list[LoopResponses],
                      factors: tuple[np.ndarray, np.ndarray, np.ndarray]):
    """``|g M_p S_0,p|`` of ``loop``'s RDOB on each plant (``factors`` on their grid),
    one array a plant: the mismatch term of (30) per unit ``|h|``."""
    for r in plants:
        s0p, gp, Mp, _, _ = _loop_parts(loop, r, *factors)
        yield np.abs(gp * Mp * s0p)


def _h_bound(loop: Literal["vcm", "pzt"], plants: list[LoopResponses],
             factors: tuple[np.ndarray, np.ndarray, np.ndarray], gamma: float) -> np.ndarray:
    """``|h| <= gamma / max_p |g M_p S_0,p|``: the bound on the numerator that keeps the
    mismatch term of (30) within ``gamma`` on every plant (inf where it vanishes)."""
    bound = np.full(plants[0].f.size, np.inf)
    for denom in _mismatch_factors(loop, plants, factors):
        with np.errstate(divide="ignore"):
            bound = np.minimum(bound, np.where(denom > 0, gamma / denom, np.inf))
    return bound


def numerator_bound(design: DualStageDesign, loop: Literal["vcm", "pzt"], plants: list[LoopResponses],
                    gamma: float) -> np.ndarray:
    """The bound on ``|h|`` of ``loop``'s RDOB that keeps the mismatch term of (30) within
    ``gamma`` on every one of ``plants`` (``design`` on each, all on one grid), at each
    point of their grid: the problem's ``h_bound`` on another grid."""
    dob = dob_to_redesign(design, loop)
    return _h_bound(loop, plants, _factors(dob, plants[0].f, design.dt), gamma)


def mismatch_term(design: DualStageDesign, loop: Literal["vcm", "pzt"], plants: list[LoopResponses]) -> np.ndarray:
    """The mismatch term of (30), ``|Q M_p S_0,p|`` with ``|Q| = |g h|``, of ``loop``'s
    RDOB at each point of the plants' grid, the largest over ``plants`` (``design`` on
    each plant, all on one grid)."""
    dob = dob_to_redesign(design, loop)
    f = plants[0].f
    h = np.abs(dob.q_filter.h_response(f, design.dt))
    return h * np.max(np.array(list(_mismatch_factors(loop, plants, _factors(dob, f, design.dt)))), axis=0)


def dob_to_redesign(design: DualStageDesign, loop: Literal["vcm", "pzt"]) -> DisturbanceObserver:
    """The RDOB of ``loop`` whose Q numerator a redesign replaces; a :class:`DesignError`
    when the design has none there."""
    dob = design.dob(loop)
    if dob is None:
        raise DesignError(f"the design has no RDOB on the {loop} loop to redesign: give that loop an RDOB "
                          "or leave it out of the loops redesigned")
    return dob


def rdob_problem(
    design: DualStageDesign,
    loop: Literal["vcm", "pzt"],
    nominal: LoopResponses,
    plants: list[LoopResponses],
    *,
    weight: np.ndarray,
    harmonics_hz: np.ndarray,
    rro_power: np.ndarray,
    n_taps: int,
    gamma: float = 0.5,
    low_band_hz: float | None = None,
    nonnegative: bool = True,
    reference: DualStageDesign | None = None,
    objective_plants: list[tuple[int, np.ndarray]] | None = None,
) -> RdobDesignProblem:
    """Assemble the convex problem for the Q numerator of ``loop``'s RDOB.

    ``weight`` is the NRRO quadrature weight on ``nominal.f``; ``rro_power`` the RRO
    power [track^2] at ``harmonics_hz``; ``gamma`` the mismatch bound; ``reference``
    the design the waterbed and the low-band share are measured against (default
    ``design``; a joint redesign passes the original baseline so that the limits do
    not accumulate over its block-coordinate passes). ``objective_plants`` lists
    ``(index into plants, NRRO weight on f)`` of the plants whose predicted PES variance
    the robust objective bounds (their ``S_0`` on the grid and at the harmonics).
    """
    dt = design.dt
    dob = dob_to_redesign(design, loop)
    N = dob.q_filter.period
    f = nominal.f
    f_mid = midway_grid(dt, N)
    # the plant-independent factors z^-m, g and P_n^-1, once per grid
    factors = {grid: _factors(dob, x, dt) for grid, x in (("main", f), ("mid", f_mid), ("harm", harmonics_hz))}

    def parts(r: LoopResponses, grid: str):
        """S_0 (this RDOB off), g, the mismatch factor M_p and T_ym = a + b h on ``grid``
        (``r`` evaluated on it)."""
        return _loop_parts(loop, r, *factors[grid])

    s0, g, _, a, b = parts(nominal, "main")
    # Exact sensitivity (30): S(h) = S_0 (1 - g h) / (1 + beta h) for real h(w); beta
    # from the exact S with h = 1. Approximation (31) is beta = 0. T_ym has the same
    # denominator and the numerator a + b h above, exactly.
    unit = with_numerator(design, loop, np.array([1.0]), "h=1")

    def beta(r: LoopResponses, s0r: np.ndarray, gr: np.ndarray) -> np.ndarray:
        s1 = LoopResponses(unit, r.pv_sys, r.pm_sys, r.f).sensitivity()
        return s0r * (1 - gr) / s1 - 1
    nom_mid, nom_h = nominal.at(f_mid), nominal.at(harmonics_hz)
    s0m, gm, _, _, _ = parts(nom_mid, "mid")
    s0h, gh, _, ah, bh = parts(nom_h, "harm")
    ref = nominal if reference is None else LoopResponses(reference, nominal.pv_sys, nominal.pm_sys, f)
    s_base_mid = np.abs(ref.at(f_mid).sensitivity())
    beta_f, beta_m, beta_h = beta(nominal, s0, g), beta(nom_mid, s0m, gm), beta(nom_h, s0h, gh)
    # Mismatch bound on every plant: |Q M_p S0_p| <= gamma with |Q| = |g h|
    bound = _h_bound(loop, plants, factors["main"], gamma) if plants else np.full(f.size, np.inf)
    robust = None
    if objective_plants:
        rows = []
        for i, w in objective_plants:
            r = plants[i]
            r_h = r.at(harmonics_hz)
            s0p, gp = parts(r, "main")[:2]
            s0hp, ghp = parts(r_h, "harm")[:2]
            rows.append((s0p, s0hp, w, beta(r, s0p, gp), beta(r_h, s0hp, ghp)))
        robust = RobustPlants(*(np.array([x[k] for x in rows]) for k in range(5)))
    return RdobDesignProblem(
        f_hz=f, dt=dt, g=g, s0=s0, weight=weight, f_harm=harmonics_hz, g_harm=gh, s0_harm=s0h, p_harm=rro_power,
        f_mid=f_mid, g_mid=gm, s0_mid=s0m, s_base_mid=s_base_mid, h_bound=bound, n_taps=n_taps,
        beta=beta_f, beta_mid=beta_m, beta_harm=beta_h, one_minus_s_base=1 - ref.sensitivity(),
        ym=StrokeTransfer(a, b, ah, bh) if nominal.dual else None,
        low_band_hz=low_band_hz, nonnegative=nonnegative, robust=robust,
    )


def with_numerator(
    design: DualStageDesign, loop: Literal["vcm", "pzt"], c: np.ndarray | ZeroPhaseFilter, name: str
) -> DualStageDesign:
    """The design with the RDOB numerator ``h`` of ``loop`` set to the FIR of the
    cosine coefficients ``c``, or to the given zero-phase filter."""
    dob = dob_to_redesign(design, loop)
    if isinstance(c, ZeroPhaseFilter):
        h = c
    else:
        taps = fir_from_coefficients(c)
        K = c.size - 1
        h = ZeroPhaseFilter(np.array([1.0]), np.array([1.0]), taps, K, 0.0, f"convex FIR h, {2 * K + 1} taps")
    new_q = replace(dob.q_filter, h=h)
    new_dob = replace(dob, q_filter=new_q)
    if loop == "vcm":
        return replace(design, vcm_dob=new_dob, name=name)
    return replace(design, pzt_dob=new_dob, name=name)
