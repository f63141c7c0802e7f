"""The IEEJ 2022 benchmark's example controller on its nine cases, by the benchmark's
protocol (docs/ieej2022.md), beside the published figures; and the time it takes.

    python benchmarks/ieej2022_example.py [--cases 1,2,...]

Reads problems/drives/ieej2022.toml (the drive, its cases, its disturbances) and
problems/drives/ieej2022_example_controller.json (C_dv, C_dp, F_mv, F_mp) through the
problem schema (dualservo.build): the plants lifted to the PES rate with the multirate
filters folded in (design.multirate), the example's controllers as a candidate's own;
the loop run at the PES rate by validation.engine.simulate, the disturbances generated
at T_s/20 and the head position between samples replayed (validation.sampled_data).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import control
import numpy as np

from dualservo.build import build
from dualservo.datafiles import read_sequence
from dualservo.design.dualstage import DualStageDesign
from dualservo.design.lti import series
from dualservo.design.margins import Margins, margins
from dualservo.design.plants import PlantCase, discretize
from dualservo.disturbance_spec import DisturbancesSpec, SectionSpec
from dualservo.problem import parse_problem, read_problem_data
from dualservo.validation.sampled_data import SampledDataRun, SubsampledNoise, simulate_sampled_data, subsampled_noise
from dualservo.validation.stability import case_stability

DRIVES = Path(__file__).resolve().parents[1] / "problems" / "drives"

# The published figures of the example controller (docs/ieej2022.md, read off the port's plots).
PUBLISHED_3SIGMA_PCT = (13.51, 13.17, 14.08, 13.17, 12.80, 13.66, 13.88, 13.58, 14.54)
PUBLISHED_PZT_PEAK_NM = (14.33, 13.70, 14.30, 14.57, 13.76, 14.42, 14.14, 13.62, 14.12)


@dataclass(frozen=True)
class Ieej2022:
    """The drive as the simulation needs it."""

    dt: float
    sectors: int
    track_pitch_m: float
    cases: tuple[PlantCase, ...]
    design: DualStageDesign
    sources: tuple[tuple[str, SubsampledNoise], ...]
    rro_m: np.ndarray
    steps_per_sample: int
    duration_s: float
    transient_s: float
    window_revolutions: int


def _four_digits(x: np.ndarray) -> np.ndarray:
    """``x`` rounded to 4 significant digits, as the Python port prints the matrices."""
    return np.array([float(f"{v:.4g}") for v in np.ravel(x)]).reshape(np.shape(x))


def _poly(sections: list[SectionSpec]) -> np.ndarray:
    """prod of (s + w) and (s^2 + 2 zeta w s + w^2), w = 2 pi f (drive file's sections)."""
    p = np.array([1.0])
    for sec in sections:
        w = 2 * np.pi * sec.freq_hz
        p = np.polymul(p, [1.0, w] if sec.damping is None else [1.0, 2 * sec.damping * w, w * w])
    return p


def build_ieej2022(path: Path = DRIVES / "ieej2022.toml", *, port_rounding: bool = False,
                   workdir: Path | None = None) -> Ieej2022:
    """The drive through the problem schema (``dualservo.build``): its nine cases with
    the multirate filters folded in, the example controller as a candidate that brings
    its own controllers (parallel structure, input in m), and its ``[disturbances]``.

    ``port_rounding``: the controller's matrices rounded to the port's 4 digits (a copy
    of the controller file written to ``workdir``, a temporary folder by default).
    """
    data = read_problem_data(path)
    dist = DisturbancesSpec.model_validate(data.pop("disturbances"))
    controllers = path.parent / "ieej2022_example_controller.json"
    if port_rounding:
        raw = json.loads(controllers.read_text())
        for k, v in raw.items():
            if k[:4] in ("Cdv_", "Cdp_", "Fmv_", "Fmp_") and k[-1] in "ABCD":
                raw[k] = _four_digits(np.asarray(v, float)).tolist()
        controllers = Path(tempfile.mkdtemp() if workdir is None else workdir) / controllers.name
        controllers.write_text(json.dumps(raw))
        for act, prefix in (("vcm", "Fmv_"), ("pzt", "Fmp_")):
            data["plant"][act]["multirate_filter"] = {"file": str(controllers), "prefix": prefix}

    def given(prefix: str) -> dict:
        return {"file": str(controllers), "prefix": prefix, "input_unit": "m"}

    # A validation problem around the drive: its own [disturbances] are simulated here
    # (validation.sampled_data), not by the PES-rate run, so the problem gets none.
    data.update(schema=1, title="IEEJ 2022 benchmark: the example controller", kind="validation", validation={},
                disturbances={}, plant_set={"use": "nine_cases"},
                candidates=[{"name": "ieej2022_example", "role": "baseline", "pm_hat": "none",
                             "vcm_controller": given("Cdv_"), "pzt_controller": given("Cdp_")}])
    built = build(parse_problem(data, str(path)), str(path))
    sub, rro = dist.subsampled, dist.rro
    if sub is None or rro is None or rro.sequence_file is None or rro.at != "pes" or rro.sequence_unit != "nm":
        raise ValueError(f"{path}: the IEEJ drive needs [disturbances.subsampled] and an RRO sequence in nm at the PES")
    sources = tuple((s.at, SubsampledNoise(tuple(s.gain * _poly(s.numerator)), tuple(_poly(s.denominator)), s.seed,
                                           s.feedthrough))
                    for s in sub.sources)
    timing = built.problem.timing
    return Ieej2022(built.dt, timing.sectors, built.problem.drive.track_pitch_nm * 1e-9, built.cases,
                    built.candidates["ieej2022_example"], sources, read_sequence(rro.sequence_file) * 1e-9,
                    sub.steps_per_sample, sub.duration_s, sub.transient_s, sub.window_revolutions)


def run_case(drive: Ieej2022, index: int, noise: dict[str, np.ndarray] | None = None) -> SampledDataRun:
    """Case ``index`` (0-based) by the benchmark's protocol; ``noise`` the sub-step
    disturbances of :func:`disturbances` (shared between cases)."""
    noise = disturbances(drive) if noise is None else noise
    M = drive.steps_per_sample
    start = int(np.ceil(drive.transient_s / (drive.dt / M) - 1e-9))  # Function_simulation.m l. 187
    return simulate_sampled_data(
        drive.design, drive.cases[index], vcm_force=noise["vcm_input"],
        head_position_track=noise["head_position_track"], pes_track=noise["pes_track"], steps_per_sample=M,
        period=drive.sectors, track_pitch_m=drive.track_pitch_m, window_start=start,
        window_steps=M * drive.sectors * drive.window_revolutions)


def loop_margins(drive: Ieej2022, index: int) -> tuple[Margins, float]:
    """Margins of the whole open loop ``L = P_v C_v + P_p C_p`` at the PES rate (the
    lifted plants, the parallel structure) and the closed loop's spectral radius."""
    case = drive.cases[index]
    assert case.pzt is not None
    pv, pp = discretize(case.vcm, drive.dt), discretize(case.pzt, drive.dt)
    cv, cp = drive.design.bare_controller("vcm"), drive.design.bare_controller("pzt")
    loop = control.parallel(series(cv, pv), series(cp, pp))
    return margins(loop), case_stability(drive.design, case, drive.dt).spectral_radius


def disturbances(drive: Ieej2022) -> dict[str, np.ndarray]:
    """The sub-step sequences: the benchmark's round(T_sim/h) + 1 steps, padded with
    one revolution more (the simulator keeps whole revolutions after its first 10 ms)."""
    M = drive.steps_per_sample
    h = drive.dt / M
    steps = round(drive.duration_s / h) + 1
    n = -(-steps // M) + drive.sectors
    out = {"vcm_input": np.zeros(n * M), "head_position_track": np.zeros(n * M)}
    for at, src in drive.sources:
        y = subsampled_noise(src, h, n * M)
        if at == "vcm_input":
            out["vcm_input"] += y
        else:
            out["head_position_track"] += y / drive.track_pitch_m
    out["pes_track"] = np.resize(drive.rro_m, n) / drive.track_pitch_m
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="1,2,3,4,5,6,7,8,9", help="case numbers, comma-separated")
    ap.add_argument("--port-rounding", action="store_true",
                    help="the controller's matrices to the 4 digits the Python port prints")
    args = ap.parse_args()
    t0 = time.perf_counter()
    drive = build_ieej2022(port_rounding=args.port_rounding)
    noise = disturbances(drive)
    t1 = time.perf_counter()
    print(f"drive and disturbances built in {t1 - t0:.2f} s ({noise['pes_track'].size} PES samples, "
          f"{noise['vcm_input'].size} sub-steps)")
    print("case  3sigma [%TP]  published   3sigma [nm]  PZT peak [nm]  published   (at PES instants: %TP, nm)"
          "   consistency [track]  time   GM [dB] at [Hz]  PM at the first crossover [deg] at [Hz]  smallest PM [deg]"
          "  closed-loop radius")
    for c in (int(x) for x in args.cases.split(",")):
        t = time.perf_counter()
        r = run_case(drive, c - 1, noise)
        f = r.figures
        pct = f.y_c_3sigma_m / drive.track_pitch_m * 100
        print(f"{c:4d}  {pct:12.3f}  {PUBLISHED_3SIGMA_PCT[c - 1]:9.2f}   {f.y_c_3sigma_m * 1e9:11.3f}  "
              f"{f.pzt_peak_m * 1e9:13.3f}  {PUBLISHED_PZT_PEAK_NM[c - 1]:9.2f}   "
              f"({f.y_c_3sigma_pes_m / drive.track_pitch_m * 100:.3f}, {f.pzt_peak_pes_m * 1e9:.3f})   "
              f"{r.pes_consistency:.2e}  {time.perf_counter() - t:.2f} s{'  DIVERGED' if r.diverged else ''}", end="")
        m, radius = loop_margins(drive, c - 1)
        first = m.gain_crossings[0]
        print(f"  {m.gain_margin_db:.2f} at {m.gain_margin_hz:.0f}  {first.margin:.1f} at {first.freq_hz:.0f}"
              f"  {m.phase_margin_deg:.1f} at {m.phase_margin_hz:.0f}  {radius:.6f}")
    print(f"total {time.perf_counter() - t0:.2f} s")


if __name__ == "__main__":
    main()
