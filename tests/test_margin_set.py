"""Margins over a plant set as one call (design.margin_set), held to the one-loop margin
code (design.margins) on every case of the seed design's 54-case set, and its fast
responses to python-control's (SLICOT) evaluation."""

from __future__ import annotations

from dataclasses import replace

import control
import numpy as np
import pytest

from dualservo.build import build
from dualservo.design.lti import freqresp
from dualservo.design.margin_set import (
    DiscreteResponse,
    MarginRequirement,
    controller_responses,
    margin_set,
    siso_response,
    zoh_response,
)
from dualservo.design.margins import margins
from dualservo.design.plants import ModalPlant, Mode, StatePlant, continuous_ss, discretize
from dualservo.problem import load_problem, parse_problem

from .conftest import ROOT
from .test_any_drive import written_drive_doc
from .test_ieej2022 import _drive_problem


@pytest.fixture(scope="module")
def seed_set():
    """The robust reconstruction of the report's design (both RDOBs) on the Ver.2 set."""
    b = build(load_problem(ROOT / "problems" / "seed_cases.toml"))
    return b, b.candidates["dual_stage_rdob"]


@pytest.fixture(scope="module")
def seed_margins(seed_set):
    b, d = seed_set
    return margin_set(d, b.cases, b.dt)


def _band(dt: float, poles: np.ndarray) -> np.ndarray:
    """Log and linear points to Nyquist and points across every lightly damped pole."""
    nyq = 0.5 / dt
    f = [np.logspace(0, np.log10(nyq), 400), np.linspace(1, nyq, 400)]
    p = poles[(np.abs(poles) > 0.9) & (np.imag(poles) > 0)]
    f0 = np.angle(p) / (2 * np.pi * dt)
    bw = (1 - np.abs(p)) / (2 * np.pi * dt)
    f.append((f0[:, None] + bw[:, None] * np.linspace(-4, 4, 17)[None]).ravel())
    f = np.concatenate(f)
    return np.unique(f[(f > 0) & (f <= nyq)])


def _relerr(got: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.abs(got - ref) / np.abs(ref)))


def test_zoh_response_is_the_discretised_plant(seed_set, tmp_path):
    """Every distinct plant of the seed set (integer delay), and the 12-mode drive of
    test_any_drive (fractional VCM delay, a PZT without static term)."""
    b, _ = seed_set
    other = build(parse_problem(written_drive_doc(tmp_path)))
    plants = {replace(c.vcm, loop_gain=1.0) for c in b.cases} | {b.pzt_plant}
    plants |= {other.vcm_plant, other.pzt_plant}
    for plant, dt in [(p, b.dt) for p in plants - {other.vcm_plant, other.pzt_plant}] + [
            (other.vcm_plant, other.dt), (other.pzt_plant, other.dt)]:
        sys = discretize(plant, dt)
        f = _band(dt, np.linalg.eigvals(np.asarray(sys.A)))
        err = _relerr(zoh_response(plant, dt)(f), freqresp(sys, f))
        assert err < 1e-9, f"{plant.modes[0]} ...: ZOH response off by {err:.2e} relative"
    assert len(plants) == 18 + 1 + 2  # the 18 Ver.2 VCM models, the PZT, the other drive's two


def test_state_space_and_multirate_plants_take_the_discretised_model(seed_set):
    """A plant without modal blocks (the seed's VCM as a StatePlant) and a multirate
    input (the IEEJ 2022 drive's, lifted to the PES rate): the response is that of the
    model discretize forms, and the StatePlant's is the modal plant's."""
    b, _ = seed_set
    A, B, C, D = continuous_ss(b.vcm_plant)
    state = StatePlant(*(tuple(map(tuple, np.atleast_2d(m))) for m in (A, B, C, D)),
                       input_delay_s=b.vcm_plant.input_delay_s)
    ieej = build(parse_problem(_drive_problem(), "ieej.toml"), "ieej.toml")
    assert ieej.vcm_plant.multirate is not None
    for plant, dt in [(state, b.dt), (ieej.vcm_plant, ieej.dt), (ieej.pzt_plant, ieej.dt)]:
        r = zoh_response(plant, dt)
        assert isinstance(r, DiscreteResponse)
        sys = discretize(plant, dt)
        f = _band(dt, r.poles())
        assert _relerr(r(f), freqresp(sys, f)) < 1e-9
    f = _band(b.dt, zoh_response(b.vcm_plant, b.dt).poles())
    assert _relerr(zoh_response(state, b.dt)(f), zoh_response(b.vcm_plant, b.dt)(f)) < 1e-9


def test_loop_gain_is_a_scalar_on_the_response(seed_set):
    b, _ = seed_set
    f = np.linspace(10, 13000, 50)
    p = b.cases[0].vcm
    assert np.allclose(zoh_response(replace(p, loop_gain=1.1), b.dt)(f), 1.1 * zoh_response(p, b.dt)(f),
                       rtol=1e-14, atol=0)


def test_siso_response_on_controllers_and_a_jordan_block(seed_set):
    b, d = seed_set
    ctl = d.vcm
    integ = control.ss([[1.0, b.dt], [0.0, 1.0]], [[0.0], [1.0]], [[1.0, 0.0]], [[0.0]], b.dt)  # a Jordan block at 1
    assert siso_response(integ).method == "hessenberg"
    # the cheap-control LQG block (eigenvector condition ~3e7): pole-residue to its check (1e-8), Hessenberg
    # when asked for more
    assert siso_response(ctl.ltr.controller).method == "pole_residue"
    assert siso_response(ctl.ltr.controller, rtol=1e-10).method == "hessenberg"
    # the DOB's P_n^-1 has a double zero at z = 1 (0.186 (z - 1)^2 / z^2): at 1 Hz its
    # realisation's rounding alone moves it 3e-9 (SLICOT's value is 6e-9 from the exact)
    for sys, tol in ((ctl.ltr.controller, 1e-8), (ctl.ss(), 1e-8), (d.bare_controller("pzt"), 1e-8), (integ, 1e-9),
                     (d.vcm_dob.inverse, 2e-8)):
        f = _band(b.dt, np.linalg.eigvals(np.asarray(sys.A)))
        err = _relerr(siso_response(sys)(f), freqresp(sys, f))
        assert err < tol, f"{sys.nstates}-state system off by {err:.2e} relative"
    f = np.linspace(1, 13000, 3000)
    cr, ref = controller_responses(d)(f), d.responses(f)
    for key in ("cv", "cm", "pm_hat"):
        assert _relerr(cr[key], ref[key]) < 1e-8, key


def _fast_loops(design, case, dt):
    """Each loop of ``case`` as a function of frequency, from the fast responses
    (held to python-control's above); each evaluates only what its loop needs."""
    ctrl = controller_responses(design)
    pv, pm = zoh_response(case.vcm, dt), zoh_response(case.pzt, dt)
    funs = {
        "vcm": lambda f: ctrl.vcm(f) * pv(f),
        "pzt": lambda f: ctrl.pzt(f) * pm(f),
        "pes": lambda f: ctrl.vcm(f) * pv(f) * (1 + ctrl.pm_hat(f) * ctrl.pzt(f)) + ctrl.pzt(f) * pm(f),
    }
    return funs.__getitem__


def _same_crossings(got, ref, what: str) -> None:
    """Every crossing ``ref`` finds is in ``got`` (frequency within 1e-6 Hz, margin within
    1e-6); a crossing only ``got`` finds (its grid is finer) is listed by the caller."""
    for kind in ("gain_crossings", "phase_crossings"):
        gx = getattr(got, kind)
        for c in getattr(ref, kind):
            near = [x for x in gx if abs(x.freq_hz - c.freq_hz) < 1e-6]
            assert near, f"{what}: {kind} at {c.freq_hz:.6f} Hz ({c.margin:+.4f}) not found"
            assert near[0].margin == pytest.approx(c.margin, abs=1e-6), f"{what}: {kind} at {c.freq_hz:.3f} Hz"


def test_every_case_agrees_with_design_margins(seed_set, seed_margins):
    """design.margins.margins on each case's own grid (the per-case search of
    DualStageDesign.margins, Brent on the exact loop) against the one call: the VCM loop
    on all 54 cases, the PZT loop on its three distinct cases (the set varies the PZT by
    the loop gain alone), the loop broken at the PES on the nominal and every model at
    loop gain 1.1 (where the thin margins are); every crossing, and the margins reported."""
    b, d = seed_set
    checks = [(k, "vcm") for k in range(len(b.cases))]
    checks += [(k, "pzt") for k, c in enumerate(b.cases) if c.meta["model"] == 1]
    checks += [(k, "pes") for k, c in enumerate(b.cases) if k == 0 or c.meta["loop_gain"] == 1.1]
    assert len(checks) == 54 + 3 + 19
    extra = 0
    for k, name in checks:
        case = b.cases[k]
        pv, pm = discretize(case.vcm, b.dt), discretize(case.pzt, b.dt)
        ref = margins(_fast_loops(d, case, b.dt)(name), dt=b.dt, grid_hz=d.margin_grid_hz(pv, pm))
        got = seed_margins.cases[k]
        assert got.label == case.label
        g = got.loops[name]
        _same_crossings(g, ref, f"{case.label} {name}")
        extra += len(g.gain_crossings) + len(g.phase_crossings) - len(ref.gain_crossings) - len(ref.phase_crossings)
        for key, value in ref.as_dict().items():
            assert g.as_dict()[key] == pytest.approx(value, abs=1e-6, nan_ok=True), f"{case.label} {name} {key}"
    # the common grid resolves every case's poles: it finds no fewer crossings
    assert extra >= 0


@pytest.mark.parametrize("label", ["model01_gain1.00", "model10_gain1.10", "model12_gain1.10"])
def test_agrees_with_the_python_control_loop_margins(seed_set, seed_margins, label):
    """The nominal and the two thinnest cases against DualStageDesign.margins itself
    (python-control's responses at every grid point and Brent iterate)."""
    b, d = seed_set
    case = next(c for c in b.cases if c.label == label)
    mv, mm = d.margins(discretize(case.vcm, b.dt), discretize(case.pzt, b.dt))
    got = seed_margins.case(label)
    for name, ref in (("vcm", mv), ("pzt", mm)):
        _same_crossings(got.loops[name], ref, f"{label} {name}")
        for key, value in ref.as_dict().items():
            assert got.loops[name].as_dict()[key] == pytest.approx(value, abs=1e-6), f"{label} {name} {key}"


def test_worst_margins_and_the_requirement(seed_margins):
    w = seed_margins.worst_margins()
    assert set(w) == {"vcm", "pzt", "pes"}
    assert set(w["vcm"]) == {"gain_margin_db", "gain_margin_hz", "phase_margin_deg", "phase_margin_hz",
                             "gain_margin_case", "phase_margin_case"}
    # the finding: the thinnest cases keep 0.5 dB of VCM gain margin at the 4.1 kHz mode
    assert w["vcm"]["gain_margin_db"] == pytest.approx(0.48, abs=0.01)
    assert w["vcm"]["gain_margin_case"].endswith("gain1.10")
    assert 4050 < w["vcm"]["gain_margin_hz"] < 4150
    bad = seed_margins.violations(MarginRequirement(4.0, 30.0))
    assert any(v.case == w["vcm"]["gain_margin_case"] and v.loop == "vcm" and v.kind == "gain" for v in bad)
    assert all(abs(v.margin) < (4.0 if v.kind == "gain" else 30.0) for v in bad)
    short = seed_margins.shortfall(MarginRequirement(4.0, 30.0))
    assert short["gain_margin_db"] == pytest.approx(min(abs(w[x]["gain_margin_db"]) for x in w) - 4.0)
    loose = seed_margins.violations(MarginRequirement(0.1, 1.0))
    assert not loose, [str(v) for v in loose]


def test_single_stage_reads_the_vcm_loop_at_the_pes(seed_set):
    b, _ = seed_set
    d = b.candidates["single_stage_rdob"]
    ms = margin_set(d, b.cases[:3], b.dt)
    assert set(ms.loops) == {"vcm", "pes"}
    for c in ms.cases:
        assert c.loops["vcm"] == c.loops["pes"]
    ref, _ = d.margins(discretize(b.cases[1].vcm, b.dt), None)
    for key, value in ref.as_dict().items():
        assert ms.cases[1].loops["vcm"].as_dict()[key] == pytest.approx(value, abs=1e-6), key


def test_a_loop_with_a_closed_form_crossover(dt):
    """An integrator VCM ``k T z/(z - 1)`` on a pure-gain plant: the gain crossover at
    ``2/T asin(k T/2)`` with phase margin ``90 + w T/2`` deg (as tests/test_margins)."""
    from dualservo.design.dualstage import DualStageDesign
    from dualservo.design.plants import PlantCase

    k = 2000.0
    loop = control.ss([[1.0]], [[1.0]], [[k * dt]], [[k * dt]], dt)

    class Fixed:  # a controller given as a system (not a LoopController)
        def ss(self):
            return loop

    plant = ModalPlant("static", 1.0, (Mode(1e9, 1.0, 0.0),))  # a static unit gain; its mode is off band
    design = DualStageDesign(dt, Fixed())  # type: ignore[arg-type]
    ms = margin_set(design, [PlantCase("unit", plant)], dt)
    wc = 2 / dt * np.arcsin(k * dt / 2)
    m = ms.cases[0].loops["vcm"]
    assert m.phase_margin_hz == pytest.approx(wc / (2 * np.pi), rel=1e-8)
    assert m.phase_margin_deg == pytest.approx(90 + np.degrees(wc * dt / 2), rel=1e-6)
    assert np.isnan(m.gain_margin_db)


def test_bad_input(seed_set):
    b, d = seed_set
    with pytest.raises(ValueError, match="sample time"):
        margin_set(d, b.cases, b.dt * 2)
    with pytest.raises(ValueError, match="at least one"):
        margin_set(d, [], b.dt)
    with pytest.raises(ValueError, match="PZT model"):
        margin_set(d, [replace(b.cases[0], pzt=None)], b.dt)
