"""Bring your own controller: a candidate's VCM and PZT feedback controllers given as
second-order sections, a transfer function or a state space, inline or from a .json,
.npz or .mat file, in place of the LQG/LTR recipe. The report's own controllers, given
back in each form, must make the same loops; a given baseline is judged, exported and
redesigned around like the recipe's; bad input is one keyed error."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import control
import numpy as np
import pytest
import scipy.io
import scipy.signal as sig
import tomli_w

from dualservo.build import build
from dualservo.design.fixed_point import firmware_blocks
from dualservo.design.given import GivenController, given_controller
from dualservo.design.lti import freqresp
from dualservo.design.passes import convex_redesign
from dualservo.design.plants import discretize
from dualservo.export import filters_document
from dualservo.pipeline import check_problem
from dualservo.problem import ProblemError, parse_problem, read_problem_data
from dualservo.redesign import redesign_inputs, redesign_settings
from dualservo.validation.quantised_loops import quantised_closed_loops
from dualservo.validation.study import make_disturbances

ROOT = Path(__file__).resolve().parents[1]
F_HZ = np.geomspace(10.0, 13000.0, 400)


def _doc() -> dict:
    """redesign_vcm_q on its nominal plant, reduced (fast), with the recipe's baseline."""
    data = read_problem_data(ROOT / "problems" / "redesign_vcm_q.toml")
    data["plant_set"] = {"use": "nominal", "loop_gains": [1.0]}
    data["redesign"].update({"loops": ["vcm"], "grid_log_points": 300, "grid_points_per_harmonic": 3,
                             "vcm_half_taps": 12, "pzt_half_taps": 20})
    data["validation"]["revolutions"] = 10
    return data


@pytest.fixture(scope="module")
def recipe():
    """The recipe's build, and its bare controllers C_v, C_m."""
    b = build(parse_problem(_doc()))
    base = b.candidates[b.baseline_name]
    return b, base.bare_controller("vcm"), base.bare_controller("pzt")


def _ss_spec(sys: control.StateSpace) -> dict:
    return {k: np.asarray(getattr(sys, k)).tolist() for k in "ABCD"}


def _tf_spec(sys: control.StateSpace) -> dict:
    num, den = sig.ss2tf(sys.A, sys.B, sys.C, sys.D)
    return {"num": np.ravel(num).tolist(), "den": np.ravel(den).tolist()}


def _sos_spec(sys: control.StateSpace) -> dict:
    z, p, k = sig.ss2zpk(sys.A, sys.B, sys.C, sys.D)
    sos = sig.zpk2sos(z, p, 1.0, pairing="nearest")
    return {"sos": sos.tolist(), "gain": float(k)}


def _with_given(data: dict, vcm: dict | None, pzt: dict | None, **extra) -> dict:
    out = json.loads(json.dumps(data))
    base = next(c for c in out["candidates"] if c.get("role") == "baseline")
    if vcm is not None:
        base["vcm_controller"] = vcm
    if pzt is not None:
        base["pzt_controller"] = pzt
    base.update(extra)
    return out


# rtol: ss is exact; tf and sos go through the poles and zeros of a 9th-order controller with
# poles near z = 1, whose conditioning (not the export) sets the agreement
@pytest.mark.parametrize("form, rtol", [("ss", 1e-12), ("tf", 1e-6), ("sos", 1e-7)])
def test_the_recipes_controllers_given_back_make_the_same_loops(recipe, form, rtol):
    b, cv, cm = recipe
    spec = {"ss": _ss_spec, "tf": _tf_spec, "sos": _sos_spec}[form]
    g = build(parse_problem(_with_given(_doc(), spec(cv), spec(cm))))
    ours, theirs = b.candidates[b.baseline_name], g.candidates[g.baseline_name]
    assert isinstance(theirs.vcm, GivenController) and theirs.vcm.form == form
    for which in ("vcm", "pzt"):
        np.testing.assert_allclose(freqresp(theirs.bare_controller(which), F_HZ),
                                   freqresp(ours.bare_controller(which), F_HZ), rtol=rtol)
    # the RDOBs on top, and the closed loop's poles on the full-order plant
    pv, pm = discretize(b.vcm_plant, b.dt), discretize(b.pzt_plant, b.dt)
    np.testing.assert_allclose(freqresp(theirs.vcm_controller(), F_HZ), freqresp(ours.vcm_controller(), F_HZ),
                               rtol=100 * rtol)
    mo, _ = ours.margins(pv, pm)
    mt, _ = theirs.margins(pv, pm)
    assert mt.gain_margin_db == pytest.approx(mo.gain_margin_db, abs=1e-4)
    assert mt.phase_margin_deg == pytest.approx(mo.phase_margin_deg, abs=1e-3)


def test_acts_on_pes_negates(recipe):
    b, cv, _ = recipe
    c = given_controller(dt=b.dt, acts_on="pes", **_ss_spec(-cv))
    np.testing.assert_allclose(freqresp(c.ss(), F_HZ), freqresp(cv, F_HZ), rtol=1e-12)


@pytest.mark.parametrize("suffix", [".npz", ".mat", ".json"])
def test_controllers_from_files(recipe, tmp_path, suffix):
    b, cv, cm = recipe
    arrays = {f"Cv_{k}": np.asarray(v) for k, v in _ss_spec(cv).items()}
    sos = _sos_spec(cm)
    arrays.update({"Cm_sos": np.asarray(sos["sos"]), "Cm_g": np.asarray([sos["gain"]]),
                   "Cm_dt_s": np.asarray([b.dt])})
    path = tmp_path / f"shipped{suffix}"
    if suffix == ".npz":
        np.savez(path, **arrays)
    elif suffix == ".mat":
        scipy.io.savemat(path, arrays)
    else:
        path.write_text(json.dumps({k: v.tolist() for k, v in arrays.items()}))
    doc = _with_given(_doc(), {"file": "shipped" + suffix, "prefix": "Cv_"},
                      {"file": "shipped" + suffix, "prefix": "Cm_"})
    toml = tmp_path / "given.toml"
    doc_no_extends = {k: v for k, v in doc.items() if k != "extends"}
    toml.write_bytes(tomli_w.dumps(doc_no_extends).encode())
    g = check_problem(toml)  # the file named relative to the TOML
    theirs = g.candidates[g.baseline_name]
    assert theirs.vcm.source == path.name and theirs.pzt.form == "sos"
    ours = b.candidates[b.baseline_name]
    for which in ("vcm", "pzt"):
        np.testing.assert_allclose(freqresp(theirs.bare_controller(which), F_HZ),
                                   freqresp(ours.bare_controller(which), F_HZ), rtol=1e-9)


def test_a_given_baseline_is_exported_and_redesigned_around(recipe):
    b, cv, cm = recipe
    g = build(parse_problem(_with_given(_doc(), _sos_spec(cv), _tf_spec(cm))))
    doc = filters_document(g)
    blocks = doc["candidates"][g.baseline_name]
    assert blocks["vcm_controller"]["realisation"] == "sos" and "vcm_controller_gain" in blocks
    assert blocks["pzt_controller"]["realisation"] == "tf" and "vcm_lqg" not in blocks
    fw, _ = firmware_blocks(doc)  # strict: every block reproduced by its sections
    assert "vcm_controller" in fw[g.baseline_name]
    # the convex Q redesign around it reaches what it reaches around the recipe's
    ours, _ = convex_redesign(redesign_inputs(b), redesign_settings(b.problem), b.candidates[b.baseline_name], "c")
    theirs, _ = convex_redesign(redesign_inputs(g), redesign_settings(g.problem), g.candidates[g.baseline_name], "c")
    h_ours, h_theirs = ours.vcm_dob.q_filter.h.fir, theirs.vcm_dob.q_filter.h.fir
    np.testing.assert_allclose(h_theirs, h_ours, atol=1e-5 * np.max(np.abs(h_ours)))


def test_parallel_structure_without_pm_hat(recipe):
    b, cv, cm = recipe
    g = build(parse_problem(_with_given(_doc(), _ss_spec(cv), _ss_spec(cm), pm_hat="none")))
    d = g.candidates[g.baseline_name]
    assert np.allclose(freqresp(d.pm_hat, F_HZ), 0.0)


BAD = [
    ({"vcm_controller": {"sos": [[1.0, 0.0, 0.0, 1.0, 0.5]]}}, "vcm_controller"),
    ({"vcm_controller": {"sos": [[1.0, 0.0, 0.0, 0.0, 0.5, 0.1]]}}, "vcm_controller"),
    ({"vcm_controller": {"num": [1.0, 0.5]}}, "vcm_controller"),
    ({"vcm_controller": {"num": [1.0], "den": [0.0, 1.0]}}, "vcm_controller"),
    ({"vcm_controller": {"A": [[0.5]], "B": [[1.0], [1.0]], "C": [[1.0]], "D": [[0.0]]}}, "vcm_controller"),
    ({"vcm_controller": {"num": [1.0], "den": [1.0, -0.5], "dt_s": 1e-4}}, "vcm_controller.dt_s"),
    ({"vcm_controller": {"file": "missing.npz"}}, "vcm_controller.file"),
    ({"vcm_controller": {"file": "x.npz", "num": [1.0], "den": [1.0]}}, "vcm_controller"),
    ({"vcm_controller": {"num": [1.0], "den": [1.0]}, "acts_on": "y"}, "acts_on"),
    ({"stages": "single", "pzt_controller": {"num": [1.0], "den": [1.0]}}, "pzt_controller"),
    ({"stages": "single", "pm_hat": "none"}, "pm_hat"),
]


@pytest.mark.parametrize("given, key", BAD)
def test_bad_controllers_are_one_keyed_error(tmp_path, given, key):
    doc = _doc()
    base = next(c for c in doc["candidates"] if c.get("role") == "baseline")
    if "acts_on" in given:
        given = {"vcm_controller": {**given["vcm_controller"], "acts_on": given["acts_on"]}}
    if given.get("stages") == "single":
        base.pop("pzt_rdob", None)
    base.update(given)
    (tmp_path / "x.npz").write_bytes(b"")
    toml = tmp_path / "bad.toml"
    toml.write_bytes(tomli_w.dumps({k: v for k, v in doc.items() if k != "extends"}).encode())
    with pytest.raises(ProblemError) as exc:
        check_problem(toml)
    keys = [k for k, _ in exc.value.errors]
    assert any(k.startswith(f"candidates.{base['name']}.{key}") or k.endswith(key) for k in keys), exc.value.errors


def test_a_replaced_design_forms_its_own_controllers(recipe):
    """dataclasses.replace gives the copy a cache of its own: without the RDOB its C_v is
    the bare controller, though the original had formed C_v,eq of eq. (29)."""
    b, cv, _ = recipe
    base = b.candidates[b.baseline_name]
    with_rdob = freqresp(base.vcm_controller(), F_HZ)
    bare = replace(base, vcm_dob=None)
    np.testing.assert_allclose(freqresp(bare.vcm_controller(), F_HZ), freqresp(cv, F_HZ), rtol=1e-12)
    assert not np.allclose(with_rdob, freqresp(cv, F_HZ), rtol=1e-3)


def test_a_given_baseline_is_simulated_quantised(recipe):
    """The fixed-point closed loops (validation.quantised_loops) rebuild a given
    controller from its exported blocks like the recipe's: Q31 costs next to nothing."""
    b, cv, cm = recipe
    g = build(parse_problem(_with_given(_doc(), _sos_spec(cv), _tf_spec(cm))))
    name = g.baseline_name
    dist = make_disturbances(g.disturbances, 12, g.dt, 220)
    out = quantised_closed_loops({name: g.candidates[name]}, filters_document(g), g.cases, dist, period=220,
                                 stroke_limit_track=g.problem.validation.stroke_limit_track, saturate=True)
    entry = out["candidates"][name]
    assert "error" not in entry["q31"], entry["q31"]
    assert entry["q31"]["pes_3sigma_cost_pct"] < 0.1
