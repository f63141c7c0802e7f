"""The reduced configuration the constraint-regression tests run every problem in,
and the summary of a result.json they compare with ``tests/reference/*.json``.

Reduced: 20 revolutions (validation problems; a sampled-data drive's protocol: 20
revolutions in its window, 0.3 s simulated) and loop gain 1 only (the 18 Ver.2 plants),
so that every problem runs in CI; the references are recorded in exactly
this configuration by ``python -m tests.make_references``.
"""

from __future__ import annotations

from pathlib import Path

import tomli_w

from dualservo.problem import read_problem_data

ROOT = Path(__file__).resolve().parents[1]
REFERENCE_DIR = ROOT / "tests" / "reference"
REVOLUTIONS = 20
SAMPLED_DATA_DURATION_S = 0.3  # the IEEJ protocol's 0.1 s transient and a 20-revolution window (1/6 s)
LOOP_GAINS = [1.0]
# Baseline figures compared with the references: relative tolerance (the same seeds
# and code give the same numbers to rounding; this allows BLAS/solver noise only).
RTOL = 1e-6
FIGURES = ("pes_3sigma_pct", "nrpe_3sigma_pct", "rpe_pp_pct", "pzt_stroke_peak_pct")


def problem_paths() -> list[Path]:
    return sorted((ROOT / "problems").glob("*.toml"))


def reduced_problem(path: Path, out_dir: Path) -> Path:
    """The problem with ``extends`` resolved and the reduced settings, written to ``out_dir``."""
    data = read_problem_data(path)
    sub = data.get("disturbances", {}).get("subsampled")
    if sub is not None:  # the protocol sets the length: its window and duration reduced instead
        sub["window_revolutions"], sub["duration_s"] = REVOLUTIONS, SAMPLED_DATA_DURATION_S
    elif "validation" in data:
        data["validation"]["revolutions"] = REVOLUTIONS
    if data.get("kind") != "seed_reproduction":
        data.setdefault("plant_set", {})["loop_gains"] = LOOP_GAINS
    target = out_dir / path.name
    target.write_bytes(tomli_w.dumps(data).encode())
    return target


def summarise(result: dict) -> dict:
    """What a reference records: every candidate's constraint outcomes and the
    baseline's figures (nominal and worst case) and margins."""
    out = {"status": result["status"], "candidates": {}}
    for c in result["candidates"]:
        entry = {"constraints": {x["name"]: bool(x["satisfied"]) for x in c["constraints"]},
                 "closed_loop_stable": c["closed_loop_stable"]}
        if c["role"] == "baseline":
            entry["metrics"] = {k: c["metrics"].get(k) for k in FIGURES}
            entry["worst_case"] = {k: c["worst_case"].get(k) for k in FIGURES}
            entry["margins"] = c["margins"]
        out["candidates"][c["name"]] = entry
    out["seed_checks"] = {x["name"]: bool(x["pass"]) for x in result.get("seed_checks", [])}
    return out
