"""Each stage's time (result.json ``timings_s``) of ``dualservo run`` on each problem,
this checkout against another one, measured in one run: the two interpreters take
turns on every problem, ``--repeats`` times, and the table gives the medians.

    python benchmarks/bench_stages.py --before /tmp/before-venv/bin/python [PROBLEM.toml ...]

``--before``: the python of a venv whose ``dualservo`` is the other checkout (e.g. main
at 008f18d). Default problems: the redesign problems. The machine may be shared: the
load average is printed with every run, and the medians are what to quote.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ("redesign_joint.toml", "redesign_pzt_band.toml", "redesign_vcm_q.toml", "nss_v1_redesign.toml")
RUN = "import sys; from dualservo.cli import main; sys.exit(main())"
STAGES = ("design", "convex", "refinement", "margins", "validation", "simulation_only", "quantisation", "total")


def run_once(python: str, problem: Path, out: Path) -> tuple[dict[str, float], float, float, float]:
    """``dualservo run problem`` with ``python``: its stage times, the wall and processor
    (user + system, all its threads) time of the whole process (start-up and numba's
    cache included) [s], and the load before it."""
    load = os.getloadavg()[0]
    # --force where the checkout keeps unchanged outputs (dualservo.reuse), so that every run computes
    # run outside any checkout, so that each python imports its own installed dualservo
    out.mkdir(parents=True, exist_ok=True)
    probe = subprocess.run([python, "-c", "import dualservo.reuse"], capture_output=True, cwd=out)
    force = ["--force"] if probe.returncode == 0 else []
    t, before = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([python, "-c", RUN, "run", *force, "--quiet", "--out", str(out), str(problem.resolve())],
                   check=False, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=out)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    result = out / problem.stem / "result.json"
    timings = json.loads(result.read_text())["timings_s"] if result.exists() else {}
    return timings, wall, cpu, load


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("problems", nargs="*", help="problem files (default: the redesign problems)")
    parser.add_argument("--before", required=True, help="python of the other checkout's venv")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--out", help="keep the reports here (before/, after/), to compare the results")
    args = parser.parse_args()
    problems = [Path(p) for p in args.problems] or [ROOT / "problems" / p for p in DEFAULT]
    pythons = {"before": args.before, "after": sys.executable}
    got: dict[tuple[str, str], list[dict[str, float]]] = {}
    with tempfile.TemporaryDirectory() as scratch:
        tmp = args.out or scratch
        for problem in problems:
            for rep in range(args.repeats):
                for label, python in pythons.items():
                    timings, wall, cpu, load = run_once(python, problem, Path(tmp) / label)
                    timings["process wall"], timings["process cpu"] = wall, cpu
                    got.setdefault((problem.stem, label), []).append(timings)
                    print(f"{problem.stem} {label} run {rep + 1}: {wall:.1f} s wall, {cpu:.1f} s cpu at load {load:.2f}"
                          + ("" if "total" in timings else " (no result.json: the run failed)"), flush=True)
    print(f"\nstage times [s], median of {args.repeats} run(s) each, the two checkouts in turn")
    print(f"{'problem':<20} {'stage':<16} {'before':>8} {'after':>8} {'after/before':>12}")
    for problem in problems:
        for stage in (*STAGES, "process wall", "process cpu"):
            rows = [[t[stage] for t in got[(problem.stem, label)] if stage in t] for label in pythons]
            if not all(rows):
                continue
            before, after = (float(np.median(r)) for r in rows)
            print(f"{problem.stem:<20} {stage:<16} {before:8.1f} {after:8.1f} {after / before:12.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
