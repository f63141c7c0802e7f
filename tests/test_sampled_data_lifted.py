"""validation.sampled_data_lifted: the IEEJ protocol's lifted model against the
simulation it models (the same noise, sample for sample), its frequency-domain figures
against its Lyapunov figures, its prediction against the benchmark's time-domain
figure, and the H2 limits against a controller they must bound."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dualservo.design.multirate import lift
from dualservo.design.plants import continuous_ss
from dualservo.pipeline import check_problem
from dualservo.validation.sampled_data import (
    generate_subsampled,
    intersample_outputs,
    modal_response,
    simulate_sampled_data,
    uniform_noise,
)
from dualservo.validation.sampled_data_lifted import (
    UNIFORM_VARIANCE,
    controller_from_pes,
    lifted_plant,
    lifted_responses,
    predicted_figures,
    sampled_data_h2_limits,
)

EXAMPLE = Path(__file__).resolve().parents[1] / "problems" / "ieej2022_example.toml"


@pytest.fixture(scope="module")
def built():
    return check_problem(EXAMPLE)


def test_lifted_plant_is_the_simulations_model(built):
    """Open loop, the same controller outputs and the same noise draws: the lifted model's
    head position and PZT displacement at every sub-step are those the simulation forms
    from its pieces (the VCM's response to the rotational vibration, the fan modes, the
    lifted plants' replay), to 1e-9 of their peak."""
    model = replace(built.disturbances, duration_s=0.01, transient_s=0.0, window_revolutions=1)
    case, dt, M = built.cases[0], built.dt, model.steps_per_sample
    dist = generate_subsampled(model, dt, 420)
    n = 300
    rng = np.random.default_rng(7)
    u = rng.standard_normal((n, 2)) * np.array([1e-3, 1e-9])  # VCM [unit], PZT [unit]: similar displacements
    h = dt / M
    d_open = modal_response(replace(case.vcm, multirate=None), dist.vcm_input, h) + dist.head_position_track
    yv = intersample_outputs(lift(*continuous_ss(case.vcm)[:3], dt, case.vcm.multirate, outputs_per_period=M), u[:, 0])
    yp = intersample_outputs(lift(*continuous_ss(case.pzt)[:3], dt, case.pzt.multirate, outputs_per_period=M), u[:, 1])
    direct_head = (yv + yp + d_open[:n * M]).reshape(n, M)
    direct_pzt = yp.reshape(n, M)
    lp = lifted_plant(case, model, dt)
    # the noise of period k, ordered (sub-step, source), scaled to unit variance
    draws = np.stack([uniform_noise(s.noise.seed, dist.vcm_input.size) for s in model.sources], axis=1)
    w = (draws[:n * M] / np.sqrt(UNIFORM_VARIANCE)).reshape(n, M * len(model.sources))
    s = np.zeros(lp.A.shape[0])
    head, pzt = np.empty((n, M)), np.empty((n, M))
    for k in range(n):
        head[k] = lp.Cz @ s + lp.Dzu @ u[k] + lp.Dzw @ w[k]
        pzt[k] = lp.Cp @ s + lp.Dpu @ u[k]
        s = lp.A @ s + lp.B @ u[k] + lp.G @ w[k]
    err_head = np.max(np.abs(head - direct_head)) / np.max(np.abs(direct_head))
    err_pzt = np.max(np.abs(pzt - direct_pzt)) / np.max(np.abs(direct_pzt))
    assert err_head < 1e-9, f"head position off by {err_head:.2e} of its peak"
    assert err_pzt < 1e-9, f"PZT displacement off by {err_pzt:.2e} of its peak"


@pytest.mark.parametrize("name", ["ieej2022_example", "lqg_ltr"])
def test_closed_loop_lifted_model_is_the_simulation(built, name):
    """Closed loop, the same noise draws: the lifted T_s-periodic model closed by the
    candidate's PES-rate controller (``controller_from_pes``: the parallel structure of the
    example, the decoupled one of the framework's design) against `dualservo run`'s
    simulation (the engine at T_s on the lifted plants, the disturbances at T_s/20), the
    head position at the PES instants, both controller outputs and the PZT displacement,
    sample by sample over 0.02 s (924 PES samples), to 1e-9 of their peak. The RRO is
    off (the lifted model has no PES-only input)."""
    model = replace(built.disturbances, duration_s=0.02, transient_s=0.0, window_revolutions=2,
                    pes_sequence_track=())
    design, case, dt, M = built.candidates[name], built.cases[0], built.dt, model.steps_per_sample
    dist = generate_subsampled(model, dt, 420)
    rec = simulate_sampled_data(design, case, dist, period=420).recorded
    lp = lifted_plant(case, model, dt)
    K = controller_from_pes(design)  # input the head position at k T_s (the PES without the RRO)
    Ak, Bk, Ck, Dk = (np.atleast_2d(np.asarray(m, float)) for m in (K.A, K.B, K.C, K.D))
    n = rec["pes"].size
    draws = np.stack([uniform_noise(s.noise.seed, dist.vcm_input.size) for s in model.sources], axis=1)
    w = (draws[:n * M] / np.sqrt(UNIFORM_VARIANCE)).reshape(n, M * len(model.sources))
    s, xk = np.zeros(lp.A.shape[0]), np.zeros(Ak.shape[0])
    out = {k: np.empty(n) for k in ("pes", "uv", "um", "pzt")}
    for k in range(n):
        y = float((lp.C @ s)[0])
        u = Ck @ xk + Dk[:, 0] * y
        out["pes"][k], out["uv"][k], out["um"][k] = y, u[0], u[1]
        out["pzt"][k] = float(lp.Cp[0] @ s + lp.Dpu[0] @ u)
        xk = Ak @ xk + Bk[:, 0] * y
        s = lp.A @ s + lp.B @ u + lp.G @ w[k]
    for key, x in out.items():
        err = np.max(np.abs(x - rec[key])) / np.max(np.abs(rec[key]))
        assert err < 1e-9, f"{key} off by {err:.2e} of its peak"


def test_prediction_is_the_benchmark_figure_within_the_windows_spread(built):
    """The example controller on case 1, the RRO off: the Lyapunov prediction (stationary,
    NRRO) against the time-domain figure over the benchmark's 1.0 s window, within 3 %
    (a second's sample variance of these narrow-band processes spreads by about that)."""
    model = replace(built.disturbances, pes_sequence_track=())
    design = built.candidates["ieej2022_example"]
    pred = predicted_figures(design, built.cases[0], model, built.dt)
    run = simulate_sampled_data(design, built.cases[0], generate_subsampled(model, built.dt, 420), period=420)
    ratio = pred.head_position_3sigma / run.figures.head_position_3sigma
    assert abs(ratio - 1) < 0.03, f"predicted {100 * pred.head_position_3sigma:.3f} %TP, simulated " \
                                  f"{100 * run.figures.head_position_3sigma:.3f} %TP"
    assert abs(pred.pzt_3sigma / run.figures.pzt_3sigma - 1) < 0.03
    assert pred.spectral_radius < 1


def test_frequency_domain_figures_are_the_lyapunov_figures(built):
    """LiftedResponses.figures (no closed loop formed) against the Lyapunov solution, on a
    drive with two well-damped sources so that a coarse grid resolves them."""
    full = built.disturbances
    model = replace(full, sources=tuple(s for s in full.sources if s.name in ("rotational_vibration", "fan_5850")),
                    pes_sequence_track=())
    design = built.candidates["ieej2022_example"]
    nyq = 0.5 / built.dt
    f = np.unique(np.concatenate([np.geomspace(0.5, nyq, 600), np.linspace(5000, 7000, 200),
                                  np.linspace(10, nyq, 600)[:-1]]))
    lr = lifted_responses(built.cases[0], model, built.dt, 420, f)
    a = lr.figures(design)
    b = predicted_figures(design, built.cases[0], model, built.dt)
    for name in ("head_position_3sigma", "head_position_3sigma_pes", "pzt_3sigma"):
        x, y = getattr(a, name), getattr(b, name)
        assert abs(x / y - 1) < 2e-3, f"{name}: frequency domain {x:.6g}, Lyapunov {y:.6g}"


def test_h2_limits_bound_the_example_and_settle(built):
    model = replace(built.disturbances, pes_sequence_track=())
    lim = sampled_data_h2_limits(built.cases[0], model, built.dt)
    ex = predicted_figures(built.candidates["ieej2022_example"], built.cases[0], model, built.dt)
    assert lim["head_position"].three_sigma_pct < 100 * ex.head_position_3sigma
    assert lim["pes_instants"].three_sigma_pct < 100 * ex.head_position_3sigma_pes
    for name, x in lim.items():
        v = [var for _, var in x.history]
        assert len(v) >= 2 and abs(v[-1] / v[-2] - 1) < 1e-2, (name, x.history)
