"""A drive the project was not built around, described as data: 12 VCM modes with the
rigid body as a 60 Hz mode, 5400 rpm and 300 sectors (27 kHz), a PZT without static term,
a 9-case plant set of its own (three temperatures x three PZT gains), a 70 nm track pitch,
disturbances of its own in nm (a 300-sample RRO sequence, flutter, windage as a PSD table).
``check`` and a short ``run`` must work: no traceback, a stable baseline, figures in %TP
of that drive's pitch."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from dualservo.build import build
from dualservo.design.plants import discretize
from dualservo.pipeline import check_problem, run_problem
from dualservo.problem import ProblemError, parse_problem
from dualservo.validation.stability import stability_sweep

PITCH_NM = 70.0
# 12 modes: a 60 Hz "rigid body" and eleven resonances up to 21 kHz (above the 13.5 kHz
# Nyquist: they alias, as on a real drive)
MODES = [(60.0, 0.6, 1.0), (2200.0, 0.02, -0.004), (3900.0, 0.03, -0.6), (4700.0, 0.015, 0.2),
         (6100.0, 0.01, -0.5), (7300.0, 0.01, 0.08), (8800.0, 0.008, -0.1), (10400.0, 0.006, 0.15),
         (11900.0, 0.005, 0.4), (14100.0, 0.005, -0.3), (17800.0, 0.004, 0.2), (21000.0, 0.004, -0.2)]


def rro_sequence_nm(sectors: int = 300) -> np.ndarray:
    """One revolution of this drive's RRO [nm]: harmonics 1 and 2 plus a 40th-harmonic ripple."""
    k = np.arange(sectors)
    return 4.0 * np.sin(2 * np.pi * k / sectors + 0.3) + 1.5 * np.cos(4 * np.pi * k / sectors) \
        + 0.5 * np.sin(80 * np.pi * k / sectors)


def drive_doc(sequence_file: Path) -> dict:
    """The drive and a problem on it, as a problem file would hold them; its RRO sequence
    in ``sequence_file``."""
    temps = [[0.0] * 12, [-3.0] * 12, [2.0] * 12]     # frequency shift with temperature [%]
    return {
        "schema": 1,
        "title": "A 12-mode drive at 27 kHz",
        "kind": "validation",
        "drive": {
            "name": "test_drive_12", "track_pitch_nm": PITCH_NM,
            "plant_sets": {"temps_x_pzt": {
                "vcm": {"freq_pct": temps, "damping_pct": [[0.0] * 12, [20.0] * 12, [-10.0] * 12],
                        "rows": [[1, 1, 1], [2, 2, 1], [3, 3, 1]]},
                "pzt_gains": [1.0, 0.8, 1.2],
            }},
        },
        "disturbances": {
            "sensor_noise": {"sigma_nm": 1.0},
            "force": {"sigma_A": 5e-5},
            "flutter": [{"freq_hz": 950.0, "damping": 0.01, "peak_nm": 8.0},
                        {"freq_hz": 1400.0, "damping": 0.008, "peak_nm": 4.0}],
            "windage": {"shaped": [{"f_hz": [10.0, 500.0, 2000.0, 13000.0],
                                    "psd_nm2_per_hz": [1e-3, 1e-3, 1e-4, 1e-6]}]},
            "rro": {"harmonics": [1, 2], "amplitudes_nm": [4.0, 1.5], "sequence_file": str(sequence_file),
                    "sequence_unit": "nm"},
        },
        "timing": {"rpm": 5400.0, "sectors": 300},
        "plant": {
            "vcm": {"rigid_body": "none", "kv_m_per_s2_per_A": 600.0, "mode_numerator": "k_g",
                    "input_delay_s": 8e-6,
                    "modes": [{"freq_hz": f, "damping": z, "gain": g} for f, z, g in MODES]},
            "pzt": {"kp_track_per_V": 1.5, "static_term": False, "mode_numerator": "k_g_wn2",
                    "input_delay_samples": 1,
                    "modes": [{"freq_hz": 20000.0, "damping": 0.05, "gain": 1.0}]},
        },
        "plant_set": {"use": "temps_x_pzt"},
        "design": {
            "vcm": {"gain": 1.0, "ltr": {"mu": 50.0, "control_weight": 1e-10},
                    "notches": [{"freq_hz": 3900.0, "zeta_zero": 0.05, "zeta_pole": 0.5},
                                {"freq_hz": 6100.0, "zeta_zero": 0.02, "zeta_pole": 0.5}]},
            "pzt": {"km_track_per_V": 1.5, "lag_zero_hz": 3000.0, "lag_pole_hz": 2800.0, "gain": 5.0},
            "vcm_rdob": {"alpha": 0.999, "cutoff_hz": 1000.0},
        },
        "validation": {"revolutions": 8, "seed": 3, "stroke_limit_nm": 30.0},
        "candidates": [{"name": "single", "role": "baseline", "stages": "single"},
                       {"name": "single_rdob", "stages": "single", "vcm_rdob": True}],
    }


def _write(tmp_path: Path, doc: dict) -> Path:
    path = tmp_path / "drive12.toml"
    path.write_bytes(tomli_w.dumps(doc).encode())
    return path


def _crossover_gain(doc: dict, f_hz: float = 300.0) -> float:
    """The VCM gain k that puts the nominal loop's 0 dB crossing at ``f_hz`` (300 Hz: on
    this drive's 11.9 kHz mode a crossover of 400 Hz leaves 3.6 dB of gain margin, 600 Hz
    none)."""
    b = build(parse_problem(doc))
    pv = discretize(b.vcm_plant, b.dt)
    d = b.candidates["single"]
    f = np.array([f_hz])
    lv, _ = d.loop_functions(pv, None)
    return float(1.0 / abs(lv(f)[0]))


def written_drive_doc(directory: Path) -> dict:
    """:func:`drive_doc` with its RRO sequence written to ``directory``."""
    sequence = directory / "rro_nm.txt"
    sequence.write_text("\n".join(repr(float(v)) for v in rro_sequence_nm()) + "\n")
    return drive_doc(sequence)


@pytest.fixture(scope="module")
def doc(tmp_path_factory) -> dict:
    d = written_drive_doc(tmp_path_factory.mktemp("drive12"))
    d["design"]["vcm"]["gain"] = _crossover_gain(d)
    return d


def test_the_drive_derives_from_its_pitch_and_rate(doc):
    b = build(parse_problem(doc))
    assert b.dt == pytest.approx(60 / (5400 * 300))
    assert b.problem.ky_track_per_m == pytest.approx(1e9 / PITCH_NM)
    assert b.problem.validation.stroke_limit_track == pytest.approx(30.0 / PITCH_NM)
    assert len(b.vcm_plant.modes) == 12 and b.vcm_plant.rigid == "none"
    assert b.pzt_plant.rigid == "none" and float(np.asarray(b.pzt_zoh.D).item()) == 0.0
    # q0's cut-off in Hz at this rate: n0 from cos(pi f T)^(2 n0) = 1/sqrt(2) at 1 kHz
    n0 = doc["design"]["vcm_rdob"]
    q = b.vcm_dob.q_filter.q
    f = np.array([n0["cutoff_hz"]])
    assert abs(q.response(f, b.dt)[0]) == pytest.approx(2 ** -0.5, rel=0.02)
    # three temperatures x three PZT gains, the nominal first
    assert len(b.cases) == 9 and b.cases[0].label == "model01_gain1.00_pzt1.00"
    assert b.cases[4].pzt.loop_gain == pytest.approx(0.8)
    assert b.cases[1].vcm.modes[3].freq_hz == pytest.approx(4700.0 * 0.97)
    # its own disturbances, converted from nm with its pitch
    rro = b.disturbances.rro
    np.testing.assert_allclose(rro.sequence(300), rro_sequence_nm() / PITCH_NM, rtol=1e-15)
    assert b.disturbances.sensor_noise.sigma == pytest.approx(1.0 / PITCH_NM)
    assert b.disturbances.flutter[0].peak_track == pytest.approx(8.0 / PITCH_NM)


def test_check_and_a_short_run(doc, tmp_path):
    path = _write(tmp_path, doc)
    built = check_problem(path)
    stab = stability_sweep(built.candidates["single"], built.cases, built.dt)
    assert all(s.stable for s in stab), [s.label for s in stab if not s.stable]
    mv, _ = built.candidates["single"].margins(built.vcm_zoh, None)
    assert mv.gain_margin_db > 4.0 and mv.phase_margin_deg > 30.0, mv
    out = run_problem(path, tmp_path / "out", jobs=1, quantisation=False)
    assert out.status in (0, 1), out.errors
    r = json.loads((tmp_path / "out" / "drive12" / "result.json").read_text())
    assert r["drive"] == "test_drive_12" and r["track_pitch_nm"] == PITCH_NM
    assert r["sample_time_s"] == pytest.approx(60 / (5400 * 300))
    base = next(c for c in r["candidates"] if c["name"] == "single")
    assert base["closed_loop_stable"] and base["plants"] == 9
    # %TP of this pitch: the sensor noise alone (1 nm, 1.4 %TP) sets a floor of 3 sigma = 4.3 %TP
    assert 4.0 < base["metrics"]["pes_3sigma_pct"] < 100.0


@pytest.mark.parametrize("key, value, expect", [
    ("drive.plant_sets.temps_x_pzt.vcm.freq_pct", [[0.0] * 11], "drive.plant_sets.temps_x_pzt"),
    ("drive.plant_sets.temps_x_pzt.vcm.freq_pct", [[0.0] * 12, [-120.0] * 12], "drive.plant_sets.temps_x_pzt"),
    ("drive.plant_sets.temps_x_pzt.vcm.damping_pct", [[-150.0] * 12], "drive.plant_sets.temps_x_pzt"),
    ("drive.plant_sets.temps_x_pzt.vcm.rows", [[1, 1, 4]], "drive.plant_sets.temps_x_pzt"),
    ("plant_set.use", "hot", "plant_set.use"),
    ("timing.input_rate_ratio", 100, "timing.input_rate_ratio"),  # beyond the 64 the lifting is offered for
    ("plant.vcm.ky_track_per_m", 3.937e6, "plant.vcm.ky_track_per_m"),
    ("timing.sectors", 320, "disturbances.rro.sequence_file"),
    ("disturbances.rro.harmonics", [1, 150], "disturbances.rro.harmonics"),
])
def test_bad_drive_data_is_one_keyed_error(doc, tmp_path, key, value, expect):
    bad = json.loads(json.dumps(doc))
    cur = bad
    *head, last = key.split(".")
    for k in head:
        cur = cur[k]
    cur[last] = value
    with pytest.raises(ProblemError) as exc:
        check_problem(_write(tmp_path, bad))
    assert any(k == expect for k, _ in exc.value.errors), exc.value.errors
