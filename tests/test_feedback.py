"""The MIMO discrete LQG (design.feedback): the H2 limit as its cheap limit, the
decoupled split's identities, the exact variance, balanced truncation and its bound,
the harmonics' internal models; and the weights' optimisation (design.feedback_tuning)
holding its constraints at the point it returns, checked by independent code."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from dualservo.design.errors import DesignError
from dualservo.design.feedback import (
    ControlWeight,
    LqgWeights,
    balanced_truncation,
    closed_loop_variance,
    decoupled_controllers,
    mimo_lqg,
    with_harmonics,
)
from dualservo.design.feedback_tuning import TuningSpec, closed_loop_radius, predict, tune
from dualservo.design.h2 import h2_limit
from dualservo.design.lti import freqresp
from dualservo.design.margin_set import MarginRequirement, plant_set_responses
from dualservo.design.plants import discretize
from dualservo.feedback import prediction_data, start_weights
from dualservo.pipeline import check_problem
from dualservo.validation.stability import case_stability

from .conftest import ROOT


@pytest.fixture(scope="module")
def built():
    return check_problem(ROOT / "problems" / "redesign_feedback.toml")


@pytest.fixture(scope="module")
def data(built):
    return prediction_data(built)


@pytest.fixture(scope="module")
def start(built, data):
    w = start_weights(built)
    return w, mimo_lqg(data.design_plant, w, built.dt)


def test_cheap_lqg_reaches_the_h2_limit(data, built):
    """Vanishing control weights and the true noise: the LQG is the H2-optimal
    controller, its exact variance the H2 limit of design.h2 (to its continuation's
    tolerance)."""
    lim = h2_limit(data.design_plant)
    lqg = mimo_lqg(data.design_plant, LqgWeights(1e-8, 1e-10, 1.0), built.dt)
    v = closed_loop_variance(data.design_plant, lqg.controller)
    assert v.spectral_radius < 1
    assert v.pes == pytest.approx(lim.variance, rel=1e-3), (v.pes_3sigma_pct, lim.three_sigma_pct)
    assert v.pes >= lim.variance * (1 - 1e-4)  # the limit is a lower bound


def test_the_decoupled_split_is_the_mimo_controller(start, built):
    """``C_v (e + P_m_hat C_m e) = K_v e`` and ``C_m = K_m``: eq. (7) is ``K_v P_v + K_m P_m``."""
    _, lqg = start
    cv, cm = decoupled_controllers(lqg.controller, built.pzt_nominal)
    f = np.linspace(10, 13000, 400)
    K = freqresp(lqg.controller, f)
    ph = freqresp(built.pzt_nominal, f)
    kv, km = K[:, 0, 0], K[:, 1, 0]
    assert np.allclose(freqresp(cm, f), km, rtol=1e-9)
    assert np.allclose(freqresp(cv, f) * (1 + ph * km), kv, rtol=1e-7)


def test_closed_loop_variance_is_the_lyapunov_of_design_h2(data):
    """The filter-form LQG of design.h2 (its own closed loop) against this module's
    generic closed loop of the same controller."""
    from dualservo.design.h2 import lqg_closed_loop_variance

    # two Lyapunov solves of ~70 states with poles at radius 0.9987: they agree to a few
    # parts in 1e6 at every rho tried (1e-1 .. 1e-6), the rounding of either
    for rho in (1e-2, 1e-6):
        lqg = mimo_lqg(data.design_plant, LqgWeights(rho, rho, 1.0), data.dt)
        assert closed_loop_variance(data.design_plant, lqg.controller).pes == pytest.approx(
            lqg_closed_loop_variance(data.design_plant, rho), rel=1e-5)


def test_balanced_truncation_bound_and_full_order(start, built):
    _, lqg = start
    k = lqg.controller
    n = k.nstates
    full = balanced_truncation(k, n)
    f = np.linspace(1, 13199, 3000)
    assert np.allclose(freqresp(full.system, f), freqresp(k, f), rtol=1e-6, atol=1e-9 * np.max(np.abs(freqresp(k, f))))
    red = balanced_truncation(k, n - 8)
    err = np.max(np.abs(freqresp(red.system, f) - freqresp(k, f)))
    assert err <= red.error_bound * (1 + 1e-6) + 1e-12, (err, red.error_bound)
    assert np.all(np.diff(red.hankel) <= 1e-12)  # Hankel singular values, largest first
    with pytest.raises(DesignError, match="order"):
        balanced_truncation(k, n + 1)


def test_a_modelled_harmonic_is_a_notch_of_s(data, built):
    """The Kalman filter's model of the RRO line at harmonic 85 makes a notch of |S|
    there on the nominal plant: a narrow-band process, not a pure sinusoid, so the
    notch is as deep as its power over the sensor noise allows (-14.5 dB here), not
    infinite."""
    w = LqgWeights(1e-2, 1e-4, 2.0)
    k = 84
    fk = data.harmonics_hz[k]
    plain = mimo_lqg(data.design_plant, w, built.dt)
    model = mimo_lqg(with_harmonics(data.design_plant, data.harmonics_hz[[k]], data.rro_power[[k]], built.dt),
                     w, built.dt)
    s = []
    for lqg in (plain, model):
        d = replace(data, vcm_dob=None, pzt_dob=None).design(lqg)
        s.append(abs(plant_set_responses(d, built.cases[:1], built.dt, np.array([fk])).sensitivity[0, 0]))
    assert s[0] > 0.8 and s[1] < 0.25 * s[0], s


def test_weights_validate():
    with pytest.raises(DesignError, match="rho_vcm"):
        LqgWeights(0.0, 1e-4)
    with pytest.raises(DesignError, match="control weight"):
        ControlWeight("vcm", "notch", 7000.0, 1.0)  # type: ignore[arg-type]


def test_the_tuned_point_holds_its_constraints(built, data, start):
    """A short optimisation on the nominal and the model-10/18 cases at loop gain 1.1
    (where the margins are thinnest): the point returned meets the margins at every
    crossing by the one-loop margin code, is stable on every case by the closed loop's
    eigenvalues (RDOB combs included), and its objective is no worse than the start's."""
    w, _ = start
    thin = (10, 18)
    keep = [0] + [k for k, c in enumerate(built.cases) if c.meta["loop_gain"] == 1.1 and c.meta["model"] in thin]
    sub = replace(data, cases=tuple(built.cases[k] for k in keep), _cache={})
    spec = TuningSpec(("noise_inflation", "shaping[1]"), (0.0, -3.0), (0.6, 1.0), MarginRequirement(4.0, 30.0),
                      built.problem.validation.stroke_limit_track, max_evaluations=5)
    res = tune(w, sub, spec)
    best = res.best
    assert res.feasible and best.feasible, best.constraints
    assert best.objective <= res.start.objective or not res.start.feasible
    d = best.design
    for case in sub.cases:
        pv, pm = discretize(case.vcm, built.dt), discretize(case.pzt, built.dt)
        ref_v, ref_m = d.margins(pv, pm)
        for name, ref in (("vcm", ref_v), ("pzt", ref_m)):
            for c in ref.phase_crossings:
                assert abs(c.margin) >= 4.0 - 1e-6, (case.label, name, c)
            for c in ref.gain_crossings:
                assert abs(c.margin) >= 30.0 - 1e-6, (case.label, name, c)
        assert case_stability(d, case, built.dt).stable, case.label
    # the stability constraint read the closed loops without the combs: the same as the judge's without them
    radius = closed_loop_radius(sub.discrete_plants(), best.lqg.controller)
    assert np.allclose(radius, best.spectral_radius)


def test_prediction_matches_the_exact_variance_without_rdobs(data, start):
    """The grid prediction of the NRRO variance (no RDOBs) against the Lyapunov equation
    of the closed loop, on the nominal plant."""
    _, lqg = start
    d = replace(data, vcm_dob=None, pzt_dob=None).design(lqg)
    nominal = replace(data, cases=data.cases[:1], _cache={})
    _, nrro, _ = predict(d, nominal)
    exact = closed_loop_variance(data.design_plant, lqg.controller).pes
    assert nrro[0] == pytest.approx(exact, rel=2e-4)


def test_bad_start_is_an_error(data, built):
    spec = TuningSpec(("rho_vcm",), (-3.0,), (-1.0,))
    with pytest.raises(DesignError, match="outside the bounds"):
        tune(LqgWeights(1.0, 1e-4), data, spec)
    with pytest.raises(DesignError, match="unknown LQG variable"):
        tune(LqgWeights(1e-2, 1e-4), data, TuningSpec(("rho_x",), (0.0,), (1.0,)))


def test_an_infeasible_specification_is_bad_input(tmp_path):
    """Margins no point can meet: exit 2, the constraints short and a case named, nothing
    written."""
    import tomli_w

    from dualservo.pipeline import run_problem
    from dualservo.problem import read_problem_data

    data = read_problem_data(ROOT / "problems" / "redesign_feedback.toml")
    data["plant_set"] = {"use": "nominal"}
    data["feedback"].update({"gain_margin_db": 30.0, "max_evaluations": 2, "reduction_orders": []})
    data["validation"]["revolutions"] = 4
    path = tmp_path / "infeasible.toml"
    path.write_bytes(tomli_w.dumps(data).encode())
    out = run_problem(path, tmp_path / "out", quantisation=False)
    assert out.status == 2, out
    assert len(out.errors) == 1 and "feedback.optimise" in out.errors[0], out.errors
    assert "gain_margin_db short by" in out.errors[0] and "model01_gain1.00" in out.errors[0], out.errors
    assert not (tmp_path / "out" / "infeasible").exists()
