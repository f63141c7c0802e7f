"""Plant models from files: an actuator's continuous model as a state space or transfer
function in a .json, .npz or .mat file (`[plant.vcm.model]`), in place of its modes. The
seed drive's own models written to a file must give the same loops; bad files are one
keyed error."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import scipy.signal as sig
import tomli_w

from dualservo.build import build
from dualservo.design.lti import freqresp
from dualservo.design.plants import StatePlant, continuous_ss
from dualservo.pipeline import check_problem
from dualservo.problem import ProblemError, parse_problem, read_problem_data
from dualservo.validation.stability import stability_sweep

ROOT = Path(__file__).resolve().parents[1]
F_HZ = np.geomspace(10.0, 13000.0, 300)
PROBLEM = ROOT / "problems" / "seed_cases.toml"


def _doc() -> dict:
    data = read_problem_data(PROBLEM)
    data["plant_set"] = {"use": "nominal", "loop_gains": [1.0, 1.1, 0.9]}
    return data


@pytest.fixture(scope="module")
def modal():
    return build(parse_problem(_doc()))


def _save(path: Path, arrays: dict[str, np.ndarray]) -> None:
    if path.suffix == ".npz":
        np.savez(path, **arrays)
    elif path.suffix == ".mat":
        scipy.io.savemat(path, arrays)
    else:
        path.write_text(json.dumps({k: np.asarray(v).tolist() for k, v in arrays.items()}))


def _write(tmp_path: Path, doc: dict) -> Path:
    path = tmp_path / "p.toml"
    path.write_bytes(tomli_w.dumps({k: v for k, v in doc.items() if k != "extends"}).encode())
    return path


def _with_models(doc: dict, vcm: dict | None = None, pzt: dict | None = None) -> dict:
    out = json.loads(json.dumps(doc))
    for key, model in (("vcm", vcm), ("pzt", pzt)):
        if model is not None:
            spec = out["plant"][key]
            spec.pop("modes", None)
            spec["model"] = model
    return out


@pytest.mark.parametrize("suffix", [".npz", ".mat", ".json"])
def test_the_seed_drives_models_from_a_file_make_the_same_loops(modal, tmp_path, suffix):
    ky = modal.problem.ky_track_per_m
    A, B, C, D = continuous_ss(modal.vcm_plant)
    Am, Bm, Cm, Dm = continuous_ss(modal.pzt_plant)
    # the VCM in metres (C / k_y), the PZT in nm
    _save(tmp_path / f"drive{suffix}", {"Pv_A": A, "Pv_B": B, "Pv_C": C / ky, "Pv_D": D / ky,
                                        "Pm_A": Am, "Pm_B": Bm, "Pm_C": Cm / ky * 1e9, "Pm_D": Dm / ky * 1e9})
    doc = _with_models(_doc(), {"file": f"drive{suffix}", "prefix": "Pv_"},
                       {"file": f"drive{suffix}", "prefix": "Pm_", "output_unit": "nm"})
    b = check_problem(_write(tmp_path, doc))
    assert isinstance(b.vcm_plant, StatePlant) and b.vcm_plant.source == f"drive{suffix}"
    np.testing.assert_allclose(freqresp(b.vcm_zoh, F_HZ), freqresp(modal.vcm_zoh, F_HZ), rtol=1e-10)
    np.testing.assert_allclose(freqresp(b.pzt_zoh, F_HZ), freqresp(modal.pzt_zoh, F_HZ), rtol=1e-10)
    # the plant set: the loop gains on the file's model
    assert [c.vcm.loop_gain for c in b.cases] == [c.vcm.loop_gain for c in modal.cases]
    d, dm = b.candidates[b.baseline_name], modal.candidates[modal.baseline_name]
    radii = [s.spectral_radius for s in stability_sweep(d, b.cases, b.dt)]
    want = [s.spectral_radius for s in stability_sweep(dm, modal.cases, modal.dt)]
    np.testing.assert_allclose(radii, want, rtol=1e-9)


def test_a_transfer_function_in_s(modal, tmp_path):
    """A low-order VCM as num/den in descending powers of s: a double integrator and one mode."""
    ky = modal.problem.ky_track_per_m
    kv = modal.problem.plant.vcm.kv_m_per_s2_per_A
    w, z, g = 2 * np.pi * 4000.0, 0.02, -0.3
    num = np.polyadd(kv * np.array([1.0, 2 * z * w, w * w]), np.array([0.0, 0.0, 0.0, 0.0, g * kv]))
    den = np.polymul([1.0, 0.0, 0.0], [1.0, 2 * z * w, w * w])
    _save(tmp_path / "v.npz", {"num": num, "den": den})
    b = check_problem(_write(tmp_path, _with_models(_doc(), {"file": "v.npz"})))
    s = 2j * np.pi * F_HZ
    want = ky * np.polyval(num, s) / np.polyval(den, s)
    np.testing.assert_allclose(b.vcm_plant.response_s(F_HZ), want, rtol=1e-10)
    A, B, C, D = sig.tf2ss(num * ky, den)
    assert b.vcm_plant.matrices()[0].shape == A.shape


def _bad_cases(tmp_path: Path) -> list[tuple[dict, str]]:
    A, B, C, D = np.eye(2) * -1.0, np.ones((2, 1)), np.ones((1, 2)), np.zeros((1, 1))
    _save(tmp_path / "ok.npz", {"A": A, "B": B, "C": C, "D": D})
    _save(tmp_path / "discrete.npz", {"A": A, "B": B, "C": C, "D": D, "dt_s": np.array([1e-4])})
    _save(tmp_path / "shape.npz", {"A": A, "B": np.ones((3, 1)), "C": C, "D": D})
    _save(tmp_path / "improper.npz", {"num": np.array([1.0, 0.0, 0.0]), "den": np.array([1.0, 1.0])})
    _save(tmp_path / "other.npz", {"X": A})
    (tmp_path / "broken.mat").write_bytes(b"not a mat file")
    base = _doc()
    with_modes = json.loads(json.dumps(base))
    with_modes["plant"]["vcm"]["model"] = {"file": "ok.npz"}
    varied = _with_models(base, {"file": "ok.npz"})
    varied["plant_set"] = {"use": "ver2"}
    return [
        (_with_models(base, {"file": "missing.npz"}), "plant.vcm.model.file"),
        (_with_models(base, {"file": "discrete.npz"}), "plant.vcm.model.file"),
        (_with_models(base, {"file": "shape.npz"}), "plant.vcm.model.file"),
        (_with_models(base, {"file": "improper.npz"}), "plant.vcm.model.file"),
        (_with_models(base, {"file": "other.npz"}), "plant.vcm.model.file"),
        (_with_models(base, {"file": "broken.mat"}), "plant.vcm.model.file"),
        (_with_models(base, {"file": "ok.npz", "output_unit": "inch"}), "plant.vcm.model.output_unit"),
        (with_modes, "plant.vcm.model"),
        (varied, "drive.plant_sets.ver2"),
    ]


def test_bad_plant_files_are_one_keyed_error(tmp_path):
    for doc, key in _bad_cases(tmp_path):
        with pytest.raises(ProblemError) as exc:
            check_problem(_write(tmp_path, doc))
        keys = [k for k, _ in exc.value.errors]
        assert any(k.startswith(key) for k in keys), (key, exc.value.errors)
