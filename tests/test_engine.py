"""The simulator against independent computations: python-control's forced_response
on the exported closed loop, and the NRPE computed spectrally from its frequency
response and the disturbance spectra."""

from pathlib import Path

import control
import numpy as np
import pytest

from design.lti import freqresp
from design.plants import discretize
from validation.disturbances import DisturbanceModel, generate
from validation.engine import simulate
from validation.metrics import case_metrics, metrics_from_series
from validation.spectral import nrro_variance, variance_grid

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", ["dual_stage_rdob"])
def test_engine_matches_forced_response(built, name):
    d = built.candidates[name]
    case = built.cases[0]
    dist = generate(DisturbanceModel(seed=7), built.dt, 220 * 6)
    sim = simulate(d, [case], dist, period=220, saturate=False)
    n = sim.recorded["pes"].shape[1]
    cl = d.closed_loop(discretize(case.vcm, built.dt), discretize(case.pzt, built.dt))
    U = np.vstack([dist.force_A[:n], dist.output_track[:n], dist.noise_track[:n]])
    y = control.forced_response(cl, U=U).outputs
    for row, key in ((0, "pes"), (1, "pzt"), (2, "uv"), (3, "um")):
        ref = y[row]
        err = np.max(np.abs(ref - sim.recorded[key][0])) / np.max(np.abs(ref))
        assert err < 1e-9, f"{key}: engine differs from forced_response by {err:.2e} (relative)"


def test_streaming_metrics_match_recorded_series(built):
    d = built.candidates["dual_stage_rdob"]
    dist = generate(DisturbanceModel(seed=3), built.dt, 220 * 30)
    sim = simulate(d, [built.cases[0]], dist, period=220, saturate=False)
    m = case_metrics(sim)[0]
    k0 = 264
    pes = sim.recorded["pes"][0][k0:]
    pzt = sim.recorded["pzt"][0][k0:]
    r = metrics_from_series(pes, pzt, 220)
    for k in ("nrpe_3sigma_pct", "rpe_pp_pct", "tpe_pp_pct", "pes_3sigma_pct", "pzt_stroke_peak_pct", "pzt_stroke_3sigma_pct"):
        assert getattr(m, k) == pytest.approx(getattr(r, k), rel=1e-9), k


def test_nrpe_spectral_agrees_with_time_domain(built):
    d = built.candidates["dual_stage_rdob"]
    case = built.cases[0]
    model = DisturbanceModel(sources=("sensor_noise", "force", "flutter"), seed=11)
    dist = generate(model, built.dt, 220 * 400)
    sim = simulate(d, [case], dist, period=220, saturate=False)
    nrpe_time = case_metrics(sim)[0].nrpe_3sigma_pct
    cl = d.closed_loop(discretize(case.vcm, built.dt), discretize(case.pzt, built.dt))
    f = variance_grid(built.dt, 220)
    H = freqresp(cl, f)  # (n_f, 4 outputs, 3 inputs)
    var = nrro_variance(f, H[:, 0, 0], H[:, 0, 1], H[:, 0, 2], model, built.dt)
    nrpe_spec = 100 * 3 * np.sqrt(var["total"])
    assert nrpe_spec == pytest.approx(nrpe_time, rel=0.05), f"spectral {nrpe_spec:.3f} vs time {nrpe_time:.3f} %TP"


def test_unstable_case_is_reported_not_simulated(built):
    from validation.study import evaluate_candidate

    d = built.candidates["dual_stage_rdob"]
    dist = generate(DisturbanceModel(seed=1), built.dt, 220 * 6)
    from dataclasses import replace

    wild = replace(built.cases[0], label="wild", vcm=replace(built.cases[0].vcm, loop_gain=50.0))
    ev = evaluate_candidate("x", d, (built.cases[0], wild), dist, period=220, stroke_limit_track=0.197, saturate=True)
    assert ev.unstable_cases == ["wild"]
    assert set(ev.metrics) == {built.cases[0].label}
    assert all(np.isfinite(v) for v in ev.metrics[built.cases[0].label].as_dict().values())
