"""The IEEJ 2022 benchmark's example controller, case 1, by the benchmark's protocol
(benchmarks/ieej2022_example.py; docs/ieej2022.md): the published figures, and the
public Python port's own run."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from dualservo.validation.sampled_data import sampled_data_figures

_SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "ieej2022_example.py"
_spec = importlib.util.spec_from_file_location("ieej2022_example", _SCRIPT)
assert _spec is not None and _spec.loader is not None
ex = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("ieej2022_example", ex)  # its dataclasses look their module up
_spec.loader.exec_module(ex)

# The public port (liuzd1997/PyHDDBenchmark 8c508f5) run on case 1 in a throwaway venv
# with its pins (numpy 1.23.4, control 0.9.4, scipy 1.11.3): 3 std(y_c) = 13.510779 %TP,
# max |y_cp| = 14.330951 nm; its controller matrices are printed to 4 digits.
PORT_CASE1_3SIGMA_PCT = 13.510779
PORT_CASE1_PZT_PEAK_NM = 14.330951


@pytest.fixture(scope="module")
def case1():
    drive = ex.build_ieej2022()
    return drive, ex.run_case(drive, 0)


def test_case1_within_3_percent_of_the_published_figures(case1):
    drive, run = case1
    pct = run.figures.y_c_3sigma_m / drive.track_pitch_m * 100
    nm = run.figures.pzt_peak_m * 1e9
    assert not run.diverged
    assert abs(pct / ex.PUBLISHED_3SIGMA_PCT[0] - 1) < 0.03, f"3 sigma {pct:.3f} %TP vs published 13.51"
    assert abs(nm / ex.PUBLISHED_PZT_PEAK_NM[0] - 1) < 0.03, f"PZT peak {nm:.3f} nm vs published 14.33"
    # the loop at T_s and the replay between samples see the same head position at the PES instants
    assert run.pes_consistency < 1e-6, f"superposition check off by {run.pes_consistency:.3g} track"
    assert run.figures.samples == 20 * 420 * 120


def test_case1_with_the_ports_rounding_matches_the_ports_run():
    """With the matrices rounded as the port prints them, the figures are the port's to 1e-3."""
    drive = ex.build_ieej2022(port_rounding=True)
    run = ex.run_case(drive, 0)
    pct = run.figures.y_c_3sigma_m / drive.track_pitch_m * 100
    nm = run.figures.pzt_peak_m * 1e9
    assert abs(pct / PORT_CASE1_3SIGMA_PCT - 1) < 1e-3, f"3 sigma {pct:.5f} %TP vs the port's 13.510779"
    assert abs(nm / PORT_CASE1_PZT_PEAK_NM - 1) < 1e-3, f"PZT peak {nm:.5f} nm vs the port's 14.330951"


def test_window_must_start_at_a_pes_instant():
    y = np.zeros(100)
    with pytest.raises(ValueError, match="PES instant"):
        sampled_data_figures(y, y, 20, 3, 40)
    with pytest.raises(ValueError, match="runs past"):
        sampled_data_figures(y, y, 20, 80, 40)


def test_subsampled_sources_bad_input_keyed():
    """The new [disturbances] kind: an improper filter and duplicate names are schema
    errors; a PES-rate run refuses the kind with a keyed line (not a traceback)."""
    import pydantic

    from dualservo.disturbance_spec import DisturbancesSpec
    from dualservo.drive_disturbances import drive_disturbances
    from dualservo.problem import ProblemError

    src = {"name": "a", "at": "head_position_m", "seed": 1, "gain": 1.0, "denominator": [{"freq_hz": 100.0}]}
    improper = dict(src, numerator=[{"freq_hz": 10.0, "damping": 0.1}])
    table = {"steps_per_sample": 20, "duration_s": 1.0, "transient_s": 0.1, "window_revolutions": 10}
    with pytest.raises(pydantic.ValidationError, match="not proper"):
        DisturbancesSpec.model_validate({"subsampled": dict(table, sources=[improper])})
    with pytest.raises(pydantic.ValidationError, match="unique"):
        DisturbancesSpec.model_validate({"subsampled": dict(table, sources=[src, src])})
    spec = DisturbancesSpec.model_validate({"subsampled": dict(table, sources=[src])})
    with pytest.raises(ProblemError) as exc:
        drive_disturbances(spec, sectors=420, dt=1 / 50400, track_pitch_nm=52.697)
    assert [k for k, _ in exc.value.errors] == ["disturbances.subsampled"]


def _drive_problem(**changes) -> dict:
    """A validation problem around the IEEJ drive (as benchmarks/ieej2022_example.py builds
    it), with dotted-key changes."""
    from dualservo.problem import read_problem_data

    path = ex.DRIVES / "ieej2022.toml"
    data = read_problem_data(path)
    data.pop("disturbances")
    ctl = str(path.parent / "ieej2022_example_controller.json")
    data.update(schema=1, title="t", kind="validation", validation={}, disturbances={}, plant_set={"use": "nine_cases"},
                candidates=[{"name": "ex", "role": "baseline", "pm_hat": "none",
                             "vcm_controller": {"file": ctl, "prefix": "Cdv_", "input_unit": "m"},
                             "pzt_controller": {"file": ctl, "prefix": "Cdp_", "input_unit": "m"}}])
    for key, value in changes.items():
        cur = data
        *head, last = key.split("__")
        for k in head:
            cur = cur[k]
        cur[last] = value
    return data


@pytest.mark.parametrize("changes, expect", [
    ({"timing__input_rate_ratio": 3}, "plant.vcm.multirate_filter.file"),      # F_mv is at T_s/2, not T_s/3
    ({"timing__input_rate_ratio": 1}, "plant.vcm.multirate_filter"),           # a filter without a multirate input
    ({"plant__pzt__static_term": True}, "plant.pzt.static_term"),              # lifting needs strictly proper
    ({"plant__vcm__input_delay_s": 1e-6}, "plant.vcm.input_delay_s"),
    ({"plant__vcm__multirate_filter": {"file": "nowhere.json"}}, "plant.vcm.multirate_filter.file"),
    ({"plant__vcm__multirate_filter": {"file": str(ex.DRIVES / "ieej2022_example_controller.json"),
                                       "prefix": "Fmv_", "dt_s": 1e-5}}, "plant.vcm.multirate_filter.dt_s"),
])
def test_bad_multirate_input_is_one_keyed_error(changes, expect):
    from dualservo.build import build
    from dualservo.problem import ProblemError, parse_problem

    with pytest.raises(ProblemError) as exc:
        build(parse_problem(_drive_problem(**changes), "ieej.toml"), "ieej.toml")
    assert any(k == expect for k, _ in exc.value.errors), exc.value.errors


def test_the_schema_builds_the_nine_cases_in_the_benchmarks_order():
    from dualservo.build import build
    from dualservo.problem import parse_problem

    b = build(parse_problem(_drive_problem(), "ieej.toml"), "ieej.toml")
    assert len(b.cases) == 9
    lt, rt, ht = (b.cases[i] for i in range(3))  # cases 1-3: LT, RT, HT at PZT gain 1
    assert lt.vcm.modes[0].freq_hz == pytest.approx(5300 * 1.04) and lt.pzt.modes[0].freq_hz == pytest.approx(
        14800 * 1.06)
    assert ht.vcm.modes[0].damping == pytest.approx(0.02 * 1.2) and ht.pzt.modes[0].freq_hz == pytest.approx(
        14800 * 0.94)
    # the PZT's DC gain is 1 m per unit in every temperature, times its gain 1, 1.05, 0.95
    pitch_m = 52.697e-9
    for case, g in ((lt, 1.0), (rt, 1.0), (ht, 1.0), (b.cases[3], 1.05), (b.cases[8], 0.95)):
        dc = float(abs(case.pzt.response_s(np.array([1e-3]))[0])) * pitch_m
        assert dc == pytest.approx(g, rel=1e-9), (case.label, dc)
    # the lifted PES-rate plants: 32 VCM + 24 filter states, 16 PZT + 10 filter states, strictly proper
    assert b.vcm_zoh.nstates == 56 and b.pzt_zoh.nstates == 26 and float(np.asarray(b.pzt_zoh.D).item()) == 0.0
