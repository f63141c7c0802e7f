"""The IEEJ 2022 benchmark's example controller on its nine cases, by the benchmark's
protocol (docs/ieej2022.md), beside the published figures; and the time it takes.

    python benchmarks/ieej2022_example.py [--cases 1,2,...] [--port-rounding] [--one-by-one]

Reads problems/ieej2022_example.toml (which extends problems/drives/ieej2022.toml: the
drive, its nine cases, its disturbances, the example's C_dv, C_dp and the multirate
filters F_mv, F_mp) through the problem schema (dualservo.pipeline.check_problem, as
`dualservo run` does); the disturbances generated at T_s/20 (validation.sampled_data),
then the nine cases batched (validation.sampled_data.simulate_subsampled: one engine
call per VCM plant, the replays between samples in threads). ``--one-by-one`` also runs
each case in an engine call of its own (simulate_sampled_data, the code's reference)
and prints the largest difference. Timings: wall clock and this process's CPU time,
with the load average (the machine may be shared).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import control
import numpy as np

from dualservo.build import Built, build
from dualservo.design.lti import series
from dualservo.design.margins import Margins, margins
from dualservo.design.plants import discretize
from dualservo.pipeline import check_problem
from dualservo.problem import parse_problem, read_problem_data
from dualservo.validation.sampled_data import (
    SampledDataRun,
    SubsampledDisturbances,
    generate_subsampled,
    simulate_sampled_data,
    simulate_subsampled,
)
from dualservo.validation.stability import case_stability

PROBLEMS = Path(__file__).resolve().parents[1] / "problems"
EXAMPLE = PROBLEMS / "ieej2022_example.toml"
CANDIDATE = "ieej2022_example"

# The published figures of the example controller (docs/ieej2022.md, read off the port's plots).
PUBLISHED_3SIGMA_PCT = (13.51, 13.17, 14.08, 13.17, 12.80, 13.66, 13.88, 13.58, 14.54)
PUBLISHED_PZT_PEAK_NM = (14.33, 13.70, 14.30, 14.57, 13.76, 14.42, 14.14, 13.62, 14.12)


def _four_digits(x: np.ndarray) -> np.ndarray:
    """``x`` rounded to 4 significant digits, as the Python port prints the matrices."""
    return np.array([float(f"{v:.4g}") for v in np.ravel(x)]).reshape(np.shape(x))


def build_example(*, port_rounding: bool = False, workdir: Path | None = None) -> Built:
    """problems/ieej2022_example.toml built as a run builds it; ``port_rounding``: the
    controllers' and multirate filters' matrices rounded to the port's 4 digits (a copy
    of the controller file written to ``workdir``, a temporary folder by default)."""
    if not port_rounding:
        return check_problem(EXAMPLE)
    data = read_problem_data(EXAMPLE)
    original = Path(data["candidates"][0]["vcm_controller"]["file"])
    raw = json.loads(original.read_text())
    for k, v in raw.items():
        if k[:4] in ("Cdv_", "Cdp_", "Fmv_", "Fmp_") and k[-1] in "ABCD":
            raw[k] = _four_digits(np.asarray(v, float)).tolist()
    rounded = Path(tempfile.mkdtemp() if workdir is None else workdir) / original.name
    rounded.write_text(json.dumps(raw))
    for act in ("vcm", "pzt"):
        data["plant"][act]["multirate_filter"]["file"] = str(rounded)
        data["candidates"][0][f"{act}_controller"]["file"] = str(rounded)
    return build(parse_problem(data, str(EXAMPLE)), str(EXAMPLE))


def disturbances(built: Built) -> SubsampledDisturbances:
    """The sub-step realisation of the drive's ``[disturbances.subsampled]``."""
    return generate_subsampled(built.disturbances, built.dt, built.problem.timing.sectors)


def run_cases(built: Built, indices: list[int], dist: SubsampledDisturbances) -> tuple[SampledDataRun, ...]:
    """Cases ``indices`` (0-based) batched, by the benchmark's protocol."""
    return simulate_subsampled(built.candidates[CANDIDATE], [built.cases[i] for i in indices], dist,
                               period=built.problem.timing.sectors)


def run_case(built: Built, index: int, dist: SubsampledDisturbances) -> SampledDataRun:
    """Case ``index`` (0-based) in an engine call of its own."""
    return simulate_sampled_data(built.candidates[CANDIDATE], built.cases[index], dist,
                                 period=built.problem.timing.sectors)


def loop_margins(built: Built, index: int) -> tuple[Margins, float]:
    """Margins of the whole open loop ``L = P_v C_v + P_p C_p`` at the PES rate (the
    lifted plants, the parallel structure) and the closed loop's spectral radius."""
    case, design = built.cases[index], built.candidates[CANDIDATE]
    assert case.pzt is not None
    pv, pp = discretize(case.vcm, built.dt), discretize(case.pzt, built.dt)
    loop = control.parallel(series(design.bare_controller("vcm"), pv), series(design.bare_controller("pzt"), pp))
    return margins(loop), case_stability(design, case, built.dt).spectral_radius


def _clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="1,2,3,4,5,6,7,8,9", help="case numbers, comma-separated")
    ap.add_argument("--port-rounding", action="store_true",
                    help="the controller's matrices to the 4 digits the Python port prints")
    ap.add_argument("--one-by-one", action="store_true", help="also each case in an engine call of its own")
    ap.add_argument("--no-margins", action="store_true", help="skip the loop analysis")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} (1 min), {os.cpu_count()} cores")
    w0, c0 = _clock()
    built = build_example(port_rounding=args.port_rounding)
    w1, c1 = _clock()
    dist = disturbances(built)
    w2, c2 = _clock()
    pitch_nm = built.problem.drive.track_pitch_nm
    cases = [int(x) - 1 for x in args.cases.split(",")]
    runs = run_cases(built, cases, dist)
    w3, c3 = _clock()
    print(f"built in {w1 - w0:.2f} s; disturbances ({dist.n} PES samples, {dist.vcm_input.size} sub-steps) "
          f"{w2 - w1:.2f} s wall, {c2 - c1:.2f} s CPU; {len(cases)} cases batched {w3 - w2:.2f} s wall, "
          f"{c3 - c2:.2f} s CPU; disturbances + cases {w3 - w1:.2f} s wall, {c3 - c1:.2f} s CPU")
    print("case  3sigma [%TP]  published   3sigma [nm]  PZT peak [nm]  published   (at PES instants: %TP, nm)"
          "   consistency [track]")
    for i, r in zip(cases, runs):
        f = r.figures
        print(f"{i + 1:4d}  {100 * f.head_position_3sigma:12.3f}  {PUBLISHED_3SIGMA_PCT[i]:9.2f}   "
              f"{pitch_nm * f.head_position_3sigma:11.3f}  {pitch_nm * f.pzt_peak:13.3f}  "
              f"{PUBLISHED_PZT_PEAK_NM[i]:9.2f}   ({100 * f.head_position_3sigma_pes:.3f}, "
              f"{pitch_nm * f.pzt_peak_pes:.3f})   {r.pes_consistency:.2e}{'  DIVERGED' if r.diverged else ''}")
    if args.one_by_one:
        w, c = _clock()
        single = [run_case(built, i, dist) for i in cases]
        w4, c4 = _clock()
        diff = max(max(abs(a.figures.head_position_3sigma / b.figures.head_position_3sigma - 1),
                       abs(a.figures.pzt_peak / b.figures.pzt_peak - 1)) for a, b in zip(runs, single))
        print(f"one case a call: {w4 - w:.2f} s wall, {c4 - c:.2f} s CPU; largest relative difference to the "
              f"batched figures {diff:.2e}")
    if not args.no_margins:
        print("case  GM [dB] at [Hz]  PM at the first crossover [deg] at [Hz]  smallest PM [deg] at [Hz]"
              "  closed-loop radius")
        for i in cases:
            m, radius = loop_margins(built, i)
            first = m.gain_crossings[0]
            print(f"{i + 1:4d}  {m.gain_margin_db:.2f} at {m.gain_margin_hz:.0f}  {first.margin:.1f} at "
                  f"{first.freq_hz:.0f}  {m.phase_margin_deg:.1f} at {m.phase_margin_hz:.0f}  {radius:.6f}")
    print(f"total {time.perf_counter() - w0:.2f} s")


if __name__ == "__main__":
    main()
