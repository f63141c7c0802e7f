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
def example():
    built = ex.build_example()
    return built, ex.disturbances(built)


def test_case1_within_3_percent_of_the_published_figures(example):
    built, dist = example
    run = ex.run_cases(built, [0], dist)[0]
    pct = 100 * run.figures.head_position_3sigma
    nm = run.figures.pzt_peak * built.problem.drive.track_pitch_nm
    assert not run.diverged
    assert abs(pct / ex.PUBLISHED_3SIGMA_PCT[0] - 1) < 0.03, f"3 sigma {pct:.3f} %TP vs published 13.51"
    assert abs(nm / ex.PUBLISHED_PZT_PEAK_NM[0] - 1) < 0.03, f"PZT peak {nm:.3f} nm vs published 14.33"
    # the loop at T_s and the replay between samples see the same head position at the PES instants
    assert run.pes_consistency < 1e-6, f"superposition check off by {run.pes_consistency:.3g} track"
    assert run.figures.samples == 20 * 420 * 120


def test_case1_with_the_ports_rounding_matches_the_ports_run(tmp_path):
    """With the matrices rounded as the port prints them, the figures are the port's to 1e-3."""
    built = ex.build_example(port_rounding=True, workdir=tmp_path)
    run = ex.run_cases(built, [0], ex.disturbances(built))[0]
    pct = 100 * run.figures.head_position_3sigma
    nm = run.figures.pzt_peak * built.problem.drive.track_pitch_nm
    assert abs(pct / PORT_CASE1_3SIGMA_PCT - 1) < 1e-3, f"3 sigma {pct:.5f} %TP vs the port's 13.510779"
    assert abs(nm / PORT_CASE1_PZT_PEAK_NM - 1) < 1e-3, f"PZT peak {nm:.5f} nm vs the port's 14.330951"


def test_batched_cases_are_the_one_case_runs(example):
    """Cases batched by their VCM plant (1 and 4 share the LT VCM, 2 has the RT one) give
    the figures of one engine call a case, to the last bit, on a shortened protocol."""
    from dataclasses import replace

    from dualservo.validation.sampled_data import generate_subsampled, simulate_sampled_data, simulate_subsampled

    built, _ = example
    model = replace(built.disturbances, duration_s=0.06, transient_s=0.02, window_revolutions=4)
    dist = generate_subsampled(model, built.dt, 420)
    design = built.candidates[ex.CANDIDATE]
    cases = [built.cases[i] for i in (0, 3, 1)]
    batched = simulate_subsampled(design, cases, dist, period=420)
    for case, run in zip(cases, batched):
        alone = simulate_sampled_data(design, case, dist, period=420)
        assert run.label == alone.label == case.label
        assert run.figures == alone.figures, (case.label, run.figures, alone.figures)
        assert run.pes == alone.pes
    assert batched[0].recorded and not batched[1].recorded  # the first case keeps its PES-rate traces


def test_window_must_start_at_a_pes_instant():
    y = np.zeros(100)
    with pytest.raises(ValueError, match="PES instant"):
        sampled_data_figures(y, y, 20, 3, 40)
    with pytest.raises(ValueError, match="runs past"):
        sampled_data_figures(y, y, 20, 80, 40)


def test_subsampled_sources_bad_input_keyed():
    """The [disturbances.subsampled] kind: an improper filter and duplicate names are
    schema errors; PES-rate sources beside it are refused, keyed (not a traceback)."""
    import pydantic

    from dualservo.disturbance_spec import DisturbancesSpec
    from dualservo.drive_disturbances import drive_disturbances
    from dualservo.problem import ProblemError
    from dualservo.validation.sampled_data import SampledDataModel

    src = {"name": "a", "at": "head_position_m", "seed": 1, "gain": 1.0, "denominator": [{"freq_hz": 100.0}]}
    improper = dict(src, numerator=[{"freq_hz": 10.0, "damping": 0.1}])
    table = {"steps_per_sample": 20, "duration_s": 1.0, "transient_s": 0.1, "window_revolutions": 10}
    with pytest.raises(pydantic.ValidationError, match="not proper"):
        DisturbancesSpec.model_validate({"subsampled": dict(table, sources=[improper])})
    with pytest.raises(pydantic.ValidationError, match="unique"):
        DisturbancesSpec.model_validate({"subsampled": dict(table, sources=[src, src])})
    spec = DisturbancesSpec.model_validate({"subsampled": dict(table, sources=[src])})
    model = drive_disturbances(spec, sectors=420, dt=1 / 50400, track_pitch_nm=52.697)
    assert isinstance(model, SampledDataModel) and model.sources[0].at == "head_position"
    mixed = DisturbancesSpec.model_validate({"subsampled": dict(table, sources=[src]),
                                             "sensor_noise": {"sigma_nm": 1.0},
                                             "rro": {"harmonics": [1], "amplitudes_nm": [1.0]}})
    with pytest.raises(ProblemError) as exc:
        drive_disturbances(mixed, sectors=420, dt=1 / 50400, track_pitch_nm=52.697)
    assert [k for k, _ in exc.value.errors] == ["disturbances.sensor_noise", "disturbances.rro.at",
                                                "disturbances.rro.harmonics"]


def _drive_problem(**changes) -> dict:
    """problems/ieej2022_example.toml's data with dotted-key (``__``) changes."""
    from dualservo.problem import read_problem_data

    data = read_problem_data(ex.EXAMPLE)
    for key, value in changes.items():
        cur = data
        *head, last = key.split("__")
        for k in head:
            cur = cur[k]
        cur[last] = value
    return data


@pytest.mark.parametrize("changes, expect", [
    ({"timing__input_rate_ratio": 4}, "plant.vcm.multirate_filter.file"),      # F_mv is at T_s/2, not T_s/4
    ({"timing__input_rate_ratio": 1}, "plant.vcm.multirate_filter"),           # a filter without a multirate input
    ({"plant__pzt__static_term": True}, "plant.pzt.static_term"),              # lifting needs strictly proper
    ({"plant__vcm__input_delay_s": 1e-6}, "plant.vcm.input_delay_s"),
    ({"plant__vcm__multirate_filter": {"file": "nowhere.json"}}, "plant.vcm.multirate_filter.file"),
    ({"plant__vcm__multirate_filter": {"file": str(ex.PROBLEMS / "drives" / "ieej2022_example_controller.json"),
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


_CTL = "drives/ieej2022_example_controller.json"


@pytest.mark.parametrize("toml, key", [
    # a multirate ratio the sub-steps cannot hold (20 sub-steps, 3 input steps a period)
    ("[timing]\ninput_rate_ratio = 3", "disturbances.subsampled.steps_per_sample"),
    # a ratio the multirate filter was not designed for (F_mv runs at T_s/2)
    ("[timing]\ninput_rate_ratio = 4", "plant.vcm.multirate_filter.file"),
    # a controller at the input rate T_u = T_s/2 given as the PES-rate C_v
    ('[[candidates]]\nname = "ieej2022_example"\nrole = "baseline"\npm_hat = "none"\n'
     f'vcm_controller = {{ file = "{_CTL}", prefix = "Fmv_" }}\n'
     f'pzt_controller = {{ file = "{_CTL}", prefix = "Cdp_", input_unit = "m" }}',
     "candidates.ieej2022_example.vcm_controller.dt_s"),
    # a window longer than the simulated time
    ("[disturbances.subsampled]\nwindow_revolutions = 200", "disturbances.subsampled.window_revolutions"),
    # a window that does not start at a PES instant
    ("[disturbances.subsampled]\ntransient_s = 0.10001", "disturbances.subsampled.transient_s"),
    # more sub-steps than a run simulates
    ("[disturbances.subsampled]\nduration_s = 20.0", "disturbances.subsampled.duration_s"),
    # the protocol sets the length and the seeds: a PES-rate length or seed is refused
    ("[validation]\nrevolutions = 100", "validation.revolutions"),
    ("[validation]\nseed = 3", "validation.seed"),
    ("[validation]\nsaturate = true", "validation.saturate"),
    # an RRO sequence at the head position: one value a PES sample cannot be a sub-step signal
    ('[disturbances.rro]\nat = "head_position"', "disturbances.rro.at"),
    # a published case the plant set does not have
    ('[[published]]\nsource = "s"\nconfiguration = "c"\nmetric = "pzt_stroke_peak_nm"\nvalue = 1.0\n'
     'candidate = "ieej2022_example"\ncase = 10', "published[0].case"),
])
def test_timing_that_does_not_fit_is_one_keyed_line_exit_2(tmp_path, capsys, toml, key):
    """Bad input on the IEEJ drive through `dualservo run`: one `error: FILE: KEY: reason`
    line for the key at fault, exit status 2, nothing written."""
    from dualservo.cli import main

    p = tmp_path / "bad_ieej.toml"
    p.write_text(f'extends = "{ex.EXAMPLE}"\n{toml}\n'.replace(f'"{_CTL}"', f'"{ex.PROBLEMS / _CTL}"'))
    out = tmp_path / "out"
    assert main(["run", str(p), "--out", str(out), "--quiet"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines and all(line.startswith(f"error: {p}: ") for line in lines), lines
    assert any(line.startswith(f"error: {p}: {key}: ") for line in lines), lines
    assert not (out / "bad_ieej").exists()


def test_rro_sequence_that_is_not_one_revolution_is_keyed_exit_2(tmp_path, capsys):
    """A sequence length that does not fit the drive's timing (419 values for 420 sectors)."""
    from dualservo.cli import main

    values = [x for x in (ex.PROBLEMS / "drives" / "ieej2022_rro_sequence.txt").read_text().splitlines()
              if x.strip() and not x.startswith("#")]
    assert len(values) == 420
    seq = tmp_path / "rro419.txt"
    seq.write_text("\n".join(values[:419]) + "\n")
    p = tmp_path / "bad_ieej.toml"
    p.write_text(f'extends = "{ex.EXAMPLE}"\n[disturbances.rro]\nsequence_file = "{seq}"\n')
    assert main(["run", str(p), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [f"error: {p}: disturbances.rro.sequence_file: has 419 samples, the drive has 420 sectors "
                     "per revolution"], lines
