"""result.json's ``worst_margins`` and ``flags`` (validation.margin_checks): the
prediction against the exact variance, each flag raised when (and only when) its
condition holds, and both keys in a run's result.json in CONTRACT's shape."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dualservo.build import build
from dualservo.design.feedback import LqgWeights, closed_loop_variance, mimo_lqg
from dualservo.design.plants import discretize
from dualservo.pipeline import run_problem
from dualservo.problem import load_problem
from dualservo.validation.bounds import benchmark_generalized_plant, nrro_h2_limit
from dualservo.validation.margin_checks import (
    PREDICTION_TOLERANCE,
    SEED_SCATTER_PCT,
    case_h2_limits,
    predicted_nrpe,
    prediction_flags,
)

from .conftest import ROOT
from .test_any_drive import _crossover_gain, _write, written_drive_doc

W_KEYS = {"gain_margin_db", "gain_margin_hz", "phase_margin_deg", "phase_margin_hz", "gain_margin_case",
          "phase_margin_case"}


@pytest.fixture(scope="module")
def seed():
    b = build(load_problem(ROOT / "problems" / "seed_cases.toml"))
    return b, b.disturbances


def test_prediction_is_the_exact_variance(seed):
    """A MIMO LQG without RDOBs: the grid prediction against the Lyapunov equation."""
    b, model = seed
    pv, pm = discretize(b.vcm_plant, b.dt), discretize(b.pzt_plant, b.dt)
    gp = benchmark_generalized_plant(pv, pm, model)
    lqg = mimo_lqg(gp, LqgWeights(1e-2, 1e-4, 2.0), b.dt)
    from dualservo.design.dualstage import DualStageDesign
    from dualservo.design.feedback import DecoupledController

    d = DualStageDesign(b.dt, DecoupledController(lqg.controller, b.pzt_nominal, "vcm"),  # type: ignore[arg-type]
                        DecoupledController(lqg.controller, b.pzt_nominal, "pzt"), b.pzt_nominal)  # type: ignore[arg-type]
    pred = predicted_nrpe(d, b.cases[:1], b.dt, model, b.problem.timing.sectors)
    exact = closed_loop_variance(gp, lqg.controller).pes_3sigma_pct
    assert pred[0] == pytest.approx(exact, rel=2e-4)
    assert pred[0] >= nrro_h2_limit(pv, pm, model).three_sigma_pct  # no prediction below the limit


def test_nominal_limit_is_the_h2_limit(seed):
    b, model = seed
    lim = case_h2_limits(b.cases[:3], b.dt, model, dual=True)
    h2 = nrro_h2_limit(discretize(b.vcm_plant, b.dt), discretize(b.pzt_plant, b.dt), model)
    assert lim[0] == pytest.approx(h2.three_sigma_pct, rel=1e-12)
    assert np.all((lim > 5.0) & (lim < 6.5)), lim  # issue 12: 5.563-5.655 %TP over the 54 cases


def test_each_flag_when_and_only_when(seed):
    b, model = seed
    d = b.candidates["dual_stage_rdob"]
    cases = b.cases[:2]
    N = b.problem.timing.sectors
    pred = predicted_nrpe(d, cases, b.dt, model, N)
    low = np.full(2, 1.0)
    agree = {c.label: float(p) for c, p in zip(cases, pred)}
    assert prediction_flags(d, cases, b.dt, model, N, agree, low) == []
    off = {cases[0].label: float(pred[0] * (1 + 2 * PREDICTION_TOLERANCE))}
    flags = prediction_flags(d, cases, b.dt, model, N, off, low)
    assert len(flags) == 1 and flags[0].startswith(cases[0].label) and "misses the predicted" in flags[0]
    assert "not the grid" in flags[0]  # the finer grid does not close a 6 % gap
    high = np.array([pred[0] + 1.0, 1.0])
    flags = prediction_flags(d, cases, b.dt, model, N, agree, high)
    assert len(flags) == 1 and "below the case's H2 limit" in flags[0]
    # a simulation below the limit by more than the seed scatter
    below = {cases[1].label: float(pred[1])}
    lim = np.array([1.0, pred[1] + 2 * SEED_SCATTER_PCT])
    flags = prediction_flags(d, cases, b.dt, model, N, below, lim)
    assert any("seed scatter" in f for f in flags)


def test_result_json_carries_worst_margins_and_flags(tmp_path):
    """A short run of the 12-mode drive of test_any_drive: every candidate has both keys,
    in CONTRACT's shape."""
    doc = written_drive_doc(tmp_path)
    doc["design"]["vcm"]["gain"] = _crossover_gain(doc)
    path = _write(tmp_path, doc)
    out = run_problem(path, tmp_path / "out", jobs=1, quantisation=False)
    assert out.status in (0, 1), out.errors
    r = json.loads((tmp_path / "out" / "drive12" / "result.json").read_text())
    for c in r["candidates"]:
        assert set(c["worst_margins"]) == {"vcm", "pes"}, c["worst_margins"].keys()  # single stage
        for w in c["worst_margins"].values():
            assert set(w) == W_KEYS
        assert isinstance(c["flags"], list)
