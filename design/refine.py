"""CasADi/IPOPT refinement of an RDOB numerator to a low-order stable IIR.

The convex optimum ``h`` is a long zero-phase FIR. The refinement looks for
``h = G(z) G(1/z)`` (real and non-negative on the unit circle, ``|G|^2``) with ``G``
of order ``n <= 8`` as second-order sections, poles inside radius ``r_max``, on the
exact sensitivity (30) ``S = S_0 (1 - g h) / (1 + beta h)`` rather than its
approximation, under the convex problem's limits:

    min  sum_i w_i |S_i|^2 + sum_k p_k |S(f_k)|^2
    s.t. |S_mid| <= 10^(wb/20) |S_base,mid|,  |S| <= 10^(peak/20),
         0 <= h <= min(1, h_bound)  (mismatch term of (30) on every plant),
         PZT stroke 3 sigma and RRO peak, low-band share  (as in design.convex).

It is not convex: IPOPT is started from a least-squares fit of ``|G|^2`` to the
convex ``h`` and the result is kept only if it is feasible and no worse than that
start; otherwise the start is returned and the report says so.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np
import scipy.signal as sig

from dualservo.design.convex import QLimits, RdobDesignProblem, evaluate_h

__all__ = ["IirNumerator", "RefineResult", "refine_numerator", "fit_numerator"]


@dataclass(frozen=True)
class IirNumerator:
    """``G = k prod_j (1 + c1_j z^-1 + c2_j z^-2) / (1 - 2 r_j cos(t_j) z^-1 + r_j^2 z^-2)``
    (a last first-order section ``(1 + c1 z^-1) / (1 - r z^-1)`` when ``n`` is odd)."""

    order: int
    x: np.ndarray  # [k, (c1, c2, r, t) per pair, (c1, r) if odd]

    @property
    def sos(self) -> np.ndarray:
        """Second-order sections ``[b0 b1 b2 1 a1 a2]`` of ``G``, gain in the first."""
        k, rest = self.x[0], self.x[1:]
        rows = []
        for j in range(self.order // 2):
            c1, c2, r, t = rest[4 * j: 4 * j + 4]
            rows.append([1.0, c1, c2, 1.0, -2 * r * np.cos(t), r * r])
        if self.order % 2:
            c1, r = rest[-2:]
            rows.append([1.0, c1, 0.0, 1.0, -r, 0.0])
        sos = np.array(rows, float)
        sos[0, :3] *= k
        return sos

    def ba(self) -> tuple[np.ndarray, np.ndarray]:
        return sig.sos2tf(self.sos)

    def response(self, f_hz: np.ndarray, dt: float) -> np.ndarray:
        """``h = |G|^2`` on ``f_hz``."""
        _, g = sig.sosfreqz(self.sos, worN=2 * np.pi * np.asarray(f_hz) * dt)
        return np.abs(g) ** 2


@dataclass(frozen=True)
class RefineResult:
    """What a refinement asked and got: the returned and the starting numerators, the
    exact objective at each (and at the convex point), IPOPT's status and iterations,
    whether IPOPT's point was kept, and the specifications achieved."""

    numerator: IirNumerator
    start: IirNumerator
    objective: float  # exact, at the returned numerator
    start_objective: float
    convex_objective: float  # exact, at the convex FIR optimum
    status: str  # IPOPT's return status
    accepted: bool  # False: IPOPT's point was infeasible or worse; the start is returned
    start_feasible: bool
    iterations: int
    solve_time_s: float
    achieved: dict[str, float]
    start_achieved: dict[str, float]

    @property
    def feasible(self) -> bool:
        """The returned numerator (IPOPT's point or the start) meets every limit."""
        return self.accepted or self.start_feasible


CAP_TOL = 5e-4  # relative, inside the pipeline's back-off of the mismatch bound


def _dm(v) -> ca.DM:
    """A real numpy vector as a CasADi column (numpy * MX would broadcast wrongly)."""
    return ca.DM(np.asarray(v, float).reshape(-1, 1))


# The expressions are MX, graphs of operations on whole grids. As SX, a graph of every
# grid point's operations, redesign_joint's refinement (2887 points) spent 5.0 s of its
# 12.2 s in nlpsol building the fit's and the refinement's IPOPT problems; as MX, 0.05 s
# of 2.4 s (IPOPT's iterations cheaper too).


def _h_expr(x, order: int, w: np.ndarray):
    """``|G(e^jw)|^2`` as a CasADi expression of the parameters ``x`` (MX)."""
    cw, sw, c2w, s2w = (_dm(v) for v in (np.cos(w), np.sin(w), np.cos(2 * w), np.sin(2 * w)))
    h = x[0] ** 2 * ca.DM.ones(w.size, 1)
    for j in range(order // 2):
        c1, c2, r, t = x[1 + 4 * j], x[2 + 4 * j], x[3 + 4 * j], x[4 + 4 * j]
        nr, ni = 1 + c1 * cw + c2 * c2w, -(c1 * sw + c2 * s2w)
        a1, a2 = -2 * r * ca.cos(t), r * r
        dr, di = 1 + a1 * cw + a2 * c2w, -(a1 * sw + a2 * s2w)
        h = h * (nr**2 + ni**2) / (dr**2 + di**2)
    if order % 2:
        c1, r = x[-2], x[-1]
        h = h * ((1 + c1 * cw) ** 2 + (c1 * sw) ** 2) / ((1 - r * cw) ** 2 + (r * sw) ** 2)
    return h


def _bounds(order: int, r_max: float) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = [-10.0], [10.0]
    for _ in range(order // 2):
        lo += [-4.0, -4.0, 0.0, 0.0]
        hi += [4.0, 4.0, r_max, np.pi]
    if order % 2:
        lo += [-4.0, -r_max]
        hi += [4.0, r_max]
    return np.array(lo), np.array(hi)


def _initial(order: int, r_max: float, f_peak_hz: float, dt: float, lowpass: bool) -> np.ndarray:
    """Poles spread around the frequency where the target is largest; zeros at
    ``z = -1`` (low-pass target) or at ``z = +-1`` (band-pass target)."""
    x = [1.0]
    t0 = 2 * np.pi * f_peak_hz * dt
    c1, c2 = (2.0, 1.0) if lowpass else (0.0, -1.0)
    for j in range(order // 2):
        x += [c1, c2, 0.8 * r_max, float(np.clip(max(t0, 0.1) * (1 + 0.5 * j), 0.05, np.pi - 0.05))]
    if order % 2:
        x += [1.0, 0.8 * r_max]
    return np.array(x)


def _ipopt(nlp: dict, x0, lbx, ubx, lbg, ubg, max_iter: int, *, warm: bool = False):
    opts: dict[str, float | str] = {
        "ipopt.print_level": 0, "print_time": 0, "ipopt.max_iter": max_iter, "ipopt.tol": 1e-8,
        "ipopt.acceptable_tol": 1e-5, "ipopt.sb": "yes", "ipopt.hessian_approximation": "limited-memory",
    }
    if warm:
        # Started at a feasible point with active constraints: do not push it off them.
        opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-6, "ipopt.bound_push": 1e-9,
                     "ipopt.bound_frac": 1e-9, "ipopt.warm_start_bound_push": 1e-9,
                     "ipopt.warm_start_mult_bound_push": 1e-9})
    solver = ca.nlpsol("refine", "ipopt", nlp, opts)
    sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    st = solver.stats()
    return np.asarray(sol["x"]).ravel(), st.get("return_status", "unknown"), int(st.get("iter_count", 0))


ACTIVE_RATIO = 0.25  # a row within 6 dB of its limit (the rows are squared magnitudes) is kept
MAX_ROUNDS = 4


def _ipopt_generated(x, f_obj, rows, keep: np.ndarray, x0, lbx, ubx, max_iter: int, *, warm: bool = False):
    """IPOPT on ``rows <= 1`` by constraint generation.

    Frequency-sampled constraints are thousands of rows of which a few bind, and
    IPOPT's cost per iteration grows with the rows. Solved on the rows near their limit
    at ``x0`` (``ACTIVE_RATIO``) and those in ``keep``; every row is then evaluated and
    the solve repeated from ``x0`` with the rows near their limit at its point added,
    until no row is broken. The caller checks the end point on every row regardless.
    Returns ``(x, status, iterations summed)``.
    """
    value = ca.Function("rows", [x], [rows])
    active = keep | (np.asarray(value(x0)).ravel() >= ACTIVE_RATIO)
    total, xs, status = 0, np.asarray(x0, float), "not_solved"
    for _ in range(MAX_ROUNDS):
        idx = np.nonzero(active)[0].tolist()
        xs, status, iters = _ipopt({"x": x, "f": f_obj, "g": rows[idx]}, x0, lbx, ubx, np.full(len(idx), -np.inf),
                                   np.ones(len(idx)), max_iter, warm=warm)
        total += iters
        r = np.asarray(value(xs)).ravel()
        broken = ~active & ~(r <= 1.0)  # NaN counts as broken
        if not broken.any():
            break
        active |= broken | (r >= ACTIVE_RATIO)
    return xs, status, total


FIT_PENALTY = 10.0  # weight of the squared relative excess over the cap in the fit


def fit_numerator(
    pb: RdobDesignProblem, h_target: np.ndarray, order: int, r_max: float, *, max_iter: int = 500
) -> IirNumerator:
    """Least-squares fit of ``|G|^2`` to ``h_target`` on the main grid, then scaled under
    the cap ``h <= min(1, h_bound)`` (the warm start).

    The cap enters the fit as a penalty on its excess (thousands of constraint rows
    near their limit made each IPOPT iteration 40x dearer for a start point); the
    gain of ``G`` is then lowered until the cap holds at every point, exactly.
    """
    w = 2 * np.pi * pb.f_hz * pb.dt
    x = ca.MX.sym("x", 1 + 4 * (order // 2) + 2 * (order % 2))
    h = _h_expr(x, order, w)
    err = h - _dm(h_target)
    lo, hi = _bounds(order, r_max)
    lowpass = h_target[0] >= 0.5 * float(np.max(h_target))
    x0 = _initial(order, r_max, float(pb.f_hz[np.argmax(h_target)]), pb.dt, lowpass)
    h0 = IirNumerator(order, x0).response(pb.f_hz, pb.dt)
    x0[0] = np.sqrt(float(np.max(h_target)) / max(float(np.max(h0)), 1e-12))
    cap = np.minimum(1.0, pb.h_bound) * (1 - CAP_TOL)
    excess = ca.fmax(h / _dm(cap) - 1, 0)
    f = ca.sumsqr(err) / w.size + FIT_PENALTY * ca.sumsqr(excess) / w.size
    xs, _, _ = _ipopt({"x": x, "f": f, "g": ca.MX(0, 1)}, x0, lo, hi, np.zeros(0), np.zeros(0), max_iter)
    over = float(np.max(IirNumerator(order, xs).response(pb.f_hz, pb.dt) / cap))
    if over > 1:
        xs = xs.copy()
        xs[0] /= np.sqrt(over)  # h = k^2 |G_1|^2: the excess removed by the gain alone
    return IirNumerator(order, xs)


def _exact_parts(pb: RdobDesignProblem, h, hh, hm):
    """|S|^2 on the three grids and |T_ym|^2 on the main and harmonic grids, exact (30)."""
    def abs2(re, im):
        return re**2 + im**2

    def ratio2(a, b, beta, hx):  # |a + b h|^2 / |1 + beta h|^2 with h real
        a, b, beta = np.asarray(a, complex), np.asarray(b, complex), np.asarray(beta, complex)
        num = abs2(_dm(a.real) + _dm(b.real) * hx, _dm(a.imag) + _dm(b.imag) * hx)
        return num / abs2(1 + _dm(beta.real) * hx, _dm(beta.imag) * hx)

    s2 = ratio2(pb.s0, -pb.s0 * pb.g, pb.beta, h)
    sh2 = ratio2(pb.s0_harm, -pb.s0_harm * pb.g_harm, pb.beta_harm, hh)
    sm2 = ratio2(pb.s0_mid, -pb.s0_mid * pb.g_mid, pb.beta_mid, hm)
    t2 = th2 = None
    if pb.ym is not None:
        t2 = ratio2(pb.ym.a + 0j, pb.ym.b + 0j, pb.beta, h)
        th2 = ratio2(pb.ym.a_harm + 0j, pb.ym.b_harm + 0j, pb.beta_harm, hh)
    return s2, sh2, sm2, t2, th2


def refine_numerator(
    pb: RdobDesignProblem,
    h_convex: tuple[np.ndarray, np.ndarray, np.ndarray],
    *,
    order: int,
    r_max: float,
    limits: QLimits | None = None,
    objective: str = "pes_variance",
    max_iter: int = 300,
) -> RefineResult:
    """Refine to ``|G|^2`` of order ``order`` (see the module docstring) under ``limits``
    (and the problem's mismatch cap ``h_bound``), from the convex numerator's values
    ``h_convex`` on the main, harmonic and midway grids."""
    limits = QLimits() if limits is None else limits
    waterbed_db, peak_sensitivity_db = limits.solved("waterbed_amplification_db"), limits.solved("peak_sensitivity_db")
    s3, speak = limits.solved("pzt_stroke_3sigma_pct"), limits.solved("pzt_stroke_peak_pct")  # track
    low_band_share = limits.solved("pzt_low_band_share")
    t0 = time.perf_counter()
    conv = evaluate_h(pb, *h_convex, exact=True)
    start = fit_numerator(pb, h_convex[0], order, r_max)
    grids = (pb.f_hz, pb.f_harm, pb.f_mid)

    def values(num: IirNumerator) -> dict[str, float]:
        return evaluate_h(pb, *(num.response(f, pb.dt) for f in grids), exact=True)

    variance = objective in ("pes_variance", "pes_variance_worst")
    key = objective if variance else "harmonic_max_abs_s"
    x = ca.MX.sym("x", start.x.size)
    h, hh, hm = (_h_expr(x, order, 2 * np.pi * f * pb.dt) for f in grids)
    s2, sh2, sm2, t2, th2 = _exact_parts(pb, h, hh, hm)
    # each robust plant's |S|^2 on the grid and at the harmonics, exact (30), where the
    # objective or the peak limit needs them
    plant_parts = []
    robust = pb.robust_plants(objective) if objective == "pes_variance_worst" else pb.robust
    if robust is not None and (objective == "pes_variance_worst" or peak_sensitivity_db is not None):
        for s0p, s0hp, wp, bp, bhp in zip(robust.s0, robust.s0_harm, robust.weight, robust.beta, robust.beta_harm):
            sp2, shp2, _, _, _ = _exact_parts(replace(pb, s0=s0p, s0_harm=s0hp, beta=bp, beta_harm=bhp), h, hh, hm)
            plant_parts.append((wp, sp2, shp2))
    scale = 1.0 / max(conv[key] ** (1 if variance else 2), 1e-30)
    if variance:
        # the nominal's predicted PES variance, or its mean with the robust plants' (as
        # the convex objective of the same name)
        terms = [(pb.weight, s2, sh2)] + (plant_parts if objective == "pes_variance_worst" else [])
        f_obj = scale * sum(ca.dot(_dm(w), a) + ca.dot(_dm(pb.p_harm), b) for w, a, b in terms) / len(terms)
    else:
        f_obj = scale * ca.mmax(sh2)
    g, keep = [], []

    def add(expr, upper):
        # Normalised to expr / upper <= 1 so that IPOPT sees every constraint at O(1);
        # scalar constraints always in the solve, frequency-sampled ones when near
        # their limit (constraint generation).
        up = np.broadcast_to(np.asarray(upper, float), (expr.shape[0],)).copy()
        g.append(expr / _dm(up))
        keep.append(np.full(expr.shape[0], expr.shape[0] == 1))

    cap = np.minimum(1.0, pb.h_bound)
    add(h, cap)
    if waterbed_db is not None:
        add(sm2, (10 ** (waterbed_db / 20) * pb.s_base_mid) ** 2)
    if peak_sensitivity_db is not None:
        add(s2, np.full(pb.f_hz.size, 10 ** (peak_sensitivity_db / 10)))
    if t2 is not None:
        var3 = 9 * ca.dot(_dm(pb.weight), t2)
        if s3 is not None:
            add(ca.vertcat(var3), s3**2)
        if speak is not None:
            peak = ca.dot(_dm(np.sqrt(2 * pb.p_harm)), ca.sqrt(th2 + 1e-30)) + ca.sqrt(var3 + 1e-30)
            add(ca.vertcat(peak), speak)
        if low_band_share is not None and pb.low_band_hz is not None:
            sel = np.nonzero(pb.f_hz <= pb.low_band_hz)[0]
            add(t2[sel.tolist()], (low_band_share * np.abs(pb.one_minus_s_base[sel])) ** 2)
    if peak_sensitivity_db is not None:
        for _, sp2, _ in plant_parts:
            add(sp2, np.full(pb.f_hz.size, 10 ** (peak_sensitivity_db / 10)))
    lo, hi = _bounds(order, r_max)
    xs, status, iters = _ipopt_generated(x, f_obj, ca.vertcat(*g), np.concatenate(keep), start.x, lo, hi,
                                            max_iter, warm=True)
    cand = IirNumerator(order, xs)
    got, began = values(cand), values(start)
    def feasible(v: dict[str, float], num: IirNumerator) -> bool:
        ok = not limits.broken(v, 1e-6)
        hv = num.response(pb.f_hz, pb.dt)
        return ok and bool(np.all(hv <= cap * (1 + CAP_TOL)))

    start_ok = feasible(began, start)
    # IPOPT's point is kept when it is feasible and no worse than the start, whatever its
    # return status (reported); otherwise the start is returned.
    accepted = bool(np.all(np.isfinite(xs))) and feasible(got, cand) and (not start_ok or got[key] <= began[key])
    num, val = (cand, got) if accepted else (start, began)
    return RefineResult(num, start, val[key], began[key], conv[key], status, accepted, start_ok, iters,
                        time.perf_counter() - t0, val, began)
