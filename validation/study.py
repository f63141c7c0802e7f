"""Judge every candidate of a problem on every plant of its set with one disturbance
realisation: closed-loop stability, time simulation, benchmark metrics, PES spectra,
constraints."""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from dualservo.design.dualstage import DualStageDesign
from dualservo.design.plants import PlantCase, discretize
from dualservo.validation.cache import RunCache
from dualservo.validation.disturbances import DisturbanceModel, Disturbances, FlutterMode, generate
from dualservo.validation.engine import SimulationResult, simulate
from dualservo.validation.metrics import PesMetrics, case_metrics, worst_case
from dualservo.validation.stability import CaseStability, stability_sweep
from joblib import Parallel, delayed
from threadpoolctl import threadpool_limits

__all__ = ["CandidateEvaluation", "disturbance_model", "evaluate_candidate", "make_disturbances", "pes_spectra",
           "Spectra", "seed_sweep", "seed_sweep_record"]


@dataclass(frozen=True)
class Spectra:
    """Amplitude spectra [%TP rms per bin] of the nominal PES, split into RPE and NRPE."""

    f_hz: np.ndarray
    pes: np.ndarray
    rpe: np.ndarray
    nrpe: np.ndarray


@dataclass
class CandidateEvaluation:
    """One candidate judged on a plant set: stability of every case, the benchmark
    metrics of each stable case, the nominal and worst-case metrics, the nominal PES
    spectra and recorded traces, and the simulation cost."""

    name: str
    stability: tuple[CaseStability, ...]
    metrics: dict[str, PesMetrics] = field(default_factory=dict)
    nominal: PesMetrics | None = None
    worst: PesMetrics | None = None
    spectra: Spectra | None = None
    recorded: dict[str, np.ndarray] = field(default_factory=dict)
    sim_seconds: float = 0.0
    samples: int = 0

    @property
    def stable(self) -> bool:
        return all(s.stable for s in self.stability)

    @property
    def max_spectral_radius(self) -> float:
        return max(s.spectral_radius for s in self.stability)

    @property
    def unstable_cases(self) -> list[str]:
        return [s.label for s in self.stability if not s.stable]


def disturbance_model(spec, drive: DisturbanceModel) -> DisturbanceModel:
    """A drive's disturbances as a problem's ``[validation]`` section selects and scales
    them: its ``sources`` and ``seed``, the flutter amplitudes times ``flutter_scale`` and
    the RRO sinusoids and sequence times ``rro_scale`` [-]."""
    flutter = tuple(FlutterMode(m.freq_hz, m.damping, m.peak_track * spec.flutter_scale) for m in drive.flutter)
    rro = replace(drive.rro, amplitudes_track=tuple(a * spec.rro_scale for a in drive.rro.amplitudes_track),
                  sequence_scale=spec.rro_scale)
    return replace(drive, sources=tuple(spec.sources), seed=spec.seed, flutter=flutter, rro=rro)


def pes_spectra(pes: np.ndarray, dt: float, period: int, *, blocks: int = 64) -> Spectra:
    """Averaged amplitude spectra with a block length a multiple of the period so
    every harmonic of the rotation falls on a bin; RPE is the spectrum of the mean
    revolution repeated, NRPE of the remainder."""
    R = pes.size // period
    rev = pes[: R * period].reshape(R, period)
    rpe = np.tile(rev.mean(axis=0), R)
    nrpe = pes[: R * period] - rpe
    nblk = period * max(1, min(blocks, R))
    m = (R * period) // nblk

    def amp(x: np.ndarray) -> np.ndarray:
        X = np.fft.rfft(x[: m * nblk].reshape(m, nblk), axis=1) / nblk
        a = np.sqrt(np.mean(np.abs(X) ** 2, axis=0))
        a[1:] *= np.sqrt(2)
        return 100 * a

    f = np.fft.rfftfreq(nblk, dt)
    return Spectra(f, amp(pes[: R * period]), amp(rpe), amp(nrpe))


def evaluate_candidate(
    name: str,
    design: DualStageDesign,
    cases: tuple[PlantCase, ...],
    dist: Disturbances,
    *,
    period: int,
    stroke_limit_track: float,
    saturate: bool,
    jobs: int = 1,
    cache: RunCache | None = None,
) -> CandidateEvaluation:
    """Stability on every case, then simulation of the stable ones."""
    dt = dist.dt
    stab = stability_sweep(design, cases, dt, jobs=jobs, cache=cache)
    ev = CandidateEvaluation(name, stab)
    stable_cases = [c for c, s in zip(cases, stab) if s.stable]
    if not stable_cases:
        return ev
    t = time.perf_counter()
    sim: SimulationResult = simulate(
        design, stable_cases, dist, period=period, stroke_limit_track=stroke_limit_track, saturate=saturate,
        record=1, chunks=2,
    )
    ev.sim_seconds = time.perf_counter() - t
    ev.samples = len(stable_cases) * dist.n
    ms = case_metrics(sim)
    for c, m, div in zip(stable_cases, ms, sim.diverged):
        if div:
            # Stable by its eigenvalues but numerically divergent: report, never average in.
            ev.stability = tuple(
                CaseStability(s.label, float("inf"), s.states, "diverged in simulation") if s.label == c.label else s
                for s in ev.stability
            )
        else:
            ev.metrics[c.label] = m
    if cases[0].label in ev.metrics:
        ev.nominal = ev.metrics[cases[0].label]
        ev.recorded = sim.recorded
        ev.spectra = pes_spectra(sim.recorded["pes"][0], dt, period)
    if ev.metrics:
        ev.worst = worst_case(list(ev.metrics.values()))
    return ev


def nominal_plants(cases: tuple[PlantCase, ...], dt: float):
    """Discrete nominal VCM and PZT plants (the first case)."""
    c = cases[0]
    return discretize(c.vcm, dt), (None if c.pzt is None else discretize(c.pzt, dt))


def make_disturbances(model: DisturbanceModel, revolutions: int, dt: float, period: int) -> Disturbances:
    """One realisation of ``model`` over ``revolutions`` revolutions of ``period`` samples
    at sample time ``dt`` [s]."""
    return generate(model, dt, revolutions * period, period=period)


def _seed_job(design: DualStageDesign, cases: tuple[PlantCase, ...], spec, model: DisturbanceModel, seed: int,
              dt: float, period: int, nominal_first: bool) -> dict:
    """One disturbance realisation on the given (stable) cases: worst metrics, and the
    nominal ones when ``cases[0]`` is the nominal plant."""
    with threadpool_limits(1):
        dist = make_disturbances(replace(model, seed=seed), spec.revolutions, dt, period)
        sim = simulate(design, list(cases), dist, period=period, stroke_limit_track=spec.stroke_limit_track,
                       saturate=spec.saturate, record=0, chunks=1)
    metrics = case_metrics(sim)
    ms = [m for m, div in zip(metrics, sim.diverged) if not div]
    nominal = nominal_first and not sim.diverged[0]
    return {"seed": seed, "nominal": metrics[0].as_dict() if nominal else None,
            "worst_case": worst_case(ms).as_dict() if ms else None, "diverged": int(np.sum(sim.diverged))}


def seed_sweep(ev: CandidateEvaluation, design: DualStageDesign, cases: tuple[PlantCase, ...], spec, dt: float,
               period: int, *, disturbances: DisturbanceModel, jobs: int = 1) -> list[dict]:
    """The candidate on further disturbance seeds (``validation.extra_seeds``) of
    ``disturbances``, on the cases it is stable on; one joblib task per seed, so a Dask
    executor spreads them."""
    stable = tuple(c for c, s in zip(cases, ev.stability) if s.stable)
    if not stable or not spec.extra_seeds:
        return []
    nominal_first = bool(ev.stability[0].stable)
    tasks = [delayed(_seed_job)(design, stable, spec, disturbances, s, dt, period, nominal_first)
             for s in spec.extra_seeds]
    return list(Parallel(n_jobs=min(jobs, len(tasks)))(tasks)) if jobs > 1 and len(tasks) > 1 else [
        t[0](*t[1], **t[2]) for t in tasks]


def seed_sweep_record(ev: CandidateEvaluation, design: DualStageDesign, cases: tuple[PlantCase, ...], spec,
                      dt: float, period: int, *, disturbances: DisturbanceModel, jobs: int = 1) -> dict:
    """result.json ``seed_sweep`` of one candidate: its runs on ``spec.seed`` (``ev``)
    and on every further seed, and the spread of the worst-case PES3σ and RPEpp [%TP]
    over them."""
    first = {"seed": spec.seed, "nominal": None if ev.nominal is None else ev.nominal.as_dict(),
             "worst_case": None if ev.worst is None else ev.worst.as_dict(), "diverged": 0}
    runs = [first] + seed_sweep(ev, design, cases, spec, dt, period, disturbances=disturbances, jobs=jobs)
    worst = [r["worst_case"]["pes_3sigma_pct"] for r in runs if r["worst_case"]]
    rpe = [r["worst_case"]["rpe_pp_pct"] for r in runs if r["worst_case"]]
    return {"runs": runs, "worst_pes_3sigma_pct": {"min": min(worst, default=None), "max": max(worst, default=None),
                                                   "mean": float(np.mean(worst)) if worst else None},
            "worst_rpe_pp_pct": {"min": min(rpe, default=None), "max": max(rpe, default=None)}}
