"""Record tests/reference/<problem>.json: every problem run in the reduced
configuration of tests/regression_config.py, summarised.

    .venv/bin/python -m tests.make_references [PROBLEM_STEM ...]

Run it after a deliberate change of a design, read the diff of tests/reference/, and
commit it with the change that explains it. With problem stems, only those problems
are recorded (a new problem's first reference, without re-recording the others).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from datetime import date
from pathlib import Path

from dualservo.pipeline import run_problem
from dualservo.validation.cache import RunCache
from tests.regression_config import REFERENCE_DIR, REVOLUTIONS, ROOT, problem_paths, reduced_problem, summarise


def main(only: list[str] | None = None) -> None:
    REFERENCE_DIR.mkdir(exist_ok=True)
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    if dirty:
        commit += " plus uncommitted changes (the tree of the commit that records this file)"
    cache = RunCache()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for path in problem_paths():
            if only and path.stem not in only:
                continue
            p = reduced_problem(path, tmp)
            run_problem(p, tmp / "out", jobs=2, cache=cache, quantisation=False)
            result = json.loads((tmp / "out" / path.stem / "result.json").read_text())
            ref = summarise(result)
            ref["how"] = (f"python -m tests.make_references at commit {commit} on {date.today()}: "
                          f"problems/{path.name} with {REVOLUTIONS} revolutions and loop gain 1 only")
            (REFERENCE_DIR / f"{path.stem}.json").write_text(json.dumps(ref, indent=1, sort_keys=True) + "\n")
            print(f"{path.stem}: {ref['status']}")


if __name__ == "__main__":
    main(sys.argv[1:] or None)
