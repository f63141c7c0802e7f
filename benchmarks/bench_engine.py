"""PES samples per second of the compiled simulator on the seed loop (the dual-stage
design with both RDOBs, seed_cases' 54 plant cases) and on the same loop with a
401-tap PZT numerator; its floating-point operations per PES sample and their rate as
a fraction of this machine's measured peak; python-control's forced_response on the
same closed loop for scale.

Run: python benchmarks/bench_engine.py [--before PYTHON]   (or `make bench`).

``--before PYTHON`` runs the same two simulations, on the same inputs, with another
checkout's interpreter (a venv whose ``dualservo`` is that checkout, e.g. main at
008f18d), in turn with this one, and prints both rates and the largest difference of
the results: 0 when the two engines agree to the last bit. Prints what it measured,
with the load average (the machine is shared: repeats and their median).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REPEATS = 5
REVOLUTIONS = 1000
PERIOD = 220
HALF_TAPS = 200  # K of the long PZT numerator: 2K + 1 = 401 taps, as redesign_joint's


def loops(c: np.ndarray | None = None):
    """The built seed_cases problem, the two designs (seed loop, and with the 401-tap PZT
    numerator), the long numerator's cosine coefficients and the disturbances. The
    numerator is the least-squares 401-tap fit of the seed's own PZT numerator q0 bp
    (so the loop behaves as the seed's), or ``c`` as given."""
    from dualservo.build import build
    from dualservo.design.redesign import with_numerator
    from dualservo.problem import load_problem
    from dualservo.validation.disturbances import generate

    b = build(load_problem(ROOT / "problems" / "seed_cases.toml"))
    seed = b.candidates["dual_stage_rdob"]
    if c is None:
        from dualservo.design.convex import cosine_fit

        f = np.linspace(1.0, 0.5 / b.dt - 1.0, 4000)
        c = cosine_fit(f, np.real(seed.pzt_dob.q_filter.h_response(f, b.dt)), b.dt, HALF_TAPS)
    long = with_numerator(seed, "pzt", c, f"seed loop, {2 * HALF_TAPS + 1}-tap PZT numerator")
    return b, {"seed loop": seed, f"{2 * HALF_TAPS + 1}-tap PZT numerator": long}, c, \
        generate(replace(b.disturbances, seed=1), b.dt, PERIOD * REVOLUTIONS)


def timed_runs(c: np.ndarray) -> dict:
    """Simulate each design REPEATS times on the 54 cases (two threads, the problem's
    stroke limit); returns the times and the first run's per-case statistics and
    nominal traces. ``c``: the long numerator's coefficients (the same for both engines)."""
    from dualservo.validation.disturbances import generate
    from dualservo.validation.engine import simulate

    b, designs, _, dist = loops(c)
    stroke = b.problem.validation.stroke_limit_track
    cases = list(b.cases)
    out: dict = {"cases": len(cases), "samples": dist.n}
    for name, d in designs.items():
        simulate(d, cases[:2], generate(replace(b.disturbances, seed=1), b.dt, 10 * PERIOD), period=PERIOD)  # compile
        times, sim = [], None
        for _ in range(REPEATS):
            t = time.perf_counter()
            s = simulate(d, cases, dist, period=PERIOD, chunks=2, stroke_limit_track=stroke)
            times.append(time.perf_counter() - t)
            sim = sim or s
        out[name] = {"times": times, "stats": sim.stats, "sector_sq": sim.sector_sq, **sim.recorded}
    return out


def fma_peak() -> float:
    """Floating-point operations per second [FLOP/s] of a numba loop of independent
    multiply-add chains, one thread a core, each timed by its own CPU time (so that
    other work on a shared machine does not lower it), summed over the cores: the peak
    this compiler reaches here (vector width and units as numba's LLVM targets them)."""
    from numba import njit

    @njit(fastmath={"contract"}, nogil=True)
    def chains(x, out, a, b, reps):
        for _ in range(reps):
            for i in range(x.shape[0]):
                v = x[i]
                for _k in range(32):
                    v = v * a + b
                out[i] = v

    x = np.linspace(0.0, 1.0, 1024)
    chains(x, np.empty_like(x), 0.999, 1e-3, 1)
    reps = 2000

    def one() -> float:
        t = time.thread_time()
        chains(x, np.empty_like(x), 0.999, 1e-3, reps)
        return reps * x.size * 32 * 2 / (time.thread_time() - t)

    n_cores = os.cpu_count() or 1
    with ThreadPoolExecutor(n_cores) as pool:
        return max(sum(pool.map(lambda _: one(), range(n_cores))) for _ in range(5))


def nominal_peak() -> tuple[float, str]:
    """The peak from the CPU's flags and clock [FLOP/s]: cores x clock x 2 multiply-add
    units x 4 doubles (AVX2's 256-bit vectors, what numba's LLVM emits here) x 2."""
    mhz = [float(line.split(":")[1]) for line in Path("/proc/cpuinfo").read_text().splitlines()
           if line.startswith("cpu MHz")]
    flags = next((line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags")), "")
    if not mhz or " fma" not in flags:
        return float("nan"), "no clock or FMA flag in /proc/cpuinfo"
    cores = os.cpu_count() or 1
    return cores * np.mean(mhz) * 1e6 * 2 * 4 * 2, f"{cores} cores x {np.mean(mhz):.0f} MHz x 2 FMA units x 4 x 2"


def forced_response_rate(b, design, dist) -> tuple[float, int]:
    import control

    from dualservo.design.plants import discretize

    n_fr = PERIOD * 20
    cl = design.closed_loop(discretize(b.cases[0].vcm, b.dt), discretize(b.cases[0].pzt, b.dt))
    U = np.vstack([dist.force_A[:n_fr], dist.output_track[:n_fr], dist.noise_track[:n_fr]])
    t = time.perf_counter()
    control.forced_response(cl, U=U)
    return n_fr / (time.perf_counter() - t), cl.nstates


def load() -> str:
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", help="python of another checkout, run on the same inputs for comparison")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:  # run by a parent with --before: this interpreter's engine, results to a file
        res = timed_runs(np.load(args.worker + ".in.npy"))
        np.save(args.worker, res, allow_pickle=True)
        return
    from dualservo.validation.engine import flops_per_sample

    b, designs, c, dist = loops()
    print(f"{load()} before")
    runs = {"this checkout": timed_runs(c)}
    if args.before:
        with tempfile.TemporaryDirectory() as tmp:
            path = str(Path(tmp) / "before.npy")
            np.save(path + ".in.npy", c)
            subprocess.run([args.before, __file__, "--worker", path], check=True, cwd=tmp)
            runs["--before"] = np.load(path, allow_pickle=True).item()
    print(f"{load()} after")
    peak = fma_peak()
    nominal, how = nominal_peak()
    n_samples = len(b.cases) * dist.n
    print(f"\n{len(b.cases)} plant cases x {dist.n} samples = {n_samples:,} PES samples a run, two threads, "
          f"{REPEATS} runs each (median)")
    print(f"peak: {peak / 1e9:.1f} GFLOP/s measured (a numba multiply-add loop on all cores); "
          f"{nominal / 1e9:.1f} GFLOP/s nominal ({how})")
    for name, d in designs.items():
        fl = flops_per_sample(d, list(b.cases), b.dt)
        print(f"\n{name}: {fl.total} FLOP per PES sample ("
              + ", ".join(f"{k} {v}" for k, v in fl.parts.items()) + ")")
        for label, r in runs.items():
            t = float(np.median(r[name]["times"]))
            rate = n_samples / t
            print(f"  {label:>14}: {', '.join(f'{x:.2f}' for x in r[name]['times'])} s -> {rate / 1e6:6.2f} M PES "
                  f"samples/s, {rate * fl.total / 1e9:5.1f} GFLOP/s = {rate * fl.total / peak:5.1%} of the measured "
                  f"peak ({int(np.sum(r[name]['stats'][8] > 0))} of {len(b.cases)} cases saturate)")
        if "--before" in runs:
            mine, theirs = runs["this checkout"][name], runs["--before"][name]
            worst = max(float(np.nanmax(np.abs(np.asarray(mine[k]) - np.asarray(theirs[k]))))
                        for k in ("stats", "sector_sq", "pes", "pzt", "uv", "um"))
            same = all(np.array_equal(mine[k], theirs[k], equal_nan=True)
                       for k in ("stats", "sector_sq", "pes", "pzt", "uv", "um"))
            speed = float(np.median(theirs["times"]) / np.median(mine["times"]))
            print(f"  {speed:.2f}x the --before engine; results {'identical to the last bit' if same else 'DIFFER'}"
                  f" (largest difference {worst:.1e})")
    rate_fr, n_states = forced_response_rate(b, designs["seed loop"], dist)
    seed_rate = n_samples / float(np.median(runs["this checkout"]["seed loop"]["times"]))
    print(f"\nforced_response: the {n_states}-state closed loop at {rate_fr:,.0f} samples/s; "
          f"the engine on the seed loop {seed_rate / rate_fr:,.0f}x that")


if __name__ == "__main__":
    sys.exit(main())
