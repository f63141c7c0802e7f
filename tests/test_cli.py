"""The command line: exit codes, error lines on stderr, nothing written on bad input,
earlier outputs intact."""

import os
from pathlib import Path

import pytest

from dualservo.cli import main
from dualservo.io import write_set

ROOT = Path(__file__).resolve().parents[1]


def _bad(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad_problem.toml"
    p.write_text(text)
    return p


def test_bad_input_exit_2_and_nothing_written(tmp_path, capsys):
    p = _bad(tmp_path, f'extends = "{ROOT / "problems" / "seed_reproduction.toml"}"\n[design.vcm_rdob]\nalpha = 1.5\n')
    out = tmp_path / "out"
    code = main(["run", str(p), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.strip().splitlines() == [f"error: {p}: design.vcm_rdob.alpha: Input should be less than 1"]
    assert not (out / "bad_problem").exists()
    assert "Traceback" not in err


def test_check_validates_without_running(tmp_path, capsys):
    p = _bad(tmp_path, 'title = "x"\nkind = "nonsense"\n')
    assert main(["check", str(p)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert all(line.startswith(f"error: {p}: ") for line in lines)
    assert any("kind" in line for line in lines) and any("candidates" in line for line in lines)


def test_earlier_outputs_stay_when_a_rerun_fails(tmp_path):
    out = tmp_path / "out" / "bad_problem"
    write_set(out, {"result.json": b'{"old": true}\n'})
    p = _bad(tmp_path, "this is not toml = = =\n")
    assert main(["run", str(p), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert (out / "result.json").read_bytes() == b'{"old": true}\n'


def test_write_set_leaves_no_temporary_files(tmp_path):
    write_set(tmp_path, {"a.json": b"1", "b.json": b"2"})
    assert sorted(os.listdir(tmp_path)) == ["a.json", "b.json"]


def test_write_set_failure_keeps_old_files(tmp_path, monkeypatch):
    write_set(tmp_path, {"a.json": b"old", "b.json": b"old"})

    def boom(*a, **k):
        raise KeyboardInterrupt

    import dualservo.io as io_mod

    monkeypatch.setattr(io_mod.os, "fsync", boom)
    with pytest.raises(KeyboardInterrupt):
        write_set(tmp_path, {"a.json": b"new", "b.json": b"new"})
    assert (tmp_path / "a.json").read_bytes() == b"old" and (tmp_path / "b.json").read_bytes() == b"old"
    assert sorted(os.listdir(tmp_path)) == ["a.json", "b.json"]


def test_problems_side_by_side_write_what_one_by_one_writes(tmp_path, capsys):
    """--jobs 2 runs the problems in processes of their own; the outputs are those of a
    run one after the other, the summary in the order given, a bad file still exit 2."""
    import json

    bad = _bad(tmp_path, 'title = "x"\nkind = "nonsense"\n')
    good = ROOT / "problems" / "seed_reproduction.toml"
    outs = {}
    for jobs in ("2", "1"):
        out = tmp_path / f"out{jobs}"
        assert main(["run", str(good), str(bad), "--out", str(out), "--jobs", jobs, "--quiet"]) == 2
        captured = capsys.readouterr()
        assert f"error: {bad}: " in captured.err and "Traceback" not in captured.err
        assert captured.out.splitlines()[1].startswith("seed_reproduction")
        doc = json.loads((out / "seed_reproduction" / "result.json").read_text())
        doc.pop("timings_s")
        outs[jobs] = doc
        assert not (out / "bad_problem").exists()
        assert not list(out.glob("**/.*.tmp")) and not list(out.glob(".plotly*"))
    assert outs["2"] == outs["1"]
    # run again side by side: kept as they are, in this process
    good_too = ROOT / "problems" / "seed_cases_rro.toml"
    assert main(["run", str(good), str(good_too), "--out", str(tmp_path / "out2"), "--jobs", "2", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["run", str(good), str(good_too), "--out", str(tmp_path / "out2"), "--jobs", "2"]) == 0
    err = capsys.readouterr().err
    assert err.count("reused ") == 2 and "finished" not in err
