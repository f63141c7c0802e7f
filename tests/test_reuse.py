"""Incremental runs: a second run of an unchanged problem keeps its outputs; a change to
the problem, to a file it names, or ``force`` recomputes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import tomli_w

from dualservo.cli import main
from dualservo.pipeline import run_problem
from dualservo.problem import read_problem_data
from dualservo.reuse import MARKER, OUTPUTS, inputs_digest

ROOT = Path(__file__).resolve().parents[1]


def _problem(tmp_path: Path) -> Path:
    """seed_cases on its nominal plant, 12 revolutions, its baseline alone, its RRO sequence
    a file of its own (so that a change to a named file can be tried)."""
    data = read_problem_data(ROOT / "problems" / "seed_cases.toml")
    data["plant_set"] = {"use": "nominal", "loop_gains": [1.0]}
    data["validation"]["revolutions"] = 12
    data["candidates"] = [c for c in data["candidates"] if c.get("role") == "baseline"]
    sequence = np.loadtxt(ROOT / "problems" / "drives" / "nss_rro_sequence.txt")
    np.savetxt(tmp_path / "rro.txt", sequence)
    nss = read_problem_data(ROOT / "problems" / "drives" / "nss_disturbances.toml")
    data["disturbances"] = nss["disturbances"]
    data["disturbances"]["rro"]["sequence_file"] = "rro.txt"
    path = tmp_path / "small.toml"
    path.write_bytes(tomli_w.dumps({k: v for k, v in data.items() if k != "extends"}).encode())
    return path


def _stamps(directory: Path) -> dict[str, int]:
    return {name: (directory / name).stat().st_mtime_ns for name in (*OUTPUTS, MARKER)}


def test_an_unchanged_problem_is_reused_and_a_changed_one_recomputed(tmp_path):
    path, out = _problem(tmp_path), tmp_path / "out"
    first = run_problem(path, out, quantisation=False)
    assert first.status in (0, 1) and not first.reused, first.errors
    stamps = _stamps(out / "small")
    again = run_problem(path, out, quantisation=False)
    assert again.reused and again.status == first.status and again.summary == first.summary
    assert _stamps(out / "small") == stamps  # nothing rewritten
    # a forced run, a changed named file, a lost output: each recomputes
    assert not run_problem(path, out, quantisation=False, force=True).reused
    rro = tmp_path / "rro.txt"
    rro.write_text(rro.read_text() + "\n")  # same numbers, other bytes: still another input
    assert not run_problem(path, out, quantisation=False).reused
    assert run_problem(path, out, quantisation=False).reused
    (out / "small" / "filters.h").unlink()
    assert not run_problem(path, out, quantisation=False).reused


def test_the_key_holds_the_options_the_files_and_the_problem(tmp_path):
    path = _problem(tmp_path)
    data = read_problem_data(path)
    key = inputs_digest(data, options={"quantisation": True})
    assert key == inputs_digest(read_problem_data(path), options={"quantisation": True})
    assert key != inputs_digest(data, options={"quantisation": False})
    changed = json.loads(json.dumps(data))
    changed["validation"]["seed"] += 1
    assert key != inputs_digest(changed, options={"quantisation": True})
    (tmp_path / "rro.txt").unlink()
    assert inputs_digest(data, options={"quantisation": True}) is None  # a named file gone: no key, a run


def test_the_cli_says_reused_and_the_index_shows_it(tmp_path, capsys, monkeypatch):
    # the fixed-point analysis left out (stubbed): this test is of the command's wiring
    monkeypatch.setattr("dualservo.pipeline.quantisation_effects", lambda *a, **k: {})
    path, out = _problem(tmp_path), tmp_path / "out"
    main(["run", str(path), "--out", str(out), "--jobs", "1", "--quiet"])
    main(["run", str(path), "--out", str(out), "--jobs", "1"])
    err = capsys.readouterr().err
    assert f"reused {out / 'small'}" in err
    assert "reused (inputs unchanged)" in (out / "index.html").read_text()
    marker = json.loads((out / "small" / MARKER).read_text())
    assert len(marker["inputs_digest"]) == 64
    main(["run", str(path), "--out", str(out), "--jobs", "1", "--force", "--quiet"])
    assert "reused (inputs unchanged)" not in (out / "index.html").read_text()
