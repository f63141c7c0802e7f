"""Our IEEJ 2022 simulation against the public Python port (liuzd1997/PyHDDBenchmark
8c508f5), case 1 by the benchmark's protocol: wall clock and CPU time, and their ratio.

    python benchmarks/ieej2022_port_ratio.py [--port-dir DIR --port-python PYTHON]

Ours: problems/ieej2022_example.toml built as a run builds it (numba compiled first, by
one warm-up case not timed), then the disturbances and case 1 (what the port's
Function_simulation does for one case), and the nine cases batched; then the nine cases
of the framework's LQG/LTR + RDOB design (problems/ieej2022_redesign.toml's baseline: the
decoupled structure, larger controllers than the example's), the disturbances included. The port runs only
when ``--port-dir`` (a checkout with a driver ``run_case1.py`` calling its
Function_simulation on case 1, as docs/ieej2022.md describes) and ``--port-python`` (a
throwaway venv with its pins: numpy 1.23.4, control 0.9.4, scipy 1.11.3) are given;
otherwise the ratio is to its recorded run (docs/ieej2022.md, "The public port, run
here"). The machine may be shared: the load average is printed with every timing.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import ieej2022_example as ex  # noqa: E402  (the benchmark next door)

from dualservo.pipeline import check_problem  # noqa: E402
from dualservo.validation.sampled_data import simulate_subsampled  # noqa: E402

REDESIGN = ex.PROBLEMS / "ieej2022_redesign.toml"

# The port's recorded run of case 1 (docs/ieej2022.md): 543.97 s of Function_simulation
# (544 s wall clock), 222 s of CPU, load average 4.9 to 7.3 on the 2 cores.
RECORDED_PORT_WALL_S = 544.0
RECORDED_PORT_CPU_S = 222.0


def _load() -> str:
    return f"load average {os.getloadavg()[0]:.2f}"


def ours() -> dict[str, float]:
    """Wall and CPU seconds of the disturbances + case 1, and of the disturbances + the nine cases."""
    built = ex.build_example()
    dist = ex.disturbances(built)
    ex.run_cases(built, [0], dist)  # compile and warm up, not timed
    out = {}
    for name, cases in (("case1", [0]), ("nine", list(range(9)))):
        w, c = time.perf_counter(), time.process_time()
        d = ex.disturbances(built)
        ex.run_cases(built, cases, d)
        out[f"{name}_wall_s"], out[f"{name}_cpu_s"] = time.perf_counter() - w, time.process_time() - c
    ours_built = check_problem(REDESIGN)
    design = ours_built.candidates[ours_built.baseline_name]
    simulate_subsampled(design, ours_built.cases[:1], dist, period=420)  # warm-up, not timed
    w, c = time.perf_counter(), time.process_time()
    d = ex.disturbances(ours_built)
    simulate_subsampled(design, ours_built.cases, d, period=ours_built.problem.timing.sectors)
    out["ours_nine_wall_s"], out["ours_nine_cpu_s"] = time.perf_counter() - w, time.process_time() - c
    return out


def port(port_dir: Path, python: str) -> tuple[float, float]:
    """The port's case 1 (its driver ``run_case1.py``): wall clock and the child's CPU seconds."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    w = time.perf_counter()
    subprocess.run([python, "run_case1.py"], cwd=port_dir, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - w
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--port-dir", type=Path, help="the port's checkout with its run_case1.py driver")
    ap.add_argument("--port-python", help="the Python of the port's throwaway venv")
    args = ap.parse_args()
    print(f"ours ({_load()}, {os.cpu_count()} cores):", flush=True)
    t = ours()
    print(f"  disturbances + case 1: {t['case1_wall_s']:.2f} s wall, {t['case1_cpu_s']:.2f} s CPU")
    print(f"  disturbances + nine cases: {t['nine_wall_s']:.2f} s wall, {t['nine_cpu_s']:.2f} s CPU ({_load()})")
    print(f"  the framework's LQG/LTR + RDOB, disturbances + nine cases: {t['ours_nine_wall_s']:.2f} s wall, "
          f"{t['ours_nine_cpu_s']:.2f} s CPU ({_load()})")
    if args.port_dir is not None and args.port_python:
        print(f"the port, case 1 ({_load()}):", flush=True)
        wall, cpu = port(args.port_dir, args.port_python)
        source = f"measured now ({_load()} at its end)"
    else:
        wall, cpu = RECORDED_PORT_WALL_S, RECORDED_PORT_CPU_S
        source = "its recorded run (docs/ieej2022.md; load average 4.9 to 7.3)"
    print(f"  {wall:.0f} s wall, {cpu:.0f} s CPU: {source}")
    print(f"ratio, case 1: {wall / t['case1_wall_s']:.0f}x in wall clock, {cpu / t['case1_cpu_s']:.0f}x in CPU time; "
          f"the port's case 1 against our nine cases: {wall / t['nine_wall_s']:.0f}x wall, "
          f"{cpu / t['nine_cpu_s']:.0f}x CPU")


if __name__ == "__main__":
    main()
