"""Constraint regression: every problems/*.toml, run in the reduced configuration of
tests/regression_config.py, keeps every constraint that held when its reference was
recorded, and its baseline's figures match the reference."""

from __future__ import annotations

import json

import pytest

from tests.regression_config import FIGURES, REFERENCE_DIR, RTOL, problem_paths, summarise


@pytest.mark.parametrize("path", problem_paths(), ids=lambda p: p.stem)
def test_problem_against_its_reference(path, reduced_runs):
    ref_file = REFERENCE_DIR / f"{path.stem}.json"
    assert ref_file.is_file(), f"no reference for {path.name}: run python -m tests.make_references"
    ref = json.loads(ref_file.read_text())
    outcome, out = reduced_runs(path)  # shared with tests/test_firmware_cmsis.py (conftest.py)
    assert outcome.status in (0, 1), outcome.errors
    got = summarise(json.loads((out / "result.json").read_text()))
    assert set(got["candidates"]) == set(ref["candidates"])
    for name, r in ref["candidates"].items():
        g = got["candidates"][name]
        lost = [c for c, held in r["constraints"].items() if held and not g["constraints"].get(c, False)]
        assert not lost, f"{path.stem}/{name}: constraints that held at recording no longer hold: {lost}"
        if r["closed_loop_stable"]:
            assert g["closed_loop_stable"], f"{path.stem}/{name} is no longer stable on every plant"
        for block in ("metrics", "worst_case"):
            for k in FIGURES if block in r else ():
                if r[block][k] is None:
                    continue
                assert g[block][k] == pytest.approx(r[block][k], rel=RTOL), f"{path.stem}/{name} {block}.{k}"
    lost = [c for c, ok in ref["seed_checks"].items() if ok and not got["seed_checks"].get(c, False)]
    assert not lost, f"{path.stem}: seed checks that passed at recording now fail: {lost}"
