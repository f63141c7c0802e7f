"""dualservo: run design problems and write their reports, or check problem files.

``dualservo run [PROBLEM.toml ...] [--out DIR] [--jobs N] [--force] [--executor local|dask://HOST:PORT]``
and ``dualservo check FILE ...``.

A thin shell: parse, call, print. Exit status 0 when every problem ran and every
constraint holds, 1 when a constraint does not hold, 2 for bad input.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    pass

__all__ = ["main"]


def _problems(paths: list[str]) -> list[Path]:
    if paths:
        return [Path(p) for p in paths]
    return sorted(Path("problems").glob("*.toml"))


def _cmd_run(args: argparse.Namespace) -> int:
    from dualservo.pipeline import run_problems, write_index

    out = Path(args.out)
    status = 0
    rows = []
    reused: set[str] = set()
    paths = _problems(args.problems)
    if not paths:
        print("error: problems: no problem files given and none in problems/", file=sys.stderr)
        return 2
    from dualservo.executor import ExecutorError, executor

    try:
        with executor(args.executor) as threads:
            jobs = args.jobs if threads is None else max(threads, 2)
            # problems side by side on this machine's processes; on a cluster one at a time,
            # each one's sweeps on its workers
            side_by_side = threads is None and args.jobs > 1 and len(paths) > 1
            if side_by_side and not args.quiet:
                print(f"running {len(paths)} problems, up to {min(args.jobs, len(paths))} at once ...",
                      file=sys.stderr, flush=True)
            outcomes = run_problems(paths, out, jobs=jobs, side_by_side=side_by_side, progress=not args.quiet,
                                    force=args.force, started=None if args.quiet else _announce)
            finished = {}
            for outcome in outcomes:
                finished[outcome.path] = outcome
                if outcome.reused:
                    reused.add(outcome.name)
                if not args.quiet and outcome.reused:
                    print(f"reused {out / outcome.name}: inputs unchanged since it was written (--force "
                          "recomputes)", file=sys.stderr, flush=True)
                elif not args.quiet and side_by_side:
                    print(f"finished {outcome.path}", file=sys.stderr, flush=True)
                for line in outcome.errors:
                    print(line, file=sys.stderr)
            for path in paths:  # the summary in the order given
                outcome = finished[str(path)]
                status = max(status, outcome.status)
                rows += [(outcome.name, s) for s in outcome.summary]
    except ExecutorError as exc:
        print(f"error: --executor: {exc}", file=sys.stderr)
        return 2
    write_index(out, frozenset(reused))
    if rows:
        _print_summary(rows)
    return status


def _announce(path: Path) -> None:
    print(f"running {path} ...", file=sys.stderr, flush=True)


def _print_summary(rows) -> None:
    head = ("problem", "candidate", "PES3s worst [%TP]", "RPEpp worst [%TP]", "stroke peak [%TP]", "constraints")
    sampled = any("head_position_3sigma_pct" in s for _, s in rows)  # the IEEJ protocol's figure of merit
    if sampled:
        head = (*head[:2], "head 3s worst [%TP]", *head[2:])
    lines = [head]
    for prob, s in rows:
        figures = [_f(s.get("pes_3sigma_pct")), _f(s.get("rpe_pp_pct")), _f(s.get("pzt_stroke_peak_pct"))]
        if sampled:
            figures.insert(0, _f(s.get("head_position_3sigma_pct")))
        lines.append((prob, s["candidate"], *figures, "held" if s.get("constraints_held") else "NOT held"))
    widths = [max(len(r[i]) for r in lines) for i in range(len(head))]
    for r in lines:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)))


def _f(x) -> str:
    return "-" if x is None else f"{x:.3f}"


def _cmd_check(args: argparse.Namespace) -> int:
    from dualservo.pipeline import check_problem
    from dualservo.problem import ProblemError

    status = 0
    for path in _problems(args.problems):
        try:
            # stderr carries the error lines only: numpy's and scipy's overflow warnings on
            # the values being judged are not verdicts (a run shows them for a file it runs)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                check_problem(path)
            print(f"ok: {path}")
        except ProblemError as exc:
            for line in exc.lines():
                print(line, file=sys.stderr)
            status = 2
    return status


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="dualservo", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run design problems and write their reports")
    run.add_argument("problems", nargs="*", help="problem files (default: problems/*.toml)")
    run.add_argument("--out", default="reports", help="output folder (default: reports/)")
    run.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                     help="processes: up to N problems side by side (each one's sweeps in its own process), "
                     "or one problem's sweeps on up to N workers (default: all cores)")
    run.add_argument("--quiet", action="store_true", help="no progress output")
    run.add_argument("--force", action="store_true",
                     help="recompute every problem, even one whose inputs are those of its outputs")
    run.add_argument("--executor", default="local",
                     help="where sweeps run: 'local' (joblib, default) or 'dask://HOST:PORT' (a Dask scheduler)")
    run.set_defaults(func=_cmd_run)
    check = sub.add_parser("check", help="validate problem files without running them")
    check.add_argument("problems", nargs="*")
    check.set_defaults(func=_cmd_check)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("interrupted: outputs of unfinished problems were not written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
