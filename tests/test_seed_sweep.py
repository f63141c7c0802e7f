"""validation.extra_seeds: every candidate simulated on further disturbance seeds,
locally with joblib (and on a Dask cluster through the same joblib tasks)."""

from __future__ import annotations

import json
from pathlib import Path

import tomli_w

from dualservo.pipeline import run_problem
from dualservo.problem import read_problem_data

ROOT = Path(__file__).resolve().parents[1]


def test_extra_seeds_are_simulated_and_reported(tmp_path):
    path = ROOT / "problems" / "seed_cases.toml"
    data = read_problem_data(path)
    data["plant_set"] = {"use": "nominal", "loop_gains": [1.0, 1.1]}
    data["validation"].update({"revolutions": 8, "extra_seeds": [11, 12]})
    data["candidates"] = [c for c in data["candidates"] if c["name"] in ("dual_stage", "dual_stage_rdob")]
    p = tmp_path / "sweep.toml"
    p.write_bytes(tomli_w.dumps(data).encode())
    out = run_problem(p, tmp_path / "out", jobs=2, quantisation=False)
    assert out.status in (0, 1), out.errors
    r = json.loads((tmp_path / "out" / "sweep" / "result.json").read_text())
    sweep = r["seed_sweep"]["dual_stage_rdob"]
    assert [x["seed"] for x in sweep["runs"]] == [data["validation"]["seed"], 11, 12]
    cand = next(c for c in r["candidates"] if c["name"] == "dual_stage_rdob")
    # the problem's own seed is the headline; the other seeds are other realisations
    assert sweep["runs"][0]["worst_case"] == cand["worst_case"]
    assert all(x["nominal"] is not None for x in sweep["runs"])  # the nominal plant is stable and listed first
    assert all(x["nominal"]["pes_3sigma_pct"] <= x["worst_case"]["pes_3sigma_pct"] for x in sweep["runs"])
    values = [x["worst_case"]["pes_3sigma_pct"] for x in sweep["runs"]]
    assert len(set(values)) == 3
    assert sweep["worst_pes_3sigma_pct"]["min"] == min(values) and sweep["worst_pes_3sigma_pct"]["max"] == max(values)
