"""Design time of every problem of kind ``feedback`` (issue 12: <= 60 s a problem on 2
cores): the design alone (dualservo.feedback.design_feedback: the H2 limit, the weights
optimised over the plant set, the reductions and the firmware-order optimisation), not
the judging that follows it in `dualservo run`. Printed as a table with each stage, the
points COBYLA evaluated and the time a point, and the load average (one run on a shared
machine: the timings are noisy).

    .venv/bin/python benchmarks/bench_feedback.py [problems/x.toml ...]
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from dualservo.feedback import design_feedback
from dualservo.pipeline import check_problem
from dualservo.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]


def feedback_problems() -> list[Path]:
    """The problems of kind ``feedback`` that `dualservo run` picks up."""
    return [p for p in sorted((ROOT / "problems").glob("*.toml")) if load_problem(p).kind == "feedback"]


def main(paths: list[Path]) -> None:
    print(f"load average {os.getloadavg()[0]:.2f} (2 cores shared); design of each kind-feedback problem")
    print(f"{'problem':<20} {'cases':>5} {'order':>5} {'points':>6} {'s/point':>7} {'tuning [s]':>10} "
          f"{'reduction [s]':>13} {'design [s]':>10} {'cpu [s]':>7}")
    for path in paths:
        built = check_problem(path)
        timings: dict = {}
        c = time.process_time()
        fd = design_feedback(built, str(path), timings)
        cpu = time.process_time() - c
        points = sum(r.evaluations for r in (fd.result, fd.reduced_result) if r is not None)
        seconds = sum(r.seconds for r in (fd.result, fd.reduced_result) if r is not None)
        print(f"{path.stem:<20} {len(fd.data.cases):>5} {fd.best.lqg.order:>5} {points:>6} "
              f"{seconds / max(points, 1):>7.2f} {timings['tuning']:>10.1f} {timings['reduction']:>13.1f} "
              f"{timings['design']:>10.1f} {cpu:>7.1f}")
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main([Path(a) for a in sys.argv[1:]] or feedback_problems())
