"""The fixed-point analysis per problem, before and after: the time of
``validation.quantisation.quantisation_effects`` (result.json ``quantisation``) on each
problem's candidates, today's code beside the code at ``--before``.

    python benchmarks/bench_quantisation.py [PROBLEM.toml ...] [--before REV] [--repeat N]

Default problems: seed_cases (6 candidates, 54 cases), nss_v2_cases and redesign_vcm_q
(a redesign's or feedback redesign's designs come from running it once, here).
``--before`` (default 008f18d, the head before the vectorised analysis) extracts that
revision with ``git archive`` into a temporary folder and runs the same timing there in
a subprocess, on the designs that revision makes of its problem files of the same names
(the same designs where neither the files nor the design code changed in between). It
prints the median of ``--repeat`` runs (wall and CPU, one BLAS thread for both
revisions), the closed-loop simulation of the quantised loops (new, after only) and the
machine's load: on a shared machine the wall times are noisy, the CPU times less so.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ["problems/seed_cases.toml", "problems/nss_v2_cases.toml", "problems/redesign_vcm_q.toml"]


def _designs(path: str):
    """``(designs, filters_doc, args)`` of a problem: its candidates as judged (a
    redesign's or feedback redesign's run once) and what quantisation_effects takes."""
    from dualservo.build import build
    from dualservo.export import filters_document
    from dualservo.pipeline import RUNNERS
    from dualservo.problem import load_problem

    built = build(load_problem(path), path)
    designs = dict(built.candidates)
    if built.problem.kind in ("redesign", "feedback"):  # the candidates a run makes
        designs = RUNNERS[built.problem.kind](built, path, {}, jobs=1, progress=False, cache=None).designs
    built = replace(built, candidates=designs)
    limits = {c.name: c.limit for c in built.problem.constraints}
    args = dict(vcm_plant=built.vcm_plant, pzt_plant=built.pzt_plant, cases=built.cases, dt=built.dt,
                period=built.problem.timing.sectors, baseline=built.baseline_name,
                peak_sensitivity_limit_db=limits.get("peak_sensitivity_db"))
    return built, designs, filters_document(built), args


def _time(payload: dict, repeat: int) -> tuple[float, float]:
    """Median wall and CPU seconds of quantisation_effects on ``payload``."""
    from threadpoolctl import threadpool_limits

    from dualservo.validation.quantisation import quantisation_effects

    walls, cpus = [], []
    with threadpool_limits(1):  # both revisions alike; idle BLAS threads only spin on a shared machine
        for _ in range(repeat):
            w, c = time.perf_counter(), time.process_time()
            quantisation_effects(payload["designs"], payload["filters"], **payload["args"])
            walls.append(time.perf_counter() - w)
            cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus)


def _payload(path: str) -> dict:
    """What :func:`_time` times for one problem, made by the code imported."""
    _, designs, filters, args = _designs(path)
    return {"designs": designs, "filters": filters, "args": args}


def _child(problems: str, repeat: int) -> None:
    import dualservo.validation.quantisation as q

    shim = os.environ["PYTHONPATH"]
    if not Path(q.__file__).is_relative_to(shim):  # the editable install would give today's code
        raise SystemExit(f"the earlier revision was not imported: {q.__file__} is not under {shim}")
    for path in problems.split(os.pathsep):
        wall, cpu = _time(_payload(path), repeat)
        print(f"{Path(path).stem} {wall} {cpu}", flush=True)


def _before(rev: str, problems: list[str], repeat: int) -> dict[str, tuple[float, float]]:
    """Time the code at ``rev`` on the same problems, in a subprocess: the problem files
    of that name at ``rev`` (which its code reads), those missing there left out. It
    makes its own designs (a redesign's run once there too): designs hold closures,
    which do not pickle."""
    with tempfile.TemporaryDirectory(prefix="bench_quantisation_") as tmp:
        tree, shim = Path(tmp) / "tree", Path(tmp) / "shim" / "dualservo"
        tree.mkdir()
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
        # the installed layout: dualservo/, with design/ and validation/ inside it
        shim.mkdir(parents=True)
        for item in (tree / "dualservo").iterdir():
            (shim / item.name).symlink_to(item)
        (shim / "design").symlink_to(tree / "design")
        (shim / "validation").symlink_to(tree / "validation")
        env = {**os.environ, "PYTHONPATH": str(shim.parent)}
        there = [str(tree / "problems" / Path(p).name) for p in problems if (tree / "problems" / Path(p).name).exists()]
        if not there:
            return {}
        out = subprocess.run([sys.executable, __file__, "--child", os.pathsep.join(there), "--repeat", str(repeat)],
                             check=True, capture_output=True, text=True, env=env, cwd=tmp).stdout
    return {line.split()[0]: (float(line.split()[1]), float(line.split()[2])) for line in out.splitlines()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problems", nargs="*", default=DEFAULT)
    ap.add_argument("--before", default="008f18d", help="revision to compare with ('' for none)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        _child(a.child, a.repeat)
        return

    from dualservo.validation.quantised_loops import QUANTISED_REVOLUTIONS, quantised_closed_loops
    from dualservo.validation.sampled_data import SampledDataModel
    from dualservo.validation.study import make_disturbances

    payloads, info, loops = {}, {}, {}
    paths = [str(ROOT / p) if not Path(p).is_absolute() else p for p in a.problems]
    for p, path in zip(a.problems, paths):
        built, designs, filters, args = _designs(path)
        name = Path(p).stem
        payloads[name] = {"designs": designs, "filters": filters, "args": args}
        info[name] = (len(designs), len(built.cases))
        spec = built.problem.validation
        # as dualservo.pipeline simulates them (not under a sampled-data protocol)
        if spec is not None and built.disturbances is not None and not isinstance(built.disturbances, SampledDataModel):
            dist = make_disturbances(built.disturbances, min(spec.revolutions, QUANTISED_REVOLUTIONS), built.dt,
                                     built.problem.timing.sectors)
            quantised_closed_loops(designs, filters, built.cases, dist, period=built.problem.timing.sectors,
                                   stroke_limit_track=spec.stroke_limit_track, saturate=spec.saturate)  # compiles
            t = time.perf_counter()
            quantised_closed_loops(designs, filters, built.cases, dist, period=built.problem.timing.sectors,
                                   stroke_limit_track=spec.stroke_limit_track, saturate=spec.saturate)
            loops[name] = time.perf_counter() - t
    after = {name: _time(payload, a.repeat) for name, payload in payloads.items()}
    before = _before(a.before, paths, a.repeat) if a.before else {}
    load = os.getloadavg()
    print(f"quantisation analysis (result.json 'quantisation'), median of {a.repeat}; "
          f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores")
    head = (f"{'problem':<20}{'cand.':>6}{'cases':>6}{'before wall':>13}{'before CPU':>12}{'after wall':>12}"
            f"{'after CPU':>11}{'speed-up':>10}{'closed loop':>13}")
    print(head)
    print("-" * len(head))
    for name, (wall, cpu) in after.items():
        b = before.get(name)
        nc, ncase = info[name]
        cl = f"{loops[name]:.2f}" if name in loops else "-"
        print(f"{name:<20}{nc:>6}{ncase:>6}{(f'{b[0]:.2f}' if b else '-'):>13}{(f'{b[1]:.2f}' if b else '-'):>12}"
              f"{wall:>12.2f}{cpu:>11.2f}{(f'{b[0] / wall:.1f}x' if b else '-'):>10}{cl:>13}")
    print(f"(seconds; 'closed loop': the quantised loops' simulation on the plant set, "
          f"{QUANTISED_REVOLUTIONS} revolutions, float + Q15 + Q31 per candidate, after only)")


if __name__ == "__main__":
    main()
