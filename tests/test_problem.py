"""Problem files: every kind of bad input is one `error: FILE: KEY: reason` line."""

import copy
from pathlib import Path

import pytest

from dualservo.build import build
from dualservo.problem import ProblemError, load_problem, parse_problem, read_problem_data

ROOT = Path(__file__).resolve().parents[1]
SEED = read_problem_data(ROOT / "problems" / "seed_reproduction.toml")


def _with(path: str, value):
    data = copy.deepcopy(SEED)
    cur = data
    keys = path.split(".")
    for k in keys[:-1]:
        cur = cur[k]
    cur[keys[-1]] = value
    return data


def _errors(data) -> list[tuple[str, str]]:
    with pytest.raises(ProblemError) as exc:
        build(parse_problem(data, "p.toml"), "p.toml")
    return exc.value.errors


def test_every_problem_file_loads():
    for p in sorted((ROOT / "problems").glob("*.toml")):
        load_problem(p)


def test_unknown_key():
    data = copy.deepcopy(SEED)
    data["design"]["vcm"]["gian"] = 3.0
    assert ("design.vcm.gian", "unknown key") in _errors(data)


def test_wrong_type():
    errs = _errors(_with("design.vcm.gain", "43"))
    assert errs[0][0] == "design.vcm.gain" and "number" in errs[0][1]


@pytest.mark.parametrize(
    "key,value,where",
    [
        ("design.vcm_rdob.alpha", 1.0, "design.vcm_rdob.alpha"),
        ("design.vcm_rdob.alpha", -0.2, "design.vcm_rdob.alpha"),
        ("design.vcm_rdob.n0", -1, "design.vcm_rdob.n0"),
        ("design.vcm_rdob.period_samples", 0, "design.vcm_rdob.period_samples"),
        ("timing.sample_time_s", 0.0, "timing.sample_time_s"),
        ("timing.sample_time_s", -1e-5, "timing.sample_time_s"),
        ("design.pzt_rdob.band_hz", [3600.0, 720.0], "design.pzt_rdob"),
        ("design.pzt_rdob.band_hz", [720.0, 14000.0], "design.pzt_rdob.band_hz"),
    ],
)
def test_out_of_range(key, value, where):
    errs = _errors(_with(key, value))
    assert any(k.startswith(where) for k, _ in errs), errs


def test_nan_is_refused():
    errs = _errors(_with("design.vcm.gain", float("nan")))
    assert errs[0][0] == "design.vcm.gain"


def test_ltr_conditions_failing_is_bad_input():
    # T^2/2 and k_y k_v kept, but a lag whose ZOH zero leaves the unit circle on the PZT DPM
    errs = _errors(_with("design.pzt.lag_zero_hz", 12000.0) | {})
    assert errs and errs[0][0] == "design.pzt" and "Theorem 1" in errs[0][1]


def test_borrowing_too_much_delay_is_bad_input():
    errs = _errors(_with("design.vcm_rdob.n0", 230))
    assert errs[0][0] == "design.vcm_rdob" and "borrow" in errs[0][1]


def test_malformed_toml(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("title = [unclosed\n")
    with pytest.raises(ProblemError) as exc:
        load_problem(p)
    assert exc.value.lines()[0].startswith(f"error: {p}: (file): malformed TOML")


def test_extends_missing_base(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text('extends = "nope.toml"\n')
    with pytest.raises(ProblemError) as exc:
        load_problem(p)
    assert exc.value.errors[0][0] == "extends"


def test_candidate_names_and_baseline():
    data = copy.deepcopy(SEED)
    data["candidates"] = data["candidates"] * 2
    errs = _errors(data)
    assert "unique" in errs[0][1]


def test_input_delay_in_samples_is_that_many_samples_of_t():
    built = build(parse_problem(SEED, "p.toml"), "p.toml")
    assert SEED["plant"]["pzt"]["input_delay_samples"] == 1
    assert built.pzt_plant.input_delay_s == built.dt
    seconds = copy.deepcopy(SEED)
    del seconds["plant"]["pzt"]["input_delay_samples"]
    seconds["plant"]["pzt"]["input_delay_s"] = 3 * built.dt
    samples = _with("plant.pzt.input_delay_samples", 3)
    for data in (seconds, samples):
        assert build(parse_problem(data, "p.toml"), "p.toml").pzt_plant.input_delay_s == pytest.approx(3 * built.dt)


def test_input_delay_given_twice_is_one_error():
    errs = _errors(_with("plant.pzt.input_delay_s", 3.7879e-5))
    assert len(errs) == 1 and errs[0][0] == "plant.pzt" and "not both" in errs[0][1], errs


def test_extending_file_gives_the_delay_in_the_other_form(tmp_path):
    # the base gives input_delay_samples; the extending file's input_delay_s replaces it
    p = tmp_path / "x.toml"
    p.write_text(f'extends = "{ROOT / "problems" / "seed_reproduction.toml"}"\n[plant.pzt]\ninput_delay_s = 2e-5\n')
    assert load_problem(p).plant.pzt.input_delay_s == 2e-5
    assert load_problem(p).plant.pzt.input_delay_samples is None


@pytest.mark.parametrize(
    "key,value,where",
    [
        ("plant.vcm.input_delay_s", 1e308, "plant.vcm.input_delay_s"),  # overflowed the delay's sample count
        ("plant.vcm.input_delay_s", 101 * 3.7879e-5, "plant.vcm.input_delay_s"),
        ("plant.pzt.input_delay_samples", 101, "plant.pzt.input_delay_samples"),
        ("timing.rpm", 1e308, "timing"),  # 60/(rpm sectors) = 0: the seed checks divided by it
        ("timing.sectors", 10**9, "timing.sectors"),
        ("design.vcm_rdob.period_samples", 10**9, "design.vcm_rdob.period_samples"),
    ],
)
def test_derived_quantities_out_of_range(key, value, where):
    errs = _errors(_with(key, value))
    assert any(k.startswith(where) for k, _ in errs), errs


def test_simulation_too_long_is_bad_input():
    data = copy.deepcopy(SEED) | {"kind": "validation", "validation": {"revolutions": 10**6}}
    errs = _errors(data)
    assert errs == [("validation.revolutions", errs[0][1])] and "samples" in errs[0][1], errs
