"""Judge every candidate of a problem on every plant of its set with one disturbance
realisation: closed-loop stability, time simulation, benchmark metrics, PES spectra,
constraints.

A large set (a random population) is simulated in shards of cases, one joblib task
each, so that a Dask executor (:mod:`dualservo.executor`) runs them on its workers and
the local executor in processes; every shard sees the same disturbance realisation, and
the merged result is the one-call result bit for bit.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from functools import partial

import numpy as np
from joblib import Parallel, delayed
from threadpoolctl import threadpool_limits

from dualservo.design.dualstage import DualStageDesign
from dualservo.design.plants import PlantCase, discretize
from dualservo.validation.cache import RunCache, key_digest
from dualservo.validation.disturbances import DisturbanceModel, Disturbances, FlutterMode, generate
from dualservo.validation.engine import SimulationResult, simulate
from dualservo.validation.metrics import PesMetrics, case_metrics, worst_case
from dualservo.validation.sampled_data import (
    SampledDataModel,
    SubsampledDisturbances,
    generate_subsampled,
    simulate_subsampled,
    substep_metrics,
)
from dualservo.validation.stability import CaseStability, design_digest, stability_sweep

__all__ = ["SHARD_CASES", "CandidateEvaluation", "disturbance_model", "evaluate_candidate", "make_disturbances",
           "pes_spectra", "Spectra",
           "seed_sweep", "seed_sweep_record", "simulate_in_shards"]

# Cases per simulation shard: the problems in problems/ (54 cases at most) stay one
# compiled call as before; a 1000-case population makes four shards. A multiple of
# the kernel's vector lanes times its two chunks, so that only the last shard is padded.
SHARD_CASES = 256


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
    protocol: str = "pes_rate"  # or "sampled_data" (validation.sampled_data.PROTOCOL)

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


def _simulate_shard(design: DualStageDesign, cases: list[PlantCase], limit_case: PlantCase, force_A: np.ndarray,
                    output_track: np.ndarray, noise_track: np.ndarray, flutter_track: np.ndarray,
                    rro_track: np.ndarray, dt: float, windage_track: np.ndarray, *, period: int,
                    stroke_limit_track: float, saturate: bool,
                    record: int, chunks: int) -> SimulationResult:
    """One shard: :func:`validation.engine.simulate` on ``cases`` with the set's voltage
    limit (from ``limit_case``). The disturbance arrays come as arguments of their own,
    not inside :class:`Disturbances`, so that joblib ships them once per call: as
    memory maps to local processes, scattered once to a Dask cluster's workers."""
    dist = Disturbances(force_A, output_track, noise_track, flutter_track, rro_track, dt, windage_track)
    with threadpool_limits(1):
        return simulate(design, cases, dist, period=period, stroke_limit_track=stroke_limit_track, saturate=saturate,
                        record=record, chunks=chunks, limit_case=limit_case)


def _merge_shards(parts: list[SimulationResult]) -> SimulationResult:
    """The shards' results side by side in case order; the traces are the first shard's."""
    first = parts[0]
    return SimulationResult(
        tuple(label for p in parts for label in p.labels),
        np.concatenate([p.sector_sum for p in parts], axis=1),
        np.concatenate([p.sector_sq for p in parts], axis=1),
        np.concatenate([p.stats for p in parts], axis=1),
        first.revolutions, first.recorded, first.u_limit_V, first.dt,
    )


def simulate_in_shards(
    design: DualStageDesign,
    cases: list[PlantCase] | tuple[PlantCase, ...],
    dist: Disturbances,
    *,
    period: int,
    stroke_limit_track: float = np.inf,
    saturate: bool = True,
    record: int = 1,
    shard_cases: int = SHARD_CASES,
    jobs: int = 1,
) -> SimulationResult:
    """:func:`validation.engine.simulate` on every case, in shards of ``shard_cases``
    consecutive cases, each one joblib task.

    With ``jobs > 1`` the shards go to ``joblib.Parallel`` (local processes, or the
    workers of a Dask executor), each on one thread; with ``jobs = 1`` they run here one
    after the other. A set of at most ``shard_cases`` cases is one call on two threads,
    as :func:`evaluate_candidate` always simulated.

    Every shard sees the same disturbance realisation ``dist`` and the voltage limit
    of ``cases[0]`` (:func:`validation.engine.pzt_voltage_limit`), and a case's result
    does not depend on the other cases of its call: the merged result equals the
    one-call result bit for bit (on workers of the same instruction set; numba compiles
    for the host's).

    Parameters
    ----------
    cases : sequence of PlantCase
        The cases, nominal first; the result keeps their order.
    dist : Disturbances
        One realisation, ``dist.n`` samples at the PES sample time ``dist.dt`` [s].
    period : int
        Sectors per revolution ``N``.
    stroke_limit_track : float
        PZT stroke limit [track].
    saturate : bool
        False leaves the PZT unsaturated.
    record : int
        Leading cases recorded sample by sample (in the first shard).
    shard_cases : int
        Cases per shard (>= 1).
    jobs : int
        Parallel joblib workers for the shards.

    Raises
    ------
    ValueError
        ``shard_cases < 1`` or an empty set.
    """
    cases = list(cases)
    if shard_cases < 1:
        raise ValueError(f"shard_cases must be >= 1, got {shard_cases}")
    if not cases:
        raise ValueError("no cases to simulate")
    if len(cases) <= shard_cases:
        return simulate(design, cases, dist, period=period, stroke_limit_track=stroke_limit_track, saturate=saturate,
                        record=record, chunks=2)
    parallel = jobs > 1
    tasks = [
        delayed(_simulate_shard)(design, cases[a:a + shard_cases], cases[0], dist.force_A, dist.output_track,
                                 dist.noise_track, dist.flutter_track, dist.rro_track, dist.dt, dist.windage_track,
                                 period=period, stroke_limit_track=stroke_limit_track, saturate=saturate,
                                 record=record if a == 0 else 0, chunks=1 if parallel else 2)
        for a in range(0, len(cases), shard_cases)
    ]
    if parallel:
        parts = list(Parallel(n_jobs=min(jobs, len(tasks)))(tasks))
    else:
        parts = [fn(*args, **kwargs) for fn, args, kwargs in tasks]
    return _merge_shards(parts)


def evaluate_candidate(
    name: str,
    design: DualStageDesign,
    cases: tuple[PlantCase, ...],
    dist: Disturbances | SubsampledDisturbances,
    *,
    period: int,
    stroke_limit_track: float,
    saturate: bool,
    jobs: int = 1,
    cache: RunCache | None = None,
    shard_cases: int = SHARD_CASES,
    track_pitch_nm: float | None = None,
) -> CandidateEvaluation:
    """Stability on every case, then simulation of the stable ones: at the PES rate
    (:class:`Disturbances`), or by the sampled-data protocol
    (:class:`~dualservo.validation.sampled_data.SubsampledDisturbances`,
    :func:`~dualservo.validation.sampled_data.simulate_subsampled`: nothing saturated,
    figures between PES samples, ``track_pitch_nm`` for the nm figures).

    Parameters
    ----------
    name : str
        The candidate's name.
    design : DualStageDesign
        The candidate.
    cases : tuple of PlantCase
        The plant set, nominal first.
    dist : Disturbances
        One disturbance realisation, common to every case.
    period : int
        Sectors per revolution ``N``.
    stroke_limit_track : float
        PZT stroke limit [track].
    saturate : bool
        False leaves the PZT unsaturated.
    jobs : int
        Parallel joblib workers for the stability sweep and the simulation shards.
    cache : RunCache, optional
        The run's cache: the stability sweep's cases, and the whole evaluation (below).
    shard_cases : int
        Cases per simulation shard (:func:`simulate_in_shards`); the default keeps
        the problems in ``problems/`` one compiled call.
    track_pitch_nm : float, optional
        The drive's track pitch [nm], for the nm figures of a sampled-data evaluation.

    With a ``cache``, an evaluation of the same design (:func:`design_digest`) on the
    same cases and disturbance realisation that another problem of the run made is
    reused under this name, its ``sim_seconds`` 0 (nothing simulated here).
    """
    run = partial(_evaluate, name, design, cases, dist, period=period, stroke_limit_track=stroke_limit_track,
                  saturate=saturate, jobs=jobs, cache=cache, shard_cases=shard_cases, track_pitch_nm=track_pitch_nm)
    digest = None if cache is None else key_digest(dist)
    if cache is None or digest is None:
        return run()
    key = ("evaluation", design_digest(design), tuple(cases), digest, period, stroke_limit_track, saturate, shard_cases,
           track_pitch_nm)
    computed: list[CandidateEvaluation] = []

    def compute() -> CandidateEvaluation:
        computed.append(run())
        return computed[0]

    ev = cache.get_or_compute(key, compute)  # or another problem's, under its name
    return ev if computed else replace(ev, name=name, sim_seconds=0.0)


def _evaluate(name: str, design: DualStageDesign, cases: tuple[PlantCase, ...],
              dist: Disturbances | SubsampledDisturbances, *, period: int, stroke_limit_track: float,
              saturate: bool, jobs: int, cache: RunCache | None, shard_cases: int,
              track_pitch_nm: float | None) -> CandidateEvaluation:
    """:func:`evaluate_candidate` without its reuse."""
    dt = dist.dt
    stab = stability_sweep(design, cases, dt, jobs=jobs, cache=cache)
    ev = CandidateEvaluation(name, stab)
    stable_cases = [c for c, s in zip(cases, stab) if s.stable]
    if not stable_cases:
        return ev
    if isinstance(dist, SubsampledDisturbances):
        if track_pitch_nm is None:
            raise ValueError("a sampled-data evaluation needs the track pitch for its nm figures")
        return _evaluate_subsampled(ev, design, cases, stable_cases, dist, period=period,
                                    stroke_limit_track=stroke_limit_track, track_pitch_nm=track_pitch_nm)
    t = time.perf_counter()
    sim = simulate_in_shards(design, stable_cases, dist, period=period, stroke_limit_track=stroke_limit_track,
                             saturate=saturate, record=1, shard_cases=shard_cases, jobs=jobs)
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


def _evaluate_subsampled(ev: CandidateEvaluation, design: DualStageDesign, cases: tuple[PlantCase, ...],
                         stable_cases: list[PlantCase], dist: SubsampledDisturbances, *, period: int,
                         stroke_limit_track: float, track_pitch_nm: float) -> CandidateEvaluation:
    """:func:`evaluate_candidate`'s simulation by the sampled-data protocol."""
    t = time.perf_counter()
    runs = simulate_subsampled(design, stable_cases, dist, period=period, stroke_limit_track=stroke_limit_track)
    ev.sim_seconds = time.perf_counter() - t
    ev.samples = len(stable_cases) * dist.n
    ev.protocol = "sampled_data"
    for run in runs:
        if run.diverged:
            ev.stability = tuple(
                CaseStability(s.label, float("inf"), s.states, "diverged in simulation") if s.label == run.label else s
                for s in ev.stability)
        else:
            ev.metrics[run.label] = substep_metrics(run, track_pitch_nm)
    if cases[0].label in ev.metrics:
        ev.nominal = ev.metrics[cases[0].label]
        ev.recorded = {k: v[None, :] for k, v in runs[0].recorded.items()}
        ev.spectra = pes_spectra(runs[0].recorded["pes"], dist.dt, period)
    if ev.metrics:
        ev.worst = worst_case(list(ev.metrics.values()))
    return ev


def nominal_plants(cases: tuple[PlantCase, ...], dt: float):
    """Discrete nominal VCM and PZT plants (the first case)."""
    c = cases[0]
    return discretize(c.vcm, dt), (None if c.pzt is None else discretize(c.pzt, dt))


def make_disturbances(model: DisturbanceModel | SampledDataModel, revolutions: int, dt: float,
                      period: int) -> Disturbances | SubsampledDisturbances:
    """One realisation of ``model`` over ``revolutions`` revolutions of ``period`` samples
    at sample time ``dt`` [s]; a :class:`SampledDataModel` over its own protocol's
    length (``revolutions`` unused)."""
    if isinstance(model, SampledDataModel):
        return generate_subsampled(model, dt, period)
    return generate(model, dt, revolutions * period, period=period)


def _seed_job(design: DualStageDesign, cases: tuple[PlantCase, ...], spec, model: DisturbanceModel, seed: int,
              dt: float, period: int, nominal_first: bool) -> dict:
    """One disturbance realisation on the given (stable) cases: worst metrics, and the
    nominal ones when ``cases[0]`` is the nominal plant."""
    with threadpool_limits(1):
        dist = generate(replace(model, seed=seed), dt, spec.revolutions * period, period=period)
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
