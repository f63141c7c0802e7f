"""The convex redesign (design.convex, design.passes), its CasADi refinement
(design.refine) and the H2 limit (validation.bounds), on small instances built from
the bundled problems."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dualservo.build import build
from dualservo.design.convex import QLimits, cosine_basis, evaluate, evaluate_h, solve_rdob_q
from dualservo.design.errors import InfeasibleError
from dualservo.design.passes import convex_redesign, loop_problem
from dualservo.design.plants import discretize
from dualservo.problem import ProblemError, parse_problem, read_problem_data
from dualservo.redesign import redesign_inputs, redesign_settings
from dualservo.validation.disturbances import generate
from dualservo.validation.spectral import nrro_weight, rro_harmonic_power

ROOT = Path(__file__).resolve().parents[1]


def _small(loops=("vcm",), **redesign) -> object:
    """redesign_vcm_q on the nominal plant with a coarse grid (fast)."""
    path = ROOT / "problems" / "redesign_vcm_q.toml"
    data = read_problem_data(path)
    data["plant_set"] = {"use": "nominal", "loop_gains": [1.0]}
    data["redesign"].update({"loops": list(loops), "grid_log_points": 300, "grid_points_per_harmonic": 3,
                             "vcm_half_taps": 12, "pzt_half_taps": 20, **redesign})
    data["validation"]["revolutions"] = 10
    return build(parse_problem(data, str(path)), str(path))


def _inputs(b):
    """The built problem's redesign data and settings, as the shell translates them."""
    return redesign_inputs(b), redesign_settings(b.problem)


@pytest.fixture(scope="module")
def small():
    b = _small()
    return (b, *_inputs(b))


@pytest.fixture(scope="module")
def small_problem(small):
    b, data, settings = small
    return loop_problem(data, settings, b.candidates[b.baseline_name], "vcm")


def test_rro_power_matches_the_generated_sequence(nss):
    # Expected power per harmonic vs the mean revolution of the generated RRO.
    model = replace(nss, sources=("rro",), seed=3)
    k, p = rro_harmonic_power(model, 220)
    x = generate(model, 3.7879e-5, 220 * 50).rro_track
    # Time-domain variance of the RRO over whole revolutions minus its mean (DC has no weight in S).
    rev = x.reshape(50, 220)
    var = np.mean((rev - rev.mean()) ** 2)
    nyq = np.abs(np.fft.fft(rev[0])[110] / 220) ** 2
    assert var == pytest.approx(p.sum() + nyq, rel=0.02)


def test_nrro_weight_integrates_white_noise_exactly(nss):
    # sum of weights with Phi = sigma^2 and |S| = 1 is the noise variance itself.
    dt = 3.7879e-5
    f = np.linspace(0, 0.5 / dt, 4001)
    model = replace(nss, sources=("sensor_noise",))
    w = nrro_weight(f, np.zeros(f.size), model, dt)
    assert w.sum() == pytest.approx(0.015**2, rel=1e-9)


def test_convex_constraints_hold_at_the_returned_point(small):
    b, data, settings = small
    design, steps = convex_redesign(data, settings, b.candidates[b.baseline_name], "c")
    (step,) = steps
    ex = step.exact
    lim = data.limits
    assert ex["waterbed_amplification_db"] <= lim.solved("waterbed_amplification_db") + 1e-6
    assert ex["peak_sensitivity_db"] <= lim.solved("peak_sensitivity_db") + 1e-6
    assert ex["max_h_over_bound"] <= 1 + 1e-6
    assert ex["pzt_stroke_peak_pct"] / 100 <= lim.solved("pzt_stroke_peak_pct") + 1e-9
    # The exact objective is no worse than where it started (the baseline's q0).
    assert ex["pes_variance"] <= step.start["pes_variance"] * (1 + 1e-9)
    # The numerator really is in the new design, and h stays in [0, 1] on the grid.
    h = np.real(design.vcm_dob.q_filter.h_response(step.problem.f_hz, b.dt))
    assert np.all(h >= -1e-7) and np.all(h <= 1 + 1e-7)
    assert np.allclose(h, cosine_basis(step.problem.f_hz, b.dt, step.problem.n_taps) @ step.result.coefficients)


def test_duals_are_shadow_prices(small_problem):
    # Make the scalar PZT 3-sigma cone active; its dual must equal -dp*/dlimit.
    pb = small_problem
    free = solve_rdob_q(pb)
    s3 = 0.997 * free.achieved["pzt_stroke_3sigma_pct"]
    r0 = solve_rdob_q(pb, QLimits(pzt_stroke_3sigma_pct=s3))
    assert r0.achieved["pzt_stroke_3sigma_pct"] == pytest.approx(s3, rel=1e-5)  # active
    lam = float(r0.duals["pzt_stroke_3sigma_pct"][0])  # per %TP, the limit's unit
    assert lam > 0
    d = 1e-4 * s3
    r1 = solve_rdob_q(pb, QLimits(pzt_stroke_3sigma_pct=s3 + d))
    rm = solve_rdob_q(pb, QLimits(pzt_stroke_3sigma_pct=s3 - d))
    slope = (rm.objective - r1.objective) / (2 * d)  # central difference of p*(limit)
    assert lam == pytest.approx(slope, rel=0.02)
    # Complementary slackness on the box 0 <= h <= 1 and the mismatch bound.
    h = cosine_basis(pb.f_hz, pb.dt, pb.n_taps) @ r0.coefficients
    dual_box = r0.duals["h_range"]
    slack = np.concatenate([h, 1 - h])
    assert np.all(dual_box >= -1e-8)
    assert abs(float(dual_box @ slack)) <= 1e-6 * max(1.0, r0.objective)


def test_second_solver_reaches_the_same_optimum(small_problem):
    pb = small_problem
    lim = QLimits(waterbed_amplification_db=1.0, peak_sensitivity_db=10.0)
    a = solve_rdob_q(pb, lim, solver="CLARABEL")
    b = solve_rdob_q(pb, lim, solver="SCS")
    assert b.objective == pytest.approx(a.objective, rel=2e-3)
    ea, eb = evaluate(pb, a.coefficients), evaluate(pb, b.coefficients)
    assert eb["pes_variance"] == pytest.approx(ea["pes_variance"], rel=2e-3)


def test_infeasible_limits_name_the_constraint(small):
    b, data, settings = small
    bad = replace(data, limits=replace(data.limits, peak_sensitivity_db=-20.0))
    with pytest.raises(InfeasibleError) as exc:
        convex_redesign(bad, settings, b.candidates[b.baseline_name], "c")
    assert "peak_sensitivity_db" in exc.value.constraints
    assert "infeasible" in str(exc.value)


def test_refinement_never_ends_worse_than_its_start(small, small_problem):
    from dualservo.design.refine import refine_numerator

    b = small[0]
    pb = small_problem
    lim = QLimits(waterbed_amplification_db=1.0, peak_sensitivity_db=10.0)
    r = solve_rdob_q(pb, lim)
    point = tuple(cosine_basis(f, b.dt, pb.n_taps) @ r.coefficients for f in (pb.f_hz, pb.f_harm, pb.f_mid))
    res = refine_numerator(pb, point, order=2, r_max=0.9, limits=lim, max_iter=60)
    if res.start_feasible:
        assert res.objective <= res.start_objective * (1 + 1e-12)
    if res.accepted:
        assert res.achieved["waterbed_amplification_db"] <= 1.0 + 1e-5
        assert res.achieved["peak_sensitivity_db"] <= 10.0 + 1e-5
    # The refined numerator is |G|^2: real, non-negative, its poles inside r_max.
    h = res.numerator.response(pb.f_hz, b.dt)
    assert np.all(h >= 0)
    poles = np.concatenate([np.roots(s[3:]) for s in res.numerator.sos])
    assert np.all(np.abs(poles) <= 0.9 + 1e-9)



def test_the_mismatch_check_sees_between_the_design_grid_points(small):
    # The problems bound |h| at the design grid's points; frequency_checks measures the
    # mismatch term of (30) there and on check_grid's uniform points. With the points
    # around the largest term taken out of the grid, the check still finds it.
    from dualservo.design.grids import check_grid
    from dualservo.design.passes import plant_set
    from dualservo.design.redesign import mismatch_term
    from dualservo.validation.judge import frequency_checks

    b, data, settings = small
    base = b.candidates[b.baseline_name]

    def on(d):
        return mismatch_term(base, "vcm", plant_set(d, d.nominal(base)))

    on_grid = float(np.max(on(data)))
    # the problem's own bound, gamma / max_p |g M_p S_0,p|, says the same at the grid's points
    pb = loop_problem(data, settings, base, "vcm", robust=False)
    h = np.abs(base.vcm_dob.q_filter.h_response(data.f, b.dt))
    assert on_grid == pytest.approx(data.gamma_for("vcm") * np.max(h / pb.h_bound), rel=1e-12)
    # the largest term on the check grid, and the design grid without its points where the
    # term is within 10 % of that
    on_fine = data.nominal(base, check_grid(data.f, b.dt))
    largest = float(np.max(mismatch_term(base, "vcm", [on_fine.for_plant(pv, pm) for pv, pm in data.plants])))
    keep = on(data) < 0.9 * largest
    sparse = replace(data, f=data.f[keep], weight=data.weight[keep],
                     plant_weights=[w[keep] for w in data.plant_weights],
                     plant_responses=[(a[keep], None if m is None else m[keep]) for a, m in data.plant_responses])
    assert 0 < np.sum(~keep) < keep.size // 2
    checked = frequency_checks(sparse, settings, base, base, period=b.problem.timing.sectors)["mismatch_bound"]
    assert checked == pytest.approx(largest, rel=1e-9)  # the check finds what the grid misses
    assert checked >= on_grid * (1 - 1e-12)



def test_points_off_the_grid_get_the_mismatch_bound_by_constraint_generation(small, small_problem):
    # Between the main grid's points a numerator can break the mismatch bound it keeps at
    # them; _solve_generated adds the check points where it does and solves again.
    from dualservo.design.passes import _OffGrid, _solve_generated

    b, data, settings = small
    pb0 = small_problem
    point = tuple(np.zeros(x.size) for x in (pb0.f_hz, pb0.f_harm, pb0.f_mid))
    lim = QLimits(waterbed_amplification_db=1.0)
    free = solve_rdob_q(pb0.linearised_at(*point), lim)
    # off-grid points where the free optimum's numerator is large, given a bound it breaks
    f = np.setdiff1d(np.linspace(50.0, 12000.0, 400), pb0.f_hz)
    h_free = cosine_basis(f, b.dt, pb0.n_taps) @ free.coefficients
    assert np.max(h_free) > 0.2
    off = _OffGrid(f, np.full(f.size, 0.1))
    res, pb = _solve_generated(pb0, point, lim, settings, off)
    h = cosine_basis(f, b.dt, pb0.n_taps) @ res.coefficients
    assert 0 < pb.f_extra.size < f.size  # only the points that bind were added
    assert np.max(np.abs(h)) <= 0.1 * (1 + 1e-3)  # within the bound as stated, everywhere off the grid
    assert res.objective >= free.objective * (1 - 1e-9)  # a tighter problem


def test_points_in_the_grids_wide_gaps_where_the_bound_bites_are_seeded(small_problem):
    # _OffGrid.seeds: the points imposed before the first solve are those farther than
    # SEED_GAP / (n T) from the main grid where the bound is below 1 / (1 - margin).
    from dualservo.design.passes import GENERATION_MARGIN, SEED_GAP, _OffGrid

    pb = replace(small_problem, n_taps=64)  # a numerator long enough to swing in the grid's gaps
    near = SEED_GAP / (pb.n_taps * pb.dt)
    grid = np.sort(pb.f_hz)
    mid, half = (grid[:-1] + grid[1:]) / 2, np.diff(grid) / 2
    wide, narrow = mid[half > 2 * near][:6], grid[:-1][half > 2 * near][:6] + near / 2
    assert wide.size == 6
    f = np.concatenate([wide, wide + near / 4, narrow])
    tight = 1 / (1 - GENERATION_MARGIN) - 1e-9
    bound = np.concatenate([np.full(6, tight), np.full(6, tight + 2e-9), np.full(6, 0.1)])
    assert list(_OffGrid(f, bound).seeds(pb)) == list(range(6))


def test_h2_limit_of_the_vcm_alone_matches_the_independent_figure():
    # Issue 4: "an independent computation for the report's VCM alone, without input
    # delay, gives about 6.6 %TP" (modal numerators k_g, as the benchmark writes them).
    from dualservo.design.h2 import lqg_closed_loop_variance
    from dualservo.validation.bounds import benchmark_generalized_plant, nrro_h2_limit

    path = ROOT / "problems" / "seed_cases.toml"
    data = read_problem_data(path)
    b = build(parse_problem(data, str(path)), str(path))
    v0 = replace(b.vcm_plant, input_delay_s=0.0, mode_numerator="k_g")
    pv = discretize(v0, b.dt)
    lim = nrro_h2_limit(pv, None, b.disturbances)
    assert lim.three_sigma_pct == pytest.approx(6.6, abs=0.1)
    # The limit is a lower envelope: a dearer controller does worse.
    gp = benchmark_generalized_plant(pv, None, b.disturbances)
    assert lqg_closed_loop_variance(gp, lim.rho * 1e4) >= lim.variance


def test_redesign_schema_rejects_bad_values():
    path = ROOT / "problems" / "redesign_vcm_q.toml"
    for key, value, expect in (("refine_order", 9, "redesign.refine_order"),
                               ("grid_log_points", 10, "redesign.grid_log_points"),
                               ("mismatch_gamma", 1.5, "redesign.mismatch_gamma"),
                               ("loops", ["vcm", "vcm"], "redesign.loops"),
                               ("refine_loops", ["pzt"], "redesign.refine_loops")):
        data = read_problem_data(path)
        data["redesign"][key] = value
        with pytest.raises(ProblemError) as exc:
            parse_problem(data, str(path))
        assert any(k == expect for k, _ in exc.value.errors), exc.value.errors


def test_robust_objective_does_not_worsen_the_worst_plants():
    # pes_variance_worst: the mean predicted PES variance over the nominal and the plants
    # worst for the baseline; the optimum is no worse there than the baseline's q0.
    path = ROOT / "problems" / "redesign_vcm_q.toml"
    data = read_problem_data(path)
    data["plant_set"] = {"use": "ver2", "loop_gains": [1.0]}
    data["redesign"].update({"grid_log_points": 300, "grid_points_per_harmonic": 3, "vcm_half_taps": 12,
                             "objective": "pes_variance_worst", "worst_plants": 3})
    data["validation"]["revolutions"] = 10
    b = build(parse_problem(data, str(path)), str(path))
    design, (step,) = convex_redesign(*_inputs(b), b.candidates[b.baseline_name], "c")
    assert step.problem.robust is not None and step.problem.robust.count == 3
    assert step.exact["pes_variance_worst"] <= step.start["pes_variance_worst"] * (1 + 1e-9)
    assert step.exact["pes_variance_max"] >= step.exact["pes_variance_worst"]


@pytest.mark.parametrize("objective", ["pes_variance", "pes_variance_worst"])
def test_an_exact_pass_is_a_majorise_minimise_step(objective):
    # On the exact sensitivity (30) a pass minimises a majoriser of the objective that
    # touches it at the linearisation point: p* >= the exact objective at the optimum,
    # and p* <= the exact objective at the point (a feasible start), so no pass loses.
    # The robust case runs on plants at gain 1.1, where |1 + beta h| moves the most.
    path = ROOT / "problems" / "redesign_vcm_q.toml"
    data = read_problem_data(path)
    data["plant_set"] = {"use": "ver2", "loop_gains": [1.1]}
    data["redesign"].update({"grid_log_points": 300, "grid_points_per_harmonic": 3, "vcm_half_taps": 12,
                             "objective": objective, "worst_plants": 2})
    data["validation"]["revolutions"] = 10
    b = build(parse_problem(data, str(path)), str(path))
    base = b.candidates[b.baseline_name]
    pb0 = loop_problem(*_inputs(b), base, "vcm", reference=base)
    q = base.vcm_dob.q_filter
    at = tuple(np.real(q.h_response(f, b.dt)) for f in (pb0.f_hz, pb0.f_harm, pb0.f_mid))
    pb = pb0.linearised_at(*at)
    start = evaluate_h(pb, *at, exact=True)[objective]
    r = solve_rdob_q(pb, QLimits(waterbed_amplification_db=1.0), objective=objective)
    assert r.status == "optimal"
    got = evaluate(pb, r.coefficients, exact=True)[objective]
    assert r.objective >= got * (1 - 1e-6)
    assert r.objective <= start * (1 + 1e-6)
    assert got < start  # and it moved: the baseline's q0 is not the optimum


def test_stroke_3sigma_limit_with_a_peak_limit_is_one_cone():
    # With both stroke limits the 3-sigma limit is u <= s3 on the peak's epigraph
    # variable; it must still hold at the returned point, and bind when tight.
    b = _small(loops=("pzt",))
    pb = loop_problem(*_inputs(b), b.candidates[b.baseline_name], "pzt")
    free = solve_rdob_q(pb)
    s3 = 0.98 * free.achieved["pzt_stroke_3sigma_pct"]
    speak = 10 * free.achieved["pzt_stroke_peak_pct"]
    r = solve_rdob_q(pb, QLimits(pzt_stroke_3sigma_pct=s3, pzt_stroke_peak_pct=speak))
    assert r.achieved["pzt_stroke_3sigma_pct"] == pytest.approx(s3, rel=1e-5)
    assert r.achieved["pzt_stroke_peak_pct"] <= speak
    assert float(r.duals["pzt_stroke_3sigma_pct"][0]) > 0
    # the peak limit alone still counts the 3-sigma part of the peak
    peak = 0.99 * free.achieved["pzt_stroke_peak_pct"]
    p_only = solve_rdob_q(pb, QLimits(pzt_stroke_peak_pct=peak))
    assert p_only.achieved["pzt_stroke_peak_pct"] <= peak * (1 + 1e-5)


def test_a_solve_without_the_inactive_limits_has_the_same_optimum():
    # The peak, stroke and low-band limits well inside their values at the linearisation
    # point are left out of the first solve; its point meets them strictly, so it is the
    # optimum with them: the same coefficients as the whole problem's, to solver tolerance.
    b = _small(loops=("pzt",))
    base = b.candidates[b.baseline_name]
    pb0 = loop_problem(*_inputs(b), base, "pzt", reference=base)
    q = base.pzt_dob.q_filter
    pb = pb0.linearised_at(*(np.real(q.h_response(f, b.dt)) for f in (pb0.f_hz, pb0.f_harm, pb0.f_mid)))
    lim = QLimits(waterbed_amplification_db=1.0, peak_sensitivity_db=40.0, pzt_stroke_3sigma_pct=40.0,
                  pzt_stroke_peak_pct=40.0, pzt_low_band_share=2.0)
    fast = solve_rdob_q(pb, lim, defer=True)
    whole = solve_rdob_q(pb, lim)
    assert fast.deferred == ("peak_sensitivity_db", "pzt_stroke", "pzt_low_band_share")
    assert whole.deferred == ()
    assert fast.objective == pytest.approx(whole.objective, rel=1e-7)
    assert np.max(np.abs(fast.coefficients - whole.coefficients)) <= 1e-5 * np.max(np.abs(whole.coefficients))
    # the limits left out are inactive: zero duals, of the whole problem's shapes
    for name, d in whole.duals.items():
        assert fast.duals[name].shape == d.shape
    assert not np.any(fast.duals["peak_sensitivity_db"])
    # a limit near its value at the point is not left out (or is put back): the same optimum again
    tight = replace(lim, pzt_stroke_3sigma_pct=0.98 * whole.achieved["pzt_stroke_3sigma_pct"])
    r, r_whole = solve_rdob_q(pb, tight, defer=True), solve_rdob_q(pb, tight)
    assert r.deferred == ()
    assert r.objective == pytest.approx(r_whole.objective, rel=1e-7)
    assert float(r.duals["pzt_stroke_3sigma_pct"][0]) > 0  # and it binds


def test_cones_left_out_cannot_bind_and_the_optimum_is_that_of_every_cone(monkeypatch):
    # The peak-sensitivity and low-band cones are posed only where they can bind for some
    # 0 <= h <= 1 (design.convex._may_bind). Those left out hold at every h of the box, and
    # the optimum is the one with a cone at every point.
    from dualservo.design import convex

    b = _small(loops=("pzt",))
    base = b.candidates[b.baseline_name]
    pb0 = loop_problem(*_inputs(b), base, "pzt", reference=base)
    q = base.pzt_dob.q_filter
    pb = pb0.linearised_at(*(np.real(q.h_response(f, b.dt)) for f in (pb0.f_hz, pb0.f_harm, pb0.f_mid)))
    peak_db = 12.0
    lim = QLimits(waterbed_amplification_db=1.0, peak_sensitivity_db=peak_db, pzt_low_band_share=0.5)
    r = 10 ** (peak_db / 20)
    lo0, lo1 = convex._bound_ends(pb, pb.beta)
    kept = convex._may_bind(pb, pb.s0, pb.s0 * (1 - pb.g), r * lo0, r * lo1)
    left = np.setdiff1d(np.arange(pb.f_hz.size), kept)
    assert 0 < kept.size < pb.f_hz.size and left.size
    rng = np.random.default_rng(0)
    d0 = 1 + pb.beta * pb.at[0]
    u = d0 / np.abs(d0)
    for h in np.vstack([np.zeros(left.size), np.ones(left.size), rng.uniform(0, 1, (200, left.size))]):
        low = np.real(np.conj(u[left])) + np.real(np.conj(u[left]) * pb.beta[left]) * h
        assert np.all(np.abs(pb.s0[left] * (1 - pb.g[left] * h)) <= r * low)
    posed = solve_rdob_q(pb, lim)
    monkeypatch.setattr(convex, "_may_bind", lambda pb, x0, *_: np.arange(np.size(x0)))
    every = solve_rdob_q(pb, lim)
    assert posed.objective == pytest.approx(every.objective, rel=1e-7)
    assert np.max(np.abs(posed.coefficients - every.coefficients)) <= 1e-5 * np.max(np.abs(every.coefficients))
    assert every.duals["peak_sensitivity_db"].size > posed.duals["peak_sensitivity_db"].size
