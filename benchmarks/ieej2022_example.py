"""The IEEJ 2022 benchmark's example controller on its nine cases, by the benchmark's
protocol (docs/ieej2022.md), beside the published figures; and the time it takes.

    python benchmarks/ieej2022_example.py [--cases 1,2,...]

Reads problems/drives/ieej2022.toml (the drive, its cases, its disturbances) and
problems/drives/ieej2022_example_controller.json (C_dv, C_dp, F_mv, F_mp) directly and
builds everything with the design and validation modules: the plants lifted to the PES
rate with the multirate filters folded in (design.multirate), the loop run at the PES
rate by validation.engine.simulate, the head position between samples replayed at
T_s/20 (validation.sampled_data).

MERGE (drives as data): once the schema carries the keys this drive file marks NEW,
`build_ieej2022` becomes dualservo.build's; until then it reads the TOML here.
"""

from __future__ import annotations

import argparse
import json
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import control
import numpy as np

from dualservo.design.dualstage import DualStageDesign
from dualservo.design.given import GivenController, given_controller
from dualservo.design.lti import series
from dualservo.design.margins import Margins, margins
from dualservo.design.multirate import MultirateInput
from dualservo.design.plants import ModalPlant, Mode, PlantCase, discretize
from dualservo.design.plantsets import vary
from dualservo.disturbance_spec import DisturbancesSpec, SectionSpec, resolve_paths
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


def _ss(block: dict, input_scale: float = 1.0, *, port_rounding: bool = False) -> control.StateSpace:
    """A controller block of the JSON file; its input scaled (m -> track: the pitch)."""
    A, B, C, D = (np.asarray(block[k], float) for k in ("A", "B", "C", "D"))
    if port_rounding:
        A, B, C, D = (_four_digits(m) for m in (A, B, C, D))
    return control.ss(A, B * input_scale, C, D * input_scale, block["sample_time_s"])


def _given(block: dict, pitch_m: float, port_rounding: bool) -> GivenController:
    """A feedback controller of the JSON file, its input from m to track (times the pitch)."""
    c = _ss(block, pitch_m, port_rounding=port_rounding)
    return given_controller(dt=block["sample_time_s"], A=np.asarray(c.A), B=np.asarray(c.B), C=np.asarray(c.C),
                            D=np.asarray(c.D), source="ieej2022_example_controller.json")


def _poly(sections: list[SectionSpec]) -> np.ndarray:
    """prod of (s + w) and (s^2 + 2 zeta w s + w^2), w = 2 pi f (drive file's sections)."""
    p = np.array([1.0])
    for sec in sections:
        w = 2 * np.pi * sec.freq_hz
        p = np.polymul(p, [1.0, w] if sec.damping is None else [1.0, 2 * sec.damping * w, w * w])
    return p


def build_ieej2022(path: Path = DRIVES / "ieej2022.toml", *, port_rounding: bool = False) -> Ieej2022:
    """The drive, its nine cases, the example controller and the disturbance sources;
    ``port_rounding``: the controller's matrices rounded to the port's 4 digits."""
    data = tomllib.loads(path.read_text())
    resolve_paths(data, path.parent)
    dist = DisturbancesSpec.model_validate(data["disturbances"])  # the schema's [disturbances]
    timing, drive = data["timing"], data["drive"]
    dt = 60.0 / (timing["rpm"] * timing["sectors"])
    pitch_m = drive["track_pitch_nm"] * 1e-9
    ratio = timing["input_rate_ratio"]

    def filt(spec: dict) -> control.StateSpace:
        doc = json.loads((path.parent / spec["file"]).read_text())
        block = doc
        for part in spec["key"].split("."):
            block = block[part]
        return _ss(block, port_rounding=port_rounding)

    v, p = data["plant"]["vcm"], data["plant"]["pzt"]
    def modes(spec: dict) -> tuple[Mode, ...]:
        return tuple(Mode(m["freq_hz"], m["damping"], m["gain"]) for m in spec["modes"])

    vcm = ModalPlant("double_integrator", v["kv_m_per_s2_per_A"] / pitch_m, modes(v), v["mode_numerator"],
                     multirate=MultirateInput(ratio, filt(v["multirate_filter"])))
    pzt = ModalPlant("none", p["kp_track_per_V"], modes(p), p["mode_numerator"],
                     multirate=MultirateInput(ratio, filt(p["multirate_filter"])))
    ps = drive["plant_sets"]["nine_cases"]
    cases = []
    for pg in ps["pzt_gains"]:
        for t, (vr, pr) in enumerate(zip(ps["vcm"]["rows"], ps["pzt"]["rows"])):
            def pick(table: dict, row: list[int]) -> tuple[list[float], list[float], list[float]]:
                n = len(table["freq_pct"][0])
                sets = [table.get(k, [[0.0] * n]) for k in ("freq_pct", "damping_pct", "gain_pct")]
                return sets[0][row[0] - 1], sets[1][row[1] - 1], sets[2][row[2] - 1]
            vc = vary(vcm, *pick(ps["vcm"], vr))
            pc = vary(pzt, *pick(ps["pzt"], pr), loop_gain=pg)
            cases.append(PlantCase(f"case{len(cases) + 1}", vc, pc, meta={"temperature": t, "pzt_gain": pg}))
    doc = json.loads((path.parent / "ieej2022_example_controller.json").read_text())
    zero = control.ss([[0.0]], [[0.0]], [[0.0]], [[0.0]], dt)  # the parallel structure: no P_m_hat
    design = DualStageDesign(dt, _given(doc["vcm"]["feedback"], pitch_m, port_rounding),
                             _given(doc["pzt"]["feedback"], pitch_m, port_rounding), zero, name="ieej2022_example")
    sub, rro = dist.subsampled, dist.rro
    if sub is None or rro is None or rro.sequence_file is None or rro.at != "pes" or rro.sequence_unit != "nm":
        raise ValueError(f"{path}: the IEEJ drive needs [disturbances.subsampled] and an RRO sequence in nm at the PES")
    sources = tuple((s.at, SubsampledNoise(tuple(s.gain * _poly(s.numerator)), tuple(_poly(s.denominator)), s.seed,
                                           s.feedthrough))
                    for s in sub.sources)
    seq = np.loadtxt(rro.sequence_file, comments="#")
    return Ieej2022(dt, timing["sectors"], pitch_m, tuple(cases), design, sources, seq * 1e-9,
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
