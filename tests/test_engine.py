"""The simulator against independent computations: python-control's forced_response
on the exported closed loop, and the NRPE computed spectrally from its frequency
response and the disturbance spectra."""

from dataclasses import replace
from pathlib import Path

import control
import numpy as np
import pytest

from dualservo.design.grids import variance_grid
from dualservo.design.lti import freqresp
from dualservo.design.plants import discretize
from dualservo.validation.disturbances import generate
from dualservo.validation.engine import simulate
from dualservo.validation.metrics import case_metrics, metrics_from_series
from dualservo.validation.spectral import nrro_variance

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", ["dual_stage_rdob"])
def test_engine_matches_forced_response(built, nss, name):
    d = built.candidates[name]
    case = built.cases[0]
    dist = generate(replace(nss, seed=7), built.dt, 220 * 6)
    sim = simulate(d, [case], dist, period=220, saturate=False)
    n = sim.recorded["pes"].shape[1]
    cl = d.closed_loop(discretize(case.vcm, built.dt), discretize(case.pzt, built.dt))
    U = np.vstack([dist.force_A[:n], dist.output_track[:n], dist.noise_track[:n]])
    y = control.forced_response(cl, U=U).outputs
    for row, key in ((0, "pes"), (1, "pzt"), (2, "uv"), (3, "um")):
        ref = y[row]
        err = np.max(np.abs(ref - sim.recorded[key][0])) / np.max(np.abs(ref))
        assert err < 1e-9, f"{key}: engine differs from forced_response by {err:.2e} (relative)"


def test_streaming_metrics_match_recorded_series(built, nss):
    d = built.candidates["dual_stage_rdob"]
    dist = generate(replace(nss, seed=3), built.dt, 220 * 30)
    sim = simulate(d, [built.cases[0]], dist, period=220, saturate=False)
    m = case_metrics(sim)[0]
    k0 = 264
    pes = sim.recorded["pes"][0][k0:]
    pzt = sim.recorded["pzt"][0][k0:]
    r = metrics_from_series(pes, pzt, 220)
    keys = ("nrpe_3sigma_pct", "rpe_pp_pct", "tpe_pp_pct", "pes_3sigma_pct", "pzt_stroke_peak_pct",
            "pzt_stroke_3sigma_pct")
    for k in keys:
        assert getattr(m, k) == pytest.approx(getattr(r, k), rel=1e-9), k


def test_nrpe_spectral_agrees_with_time_domain(built, nss):
    d = built.candidates["dual_stage_rdob"]
    case = built.cases[0]
    model = replace(nss, sources=("sensor_noise", "force", "flutter"), seed=11)
    dist = generate(model, built.dt, 220 * 400)
    sim = simulate(d, [case], dist, period=220, saturate=False)
    nrpe_time = case_metrics(sim)[0].nrpe_3sigma_pct
    cl = d.closed_loop(discretize(case.vcm, built.dt), discretize(case.pzt, built.dt))
    f = variance_grid(built.dt, 220)
    H = freqresp(cl, f)  # (n_f, 4 outputs, 3 inputs)
    var = nrro_variance(f, H[:, 0, 0], H[:, 0, 1], H[:, 0, 2], model, built.dt)
    nrpe_spec = 100 * 3 * np.sqrt(var["total"])
    assert nrpe_spec == pytest.approx(nrpe_time, rel=0.05), f"spectral {nrpe_spec:.3f} vs time {nrpe_time:.3f} %TP"


def test_unstable_case_is_reported_not_simulated(built, nss):
    from dualservo.validation.study import evaluate_candidate

    d = built.candidates["dual_stage_rdob"]
    dist = generate(nss, built.dt, 220 * 6)
    wild = replace(built.cases[0], label="wild", vcm=replace(built.cases[0].vcm, loop_gain=50.0))
    ev = evaluate_candidate("x", d, (built.cases[0], wild), dist, period=220, stroke_limit_track=0.197, saturate=True)
    assert ev.unstable_cases == ["wild"]
    assert set(ev.metrics) == {built.cases[0].label}
    assert all(np.isfinite(v) for v in ev.metrics[built.cases[0].label].as_dict().values())


def _interconnect_closed_loop(d, pv, pm):
    """The closed loop formed by python-control alone, every block (plants included)
    named; states in block order (P_v, C_v, P_m, C_m, P_m_hat)."""
    dt = d.dt
    blocks = [
        control.ss(pv, inputs="uv_tot", outputs="yv", name="Pv"),
        control.ss(d.vcm_controller(), inputs="ev", outputs="uv", name="Cv"),
        control.ss(pm, inputs="um", outputs="ym", name="Pm"),
        control.ss(d.pzt_controller(), inputs="e", outputs="um", name="Cm"),
        control.ss(d.pm_hat, inputs="um", outputs="ym_hat", name="Ph"),
        control.summing_junction(["uv", "df"], "uv_tot", dt=dt, name="su"),
        control.summing_junction(["yv", "ym", "do", "n"], "pes", dt=dt, name="sy"),
        control.summing_junction(["-pes", "ym_hat"], "ev", dt=dt, name="sev"),
        control.summing_junction(["-pes"], "e", dt=dt, name="neg"),
    ]
    return control.interconnect(blocks, inputs=["df", "do", "n"], outputs=["pes", "ym", "uv", "um"],
                                check_unused=False)


def test_closed_loop_matches_interconnect(built):
    """The plants closed around the cached controller side (design.lti.close_plant)
    give python-control's whole-loop interconnect, state for state."""
    d = built.candidates["dual_stage_rdob"]
    case = built.cases[-1]
    pv, pm = discretize(case.vcm, built.dt), discretize(case.pzt, built.dt)
    cl = d.closed_loop(pv, pm)
    ref = _interconnect_closed_loop(d, pv, pm)
    nv, nm, ncv = pv.nstates, pm.nstates, d.vcm_controller().nstates
    ncm = d.pzt_controller().nstates
    blocks = np.cumsum([0, nv, ncv, nm, ncm, d.pm_hat.nstates])
    # ours: (P_v, P_m, C_v, C_m, P_m_hat); reference: (P_v, C_v, P_m, C_m, P_m_hat)
    order = np.concatenate([np.arange(blocks[i], blocks[i + 1]) for i in (0, 2, 1, 3, 4)])
    A_ref = np.asarray(ref.A)[np.ix_(order, order)]
    for name, ours, theirs in (("A", cl.A, A_ref), ("B", cl.B, np.asarray(ref.B)[order]),
                               ("C", cl.C, np.asarray(ref.C)[:, order]), ("D", cl.D, ref.D)):
        ours, theirs = np.asarray(ours), np.asarray(theirs)
        err = np.max(np.abs(ours - theirs)) / max(np.max(np.abs(theirs)), 1e-300)
        # interconnect linearises the loop numerically, state by state
        assert err < 1e-9, f"{name}: close_plant differs from interconnect by {err:.2e} (relative)"


def test_lane_padding_leaves_each_case_alone(built, nss):
    """Chunks are padded with copies of the last case to whole vector lanes; every real
    case comes out as it does when simulated on its own."""
    d = built.candidates["dual_stage_rdob"]
    c0 = built.cases[0]
    cases = [replace(c0, label=f"gain {g}", vcm=replace(c0.vcm, loop_gain=g), pzt=replace(c0.pzt, loop_gain=g))
             for g in (1.0, 1.05, 0.95, 1.1, 0.9)]
    dist = generate(replace(nss, seed=5), built.dt, 220 * 4)
    together = simulate(d, cases, dist, period=220, chunks=2, record=0)
    assert together.stats.shape[1] == len(cases) and together.labels == tuple(c.label for c in cases)
    for i, case in enumerate(cases):
        alone = simulate(d, [case], dist, period=220, chunks=1, record=0)
        np.testing.assert_allclose(together.stats[:, i], alone.stats[:, 0], rtol=1e-12, atol=0,
                                   err_msg=f"case {case.label}")
        np.testing.assert_allclose(together.sector_sq[:, i], alone.sector_sq[:, 0], rtol=1e-12, atol=0)


def _fma_host() -> bool:
    import llvmlite.binding as llvm

    return bool(llvm.get_host_cpu_features().get("fma", False))


@pytest.mark.skipif(not _fma_host(), reason="the reference bits are an FMA processor's (numba compiles for the host)")
def test_engine_equals_the_008f18d_engine_bit_for_bit():
    """The seed loop (h = q: one shared filter) and the same loop with a 401-tap PZT
    numerator of its own, six cases, the PZT saturating on each: every statistic, every
    sector sum of squares and the nominal PES sample by sample equal, to the last bit,
    what the engine of commit 008f18d returned (tests/make_engine_reference.py), whose
    FIR numerators ran tap by tap every sample."""
    from tests.make_engine_reference import engine_results

    want = np.load(ROOT / "tests" / "reference" / "engine_008f18d.npz")
    got = engine_results()
    assert sorted(got) == sorted(want.files)
    assert np.all(want["h401_stats"][8] > 0), "the reference was meant to saturate the PZT"
    for key in want.files:
        x, y = got[key], want[key]
        differ = ~((x == y) | (np.isnan(x) & np.isnan(y)))
        assert not differ.any(), (f"{key}: {int(differ.sum())} entries differ from the 008f18d engine's, by up to "
                                  f"{np.nanmax(np.abs(x - y)):.3e} (first at {np.argwhere(differ)[0].tolist()})")


@pytest.mark.parametrize("block", [1, 2, 4])
def test_fir_blocks_equal_the_direct_form(block):
    """Computing the RDOB numerators a block ahead changes no bit: blocks of 1 (one output
    a sample, the direct form), 2 and 4 against the default (8 on the PZT loop, 32 on the
    VCM loop), PZT saturating."""
    from tests.make_engine_reference import engine_results

    direct, blocked = engine_results(fir_block=block), engine_results()
    for key in direct:
        worst = np.nanmax(np.abs(direct[key] - blocked[key]))
        assert np.array_equal(direct[key], blocked[key], equal_nan=True), (
            f"{key}: blocks of {block} differ from the default by up to {worst:.3e}")


def test_fir_block_size():
    """The largest power of two whose block reads only known inputs: at most D_q and D_h + 1."""
    from dualservo.validation.engine import fir_block_size

    assert fir_block_size(196, 195) == 32  # the seed's VCM loop
    assert fir_block_size(8, 7) == 8  # its PZT loop (q0 bp borrows 212 of the 220 samples)
    assert fir_block_size(8, 19) == 8
    assert fir_block_size(200, 0) == 1  # h borrowing all of z^-(N-m): the direct form
    assert fir_block_size(100, 100, 12) == 8
    with pytest.raises(ValueError, match="block"):
        fir_block_size(8, 7, 0)


def test_flops_of_a_longer_numerator():
    """Level 1: a PZT numerator of its own with 401 taps adds exactly its multiply-adds to
    the count, 2 x 401 FLOP, over the seed's shared filter (whose 3 FLOP forming the
    shared input become the 3 of d_hat = aN s_q + (1 - aN) s_h)."""
    from dualservo.validation.engine import flops_per_sample
    from tests.make_engine_reference import engine_inputs

    designs, cases, _ = engine_inputs()
    dt = designs["seed"].dt
    seed, long = flops_per_sample(designs["seed"], cases, dt), flops_per_sample(designs["h401"], cases, dt)
    assert long.total - seed.total == 2 * 401
    assert long.parts["PZT RDOB"] - seed.parts["PZT RDOB"] == 2 * 401
    assert seed.total == sum(seed.parts.values())
