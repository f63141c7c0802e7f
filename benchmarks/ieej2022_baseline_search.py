"""How the framework's baseline for the IEEJ 2022 drive (problems/base/ieej2022_baseline.toml)
was found: the report's controller structure (integrator (11) x discrete LQG/LTR x
sections x gain on the VCM; lag x LQG/LTR x sections x gain on the PZT; the decoupled
structure with the nominal P_m_hat) with its numbers chosen for this drive by a local
search on the exact predicted figures of the sampled-data protocol.

    python benchmarks/ieej2022_baseline_search.py [--evaluations N]

The objective is the worst over the nine cases of the predicted 3 sigma of the head
position over every T_s/20 step (validation.sampled_data_lifted.LiftedResponses: the
lifted model in the frequency domain, the RRO included, exact for the stationary loop),
plus penalties: closed-loop stable on every case (eigenvalues of the PES-rate closed
loop), peak |S| at most PEAK_DB on every case, predicted PZT 3 sigma at most
PZT_3SIGMA_NM on every case (its peak is about 1.5 times that over the benchmark's
window). Random starts (a differential evolution's first generation) gave no stable
loop: the VCM's modes above the PES Nyquist frequency alias to 20-25 kHz, where the
LQG/LTR controller's gain rises; the VCM's sections that hold them (VCM_SECTIONS) were
found by hand, from the loops on the nine cases, and the search is Nelder-Mead from a
stable hand-made start (BOUNDS' last column). It prints the best point as the TOML of
[design.vcm] and [design.pzt]. The nine cases' lifted responses take minutes; they are
kept in /tmp between runs.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.optimize as so
from threadpoolctl import threadpool_limits

from dualservo.build import Built
from dualservo.design.dualstage import DualStageDesign, LoopController
from dualservo.design.filters import NotchSpec, integrator, lag_compensator
from dualservo.design.lqg_ltr import design_plant_model, lqg_ltr
from dualservo.design.lti import spectral_radius
from dualservo.design.plants import discretize, nominal_pzt, nominal_vcm
from dualservo.pipeline import check_problem
from dualservo.validation.sampled_data_lifted import LiftedResponses, lifted_responses

ROOT = Path(__file__).resolve().parents[1]
PROBLEM = ROOT / "problems" / "ieej2022_example.toml"  # the drive, its cases and disturbances
PEAK_DB = 8.0
PZT_3SIGMA_NM = 27.0
# the fan-induced vibration's modes (problems/drives/ieej2022.toml), where the grid is dense
FAN_HZ = (2200, 2937, 3300, 3545, 3980, 4220, 4380, 5072, 5370, 5850, 6660, 7670, 9200)
# the VCM's and PZT's modes below the PES Nyquist frequency
MODES_HZ = (5300, 6100, 6500, 8050, 9600, 14800, 17400, 21000, 21500)


def grid(dt: float) -> np.ndarray:
    """A log grid and dense points around every mode (the fan modes' damping is 0.002-0.07)."""
    nyq = 0.5 / dt
    dense = np.concatenate([fc + np.linspace(-80, 80, 161) for fc in FAN_HZ + MODES_HZ])
    f = np.concatenate([np.geomspace(0.5, nyq, 2500), np.linspace(10, nyq, 2500), dense])
    return np.unique(f[(f > 0) & (f < nyq)])


@dataclass(frozen=True)
class Drive:
    built: Built
    responses: tuple[LiftedResponses, ...]
    pes_plants: tuple[tuple, ...]  # (P_v, P_m) discrete at T_s, each case


def load(cache: Path = Path("/tmp/ieej2022_lifted_responses.npz")) -> Drive:
    """The drive and every case's lifted responses (computed once, then read from ``cache``)."""
    built = check_problem(PROBLEM)
    f = grid(built.dt)
    model, dt = built.disturbances, built.dt
    names = [k for k in LiftedResponses.__dataclass_fields__ if k != "dt"]
    if cache.exists():
        data = np.load(cache)
        if data["f_hz_0"].shape == f.shape and np.allclose(data["f_hz_0"], f):
            resp = tuple(LiftedResponses(**{k: data[f"{k}_{i}"] for k in names}, dt=dt)
                         for i in range(len(built.cases)))
            return Drive(built, resp, tuple((discretize(c.vcm, dt), discretize(c.pzt, dt)) for c in built.cases))
    resp = []
    for i, c in enumerate(built.cases):
        t = time.perf_counter()
        resp.append(lifted_responses(c, model, dt, built.problem.timing.sectors, f))
        print(f"case {i + 1}: lifted responses on {f.size} points in {time.perf_counter() - t:.1f} s", flush=True)
    np.savez(cache, **{f"{k}_{i}": getattr(r, k) for i, r in enumerate(resp) for k in names})
    return Drive(built, tuple(resp), tuple((discretize(c.vcm, dt), discretize(c.pzt, dt)) for c in built.cases))


@dataclass(frozen=True)
class Params:
    """The searched numbers (logs where they span decades)."""

    vcm_log_mu: float
    vcm_log_r: float
    vcm_gain: float
    pzt_log_mu: float
    pzt_log_r: float
    pzt_gain: float
    lag_zero_hz: float
    lag_ratio: float  # pole / zero
    vcm_sections: tuple[tuple[float, float, float, float], ...]  # (freq, zeta_zero, zeta_pole, pole freq)
    pzt_sections: tuple[tuple[float, float, float, float], ...]


def design(drive: Drive, p: Params) -> DualStageDesign:
    """The baseline recipe of dualservo.build with the numbers ``p``."""
    b = drive.built
    dt = b.dt
    pv = b.problem.plant.vcm
    vnom = nominal_vcm(pv.kv_m_per_s2_per_A, b.problem.ky_track_per_m, dt, b_convention="as_printed")
    desired = integrator(dt)
    ltr = lqg_ltr(design_plant_model(vnom, desired), mu=10 ** p.vcm_log_mu, R=10 ** p.vcm_log_r)
    cv = LoopController(ltr, desired, p.vcm_gain, tuple(NotchSpec(*s) for s in p.vcm_sections))
    km = b.problem.plant.pzt.kp_track_per_V
    mnom = nominal_pzt(km, dt)
    lag = lag_compensator(p.lag_zero_hz, p.lag_zero_hz * p.lag_ratio, dt)
    ltr_m = lqg_ltr(design_plant_model(mnom, lag), mu=10 ** p.pzt_log_mu, R=10 ** p.pzt_log_r)
    cm = LoopController(ltr_m, lag, p.pzt_gain, tuple(NotchSpec(*s) for s in p.pzt_sections))
    return DualStageDesign(dt, cv, cm, mnom)


def evaluate(drive: Drive, d: DualStageDesign, *, stability: bool = True) -> dict:
    """Predicted figures on every case, peak |S| and closed-loop spectral radius."""
    out = {"head_pct": [], "pzt_nm": [], "peak_db": [], "radius": []}
    pitch = drive.built.problem.drive.track_pitch_nm
    both = drive.responses[0].controller_responses(d)  # the same grid for every case
    r = both[0]
    for lr, (pv, pm) in zip(drive.responses, drive.pes_plants):
        fig = lr.figures(d, both)
        out["head_pct"].append(100 * fig.head_position_3sigma)
        out["pzt_nm"].append(pitch * fig.pzt_3sigma)
        pv0, pp0 = lr.pz[:, 0, 0], lr.pz[:, 0, 1]
        s = 1 / (1 + pv0 * r["cv"] * (1 + r["pm_hat"] * r["cm"]) + pp0 * r["cm"])
        out["peak_db"].append(float(20 * np.log10(np.max(np.abs(s)))))
        if stability:
            with threadpool_limits(1):
                out["radius"].append(spectral_radius(np.asarray(d.closed_loop(pv, pm).A, float)))
    return out


# The VCM's sections, fixed (found by hand, docs/ieej2022.md "Our designs"): notches at its
# 5.3 kHz and 9.6 kHz modes, and three sections that take the controller's gain down near
# the PES Nyquist frequency, where the modes above it (21-27 kHz, moving +-4 % with the
# temperature) alias: (freq, zeta_zero, zeta_pole, pole freq).
VCM_SECTIONS = ((5300.0, 0.02, 0.6, 5300.0), (9600.0, 0.02, 0.5, 9600.0), (24800.0, 0.2, 0.7, 8000.0),
                (25150.0, 0.02, 0.7, 12000.0), (21000.0, 0.1, 0.7, 12000.0))
# The searched vector: (name, low, high, start). PZT peak sections (freq, zeta_zero,
# zeta_pole) at the fan-induced vibration's two largest modes (6660 and 5850 Hz: 70 % of
# its variance), pole and zero at one frequency: a gain of zeta_zero/zeta_pole there.
BOUNDS = (
    ("vcm_log_mu", 8.0, 10.5, 9.0), ("vcm_log_r", -7.0, -2.0, -4.0), ("vcm_gain", 0.3, 3.0, 1.0),
    ("pzt_log_r", 6.0, 10.0, 8.0), ("pzt_gain", 5.0, 100.0, 30.0), ("lag_zero_hz", 500.0, 10000.0, 3000.0),
    ("lag_ratio", 0.2, 0.98, 0.9),
    ("peak1_hz", 6500.0, 6800.0, 6660.0), ("peak1_zz", 0.005, 0.3, 0.05), ("peak1_zp", 0.002, 0.1, 0.01),
    ("peak2_hz", 5700.0, 6000.0, 5850.0), ("peak2_zz", 0.005, 0.3, 0.03), ("peak2_zp", 0.002, 0.1, 0.03),
)
PZT_LOG_MU = 4.0  # the PZT's Kalman filter hardly moves the loop on this plant (tried 1e2-1e8)


def params(x: np.ndarray) -> Params:
    v = dict(zip([b[0] for b in BOUNDS], map(float, x)))
    return Params(
        v["vcm_log_mu"], v["vcm_log_r"], v["vcm_gain"], PZT_LOG_MU, v["pzt_log_r"], v["pzt_gain"], v["lag_zero_hz"],
        v["lag_ratio"], VCM_SECTIONS,
        tuple((v[f"peak{i}_hz"], v[f"peak{i}_zz"], v[f"peak{i}_zp"], v[f"peak{i}_hz"]) for i in (1, 2)),
    )


def objective(drive: Drive, x: np.ndarray) -> float:
    """The worst predicted head-position 3 sigma [%TP], plus penalties for every limit broken."""
    try:
        d = design(drive, params(x))
        ev = evaluate(drive, d)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError):
        return 1e3
    radius = max(ev["radius"])
    if not radius < 1:
        return 1e3 + 1e3 * (radius - 1)
    pen = 10 * max(0.0, max(ev["peak_db"]) - PEAK_DB) + max(0.0, max(ev["pzt_nm"]) - PZT_3SIGMA_NM)
    return max(ev["head_pct"]) + pen


def toml_of(p: Params) -> str:
    def sections(secs):
        return ",\n".join(f"  {{ freq_hz = {f:.2f}, zeta_zero = {zz:.5g}, zeta_pole = {zp:.5g}, "
                           f"pole_freq_hz = {fp:.2f} }}" for f, zz, zp, fp in secs)
    return (f"[design.vcm]\nnominal_b = \"as_printed\"\nltr = {{ mu = {10 ** p.vcm_log_mu:.6g}, control_weight = "
            f"{10 ** p.vcm_log_r:.6g}, form = \"filter\" }}\ngain = {p.vcm_gain:.6g}\nnotches = [\n"
            f"{sections(p.vcm_sections)},\n]\n\n[design.pzt]\nlag_zero_hz = {p.lag_zero_hz:.6g}\nlag_pole_hz = "
            f"{p.lag_zero_hz * p.lag_ratio:.6g}\nltr = {{ mu = {10 ** p.pzt_log_mu:.6g}, control_weight = "
            f"{10 ** p.pzt_log_r:.6g}, form = \"filter\" }}\ngain = {p.pzt_gain:.6g}\nnotches = [\n"
            f"{sections(p.pzt_sections)},\n]\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--evaluations", type=int, default=1500)
    args = ap.parse_args()
    drive = load()
    ex = evaluate(drive, drive.built.candidates["ieej2022_example"])
    print("the example controller, predicted:", json.dumps({k: [round(x, 3) for x in v] for k, v in ex.items()}))
    lo, hi = np.array([b[1] for b in BOUNDS]), np.array([b[2] for b in BOUNDS])
    x0 = np.array([b[3] for b in BOUNDS])
    count, best = [0], [np.inf]
    t0 = time.perf_counter()

    def f(y: np.ndarray) -> float:  # y in [0, 1] per coordinate
        v = objective(drive, lo + np.clip(y, 0, 1) * (hi - lo))
        count[0] += 1
        if v < best[0]:
            best[0] = v
            print(f"{count[0]:6d} {time.perf_counter() - t0:7.0f} s  {v:.4f}", flush=True)
        return v

    print(f"start {objective(drive, x0):.4f}")
    res = so.minimize(f, (x0 - lo) / (hi - lo), method="Nelder-Mead",
                      options={"maxfev": args.evaluations, "xatol": 1e-4, "fatol": 1e-4, "adaptive": True})
    x = lo + np.clip(res.x, 0, 1) * (hi - lo)
    p = params(x)
    print(f"best {objective(drive, x):.4f} after {count[0]} evaluations, {time.perf_counter() - t0:.0f} s")
    print(json.dumps({k: [round(v, 3) for v in vals] for k, vals in evaluate(drive, design(drive, p)).items()}))
    print("x =", json.dumps([float(v) for v in x]))
    print(toml_of(p))


if __name__ == "__main__":
    main()
