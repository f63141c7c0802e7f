"""Disturbances generated below the PES sample time, and figures taken between PES
samples: the IEEJ 2022 benchmark's protocol (``docs/ieej2022.md``).

The benchmark integrates its "continuous" plant and its disturbance filters at
``h = T_s / M`` (``M = 20``), drives every filter with its own uniform noise drawn fresh
each ``h``, and takes its figures (3 sigma of the head position ``y_c``, the peak PZT
displacement) over every ``h`` of a window. The loop itself is LTI at ``T_s``
(:mod:`dualservo.design.multirate`), so by superposition the closed loop can be run at
the PES rate by :func:`dualservo.validation.engine.simulate` with the disturbances'
open-loop responses sampled at the PES instants, and the motion between samples
recovered afterwards from the controller outputs (:func:`intersample_outputs`) plus the
open-loop responses at every ``h``.

Many plant cases: the open-loop head-position disturbance depends on the case only
through its VCM (the rotational vibration enters at the VCM input), so the cases that
share a VCM plant (the IEEJ benchmark's three temperatures, each with three PZT gains)
share one disturbance realisation and run in one engine call, vectorised over them
(:func:`simulate_subsampled`); the groups and the replays run in threads (every
compiled loop releases the GIL). A case's figures do not depend on which cases share
its call (the engine's lanes are independent), so the batched figures are those of
:func:`simulate_sampled_data`, one case a call.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Literal

import control
import numpy as np
import scipy.signal as sig
from numba import njit

from dualservo.design.dualstage import DualStageDesign
from dualservo.design.multirate import lift
from dualservo.design.plants import ModalPlant, Plant, PlantCase, continuous_ss
from dualservo.validation.disturbances import Disturbances
from dualservo.validation.engine import simulate, skip_samples
from dualservo.validation.metrics import PesMetrics, SubstepMetrics, metrics_from_series

__all__ = ["SubsampledNoise", "SubsampledSource", "SampledDataModel", "SampledDataTiming", "SubsampledDisturbances",
           "uniform_noise", "subsampled_noise", "generate_subsampled", "modal_response", "intersample_outputs",
           "SampledDataFigures", "sampled_data_figures", "SampledDataRun", "simulate_sampled_data",
           "simulate_subsampled", "substep_metrics", "protocol_record", "PROTOCOL"]

PROTOCOL = (
    "sampled data (IEEJ 2022 benchmark, docs/ieej2022.md): the disturbances generated every T_s/M, the loop run at "
    "T_s on the lifted plants, the head position and the PZT displacement replayed at every T_s/M. "
    "head_position_3sigma_pct/_nm: 3 std (ddof 0, mean included) of the head position y_c = y_vcm + y_pzt + d_p over "
    "every sub-step of the window, the benchmark's figure of merit (the RRO is in the PES only, not in y_c); "
    "pzt_stroke_peak_pct/_nm and pzt_stroke_3sigma_pct/_nm over every sub-step of the window; pzt_saturated_samples: "
    "sub-steps of the window beyond the stroke limit (nothing is saturated); nrpe_3sigma_pct, rpe_pp_pct, tpe_pp_pct, "
    "pes_3sigma_pct: the PES (y_c - d_RRO) at the PES instants of the window, whole revolutions; *_pes_instants: the "
    "benchmark's figures read at the PES instants only."
)
"""What the figures of a sampled-data evaluation are (report.html, result.json ``protocol``)."""


@dataclass(frozen=True)
class SubsampledNoise:
    """A disturbance source: ``num/den`` (continuous, descending powers of ``s``) driven
    by uniform noise on [-0.5, 0.5), one value per sub-step ``h``, from numpy's legacy
    Mersenne twister ``RandomState(seed)`` (the benchmark's ``rng(seed, 'twister')``;
    ``docs/ieej2022.md``, "Disturbances"), the filter ZOH-discretised at ``h``.

    Attributes
    ----------
    num, den : tuple of float
        Transfer function, ``deg num <= deg den``; its output in the unit the caller
        uses (track at the head position, the plant's input unit at the VCM input).
    seed : int
        Seed of ``numpy.random.RandomState``.
    feedthrough : bool
        Keep the discrete filter's feedthrough ``D``; the benchmark drops it (it reads
        only ``A, B, C``), which matters for a biproper filter (its rotational vibration).
    """

    num: tuple[float, ...]
    den: tuple[float, ...]
    seed: int
    feedthrough: bool = False

    def __post_init__(self) -> None:
        if len(self.num) > len(self.den) or not self.den or self.den[0] == 0:
            raise ValueError(f"num/den must be proper with a nonzero leading denominator, got {self.num}/{self.den}")
        if np.any(np.real(np.roots(self.den)) >= 0):
            raise ValueError(f"the filter {self.num}/{self.den} is not stable")


@dataclass(frozen=True)
class SubsampledSource:
    """One named source and where it enters: ``"vcm_input"`` (added to the VCM plant's
    input, after the multirate filter [the plant's input unit]) or ``"head_position"``
    (added to the head position [track])."""

    name: str
    at: Literal["vcm_input", "head_position"]
    noise: SubsampledNoise


@dataclass(frozen=True)
class SampledDataTiming:
    """The sub-step grid of a :class:`SampledDataModel` at a sample time.

    Attributes
    ----------
    h : float
        Sub-step ``T_s / M`` [s].
    steps : int
        The protocol's sub-steps, ``round(duration / h) + 1`` (the benchmark's count).
    window_start, window_steps : int
        The figures' window, in sub-steps (its start a PES instant).
    pes_samples : int
        PES samples simulated: the window's end, rounded up so that the engine's whole
        revolutions after its first 10 ms cover it.
    """

    h: float
    steps: int
    window_start: int
    window_steps: int
    pes_samples: int


@dataclass(frozen=True)
class SampledDataModel:
    """A drive's disturbances generated every ``T_s / steps_per_sample`` and the
    protocol that judges them (the IEEJ 2022 benchmark's, ``docs/ieej2022.md``).

    Attributes
    ----------
    sources : tuple of SubsampledSource
        Added where each says.
    steps_per_sample : int
        Sub-steps a PES period ``M`` [-].
    duration_s, transient_s : float
        Simulated time and the time dropped before the window [s].
    window_revolutions : int
        The figures' window [revolutions], from the first sub-step at or after ``transient_s``.
    pes_sequence_track : tuple of float
        One revolution added to the PES only, one value a PES sample, repeated
        (the benchmark's RRO, ``e = -y_c + d_RRO``) [track]; empty: none.
    """

    sources: tuple[SubsampledSource, ...]
    steps_per_sample: int
    duration_s: float
    transient_s: float
    window_revolutions: int
    pes_sequence_track: tuple[float, ...] = ()

    def timing_errors(self, dt: float, period: int, *, max_steps: int | None = None) -> list[tuple[str, str]]:
        """What does not fit the drive's timing, as ``(field, reason)`` pairs (empty: it fits).

        The window must start at a PES instant and end within the simulated time, the
        PES sequence hold one revolution, and the sub-steps number at most ``max_steps``.
        """
        errors: list[tuple[str, str]] = []
        M = self.steps_per_sample
        h = dt / M
        steps = round(self.duration_s / h) + 1
        start = int(np.ceil(self.transient_s / h - 1e-9))
        if start % M:
            errors.append(("transient_s", f"{self.transient_s:g} s is not a whole number of PES samples "
                           f"(T_s = {dt:.9g} s): the window must start at a PES instant"))
        window = M * period * self.window_revolutions
        if start + window > steps:
            errors.append(("window_revolutions", f"{self.window_revolutions} revolutions ({window * h:.6g} s) "
                           f"from {self.transient_s:g} s end after the {self.duration_s:g} s simulated "
                           f"({steps} steps of T_s/{M}); at most {max(0, (steps - start) // (M * period))}"))
        if max_steps is not None and steps > max_steps:
            errors.append(("duration_s", f"{self.duration_s:g} s is {steps} sub-steps of T_s/{M}; at most "
                           f"{max_steps} are simulated"))
        if self.pes_sequence_track and len(self.pes_sequence_track) != period:
            errors.append(("pes_sequence_track", f"has {len(self.pes_sequence_track)} samples, the drive has "
                           f"{period} sectors per revolution"))
        return errors

    def timing(self, dt: float, period: int) -> SampledDataTiming:
        """The sub-step grid at PES sample time ``dt`` [s], ``period`` sectors a revolution.

        Raises
        ------
        ValueError
            What :meth:`timing_errors` finds.
        """
        errors = self.timing_errors(dt, period)
        if errors:
            raise ValueError("; ".join(f"{k}: {r}" for k, r in errors))
        M = self.steps_per_sample
        h = dt / M
        start = int(np.ceil(self.transient_s / h - 1e-9))
        window = M * period * self.window_revolutions
        end_pes = -(-(start + window) // M)
        k0 = skip_samples(dt)
        n = k0 + max(1, -(-(end_pes - k0) // period)) * period
        return SampledDataTiming(h, round(self.duration_s / h) + 1, start, window, n)


@dataclass(frozen=True)
class SubsampledDisturbances:
    """One realisation of a :class:`SampledDataModel`.

    Attributes
    ----------
    vcm_input : (n * M,) ndarray
        Added to the VCM plant's input at every sub-step [its input unit].
    head_position_track : (n * M,) ndarray
        Added to the head position at every sub-step [track].
    pes_track : (n,) ndarray
        Added to the PES only, at the PES instants [track].
    dt : float
        PES sample time [s].
    timing : SampledDataTiming
    """

    vcm_input: np.ndarray
    head_position_track: np.ndarray
    pes_track: np.ndarray
    dt: float
    timing: SampledDataTiming

    @property
    def n(self) -> int:
        """PES samples."""
        return self.pes_track.size

    @property
    def steps_per_sample(self) -> int:
        return self.vcm_input.size // self.pes_track.size


def uniform_noise(seed: int, n: int) -> np.ndarray:
    """``n`` values uniform on [-0.5, 0.5): ``RandomState(seed).random_sample(n) - 0.5``,
    the benchmark's ``rng(seed, 'twister'); rand(n, 1) - 0.5``."""
    return np.random.RandomState(seed).random_sample(n) - 0.5


def subsampled_noise(source: SubsampledNoise, h: float, n: int) -> np.ndarray:
    """``n`` samples at step ``h`` [s] of ``source``'s output, from rest.

    Output ``y(j) = C x(j) (+ D w(j))`` of the ZOH model at ``h`` driven by the uniform
    sequence ``w`` (``RandomState(seed).random_sample(n) - 0.5``), shape ``(n,)``.
    """
    w = uniform_noise(source.seed, n)
    A, B, C, D = sig.tf2ss(source.num, source.den)
    Ad, Bd, Cd, Dd, _ = sig.cont2discrete((A, B, C, D), h, method="zoh")
    return _ss_filter(Ad, Bd[:, 0], Cd[0], float(Dd.item()) if source.feedthrough else 0.0, w)


def generate_subsampled(model: SampledDataModel, dt: float, period: int) -> SubsampledDisturbances:
    """One realisation of ``model`` at PES sample time ``dt`` [s], ``period`` sectors a
    revolution: each source drawn over :attr:`SampledDataTiming.pes_samples` PES periods
    (a longer draw of the same seed begins with the benchmark's sequence), summed where
    it enters.

    Raises
    ------
    ValueError
        The model does not fit the timing (:meth:`SampledDataModel.timing_errors`).
    """
    timing = model.timing(dt, period)
    n, M = timing.pes_samples, model.steps_per_sample
    vcm, head = np.zeros(n * M), np.zeros(n * M)
    with ThreadPoolExecutor(max_workers=2) as pool:  # the filter loop releases the GIL
        outputs = list(pool.map(lambda s: subsampled_noise(s.noise, timing.h, n * M), model.sources))
    for s, y in zip(model.sources, outputs):  # summed in the sources' order, whatever the threads did
        if s.at == "vcm_input":
            vcm += y
        else:
            head += y
    seq = np.asarray(model.pes_sequence_track, float)
    pes = np.resize(seq, n) if seq.size else np.zeros(n)
    return SubsampledDisturbances(vcm, head, pes, dt, timing)


def _csr(A: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``A`` in compressed rows ``(ptr, cols, values)`` (a modal plant's ZOH model is
    block diagonal, its lifted model half empty)."""
    rows, cols = np.nonzero(A)
    ptr = np.searchsorted(rows, np.arange(A.shape[0] + 1)).astype(np.int64)
    return ptr, cols.astype(np.int64), np.ascontiguousarray(A[rows, cols])


def _ss_filter(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: float, u: np.ndarray) -> np.ndarray:
    """``y(j) = C x(j) + D u(j)``, ``x(j+1) = A x(j) + B u(j)`` from rest, in state space
    (``A`` in compressed rows). A transfer-function form (``lfilter``) of these filters,
    with poles within 2e-5 of z = 1 at ``T_s/20``, loses 10 % of the rotational
    vibration to rounding."""
    C = np.ascontiguousarray(np.reshape(C, (1, -1)), dtype=float)  # one output: the lifted replay with M = 1
    return _replay_csr(*_csr(A), np.ascontiguousarray(B, dtype=float), C, np.array([float(D)]),
                       np.ascontiguousarray(u, dtype=float))


def modal_response(plant: ModalPlant, u: np.ndarray, h: float) -> np.ndarray:
    """The plant's output at every step ``h`` [s] for the input ``u`` held over ``h``,
    from rest: ``y(j) = C x(j)`` of the ZOH model (no feedthrough, no input delay).

    The ZOH model of :func:`dualservo.design.plants.continuous_ss` (modal blocks in
    scaled coordinates), run in state space. Shape of ``u`` and of the result: ``(n,)``.
    """
    if plant.input_delay_s != 0.0 or plant.rigid == "static":
        raise ValueError("modal_response needs a strictly proper plant without input delay")
    A, B, C, _ = continuous_ss(plant)
    Ad, Bd, Cd, _, _ = sig.cont2discrete((A, B, C, np.zeros((1, 1))), h, method="zoh")
    return _ss_filter(Ad, Bd[:, 0], Cd[0], 0.0, np.ascontiguousarray(u, dtype=float))


def intersample_outputs(lifted: control.StateSpace, u: np.ndarray) -> np.ndarray:
    """Replay a lifted plant (``design.multirate.lift`` with ``M`` outputs) from rest on
    the controller outputs ``u`` (shape ``(n,)``, one a PES sample): the plant output at
    the ``M`` instants of every period, flattened in time order, shape ``(n * M,)``."""
    A, B, C, D = (np.asarray(m, float) for m in (lifted.A, lifted.B, lifted.C, lifted.D))
    return _replay_csr(*_csr(A), np.ascontiguousarray(B[:, 0]), np.ascontiguousarray(C),
                       np.ascontiguousarray(D[:, 0]), np.ascontiguousarray(u, dtype=float))


@njit(cache=True, nogil=True)
def _replay_csr(ptr, cols, vals, B, C, D, u):  # pragma: no cover - compiled
    """``y(k M + m) = C[m] x(k) + D[m] u(k)``, ``x(k+1) = A x(k) + B u(k)`` from rest."""
    n = B.size
    M = D.size
    x = np.zeros(n)
    t = np.zeros(n)
    y = np.empty(u.size * M)
    for k in range(u.size):
        uk = u[k]
        for m in range(M):
            acc = D[m] * uk
            for i in range(n):
                acc += C[m, i] * x[i]
            y[k * M + m] = acc
        for i in range(n):
            s = B[i] * uk
            for p in range(ptr[i], ptr[i + 1]):
                s += vals[p] * x[cols[p]]
            t[i] = s
        for i in range(n):
            x[i] = t[i]
    return y


@dataclass(frozen=True)
class SampledDataFigures:
    """The benchmark's figures of one case over its window (every sub-step ``h``), in
    the unit of the positions given (track in a run).

    Attributes
    ----------
    head_position_3sigma : float
        ``3 std(y_c)`` (numpy ``std``, ``ddof = 0``, mean included as the benchmark).
    pzt_peak, pzt_3sigma : float
        ``max |y_cp|`` and ``3 std(y_cp)``.
    head_position_3sigma_pes, pzt_peak_pes : float
        ``3 std(y_c)`` and ``max |y_cp|`` at the PES instants alone (what a PES-rate
        simulation sees).
    samples : int
        Sub-steps in the window.
    beyond_limit : int
        Sub-steps with ``|y_cp|`` above the stroke limit given (0 without one).
    """

    head_position_3sigma: float
    pzt_peak: float
    pzt_3sigma: float
    head_position_3sigma_pes: float
    pzt_peak_pes: float
    samples: int
    beyond_limit: int = 0


def sampled_data_figures(y_c: np.ndarray, y_cp: np.ndarray, steps_per_sample: int, start: int, count: int, *,
                         stroke_limit: float = np.inf) -> SampledDataFigures:
    """Figures over ``count`` sub-steps from sub-step ``start`` of ``y_c`` and ``y_cp``
    (both at step ``T_s / steps_per_sample``, the window starting at a PES instant);
    ``stroke_limit`` in their unit."""
    if start % steps_per_sample:
        raise ValueError(f"the window must start at a PES instant (a multiple of {steps_per_sample}), got {start}")
    yc = np.asarray(y_c)[start:start + count]
    yp = np.asarray(y_cp)[start:start + count]
    if yc.size != count or yp.size != count:
        raise ValueError(f"the window [{start}, {start + count}) runs past the {min(len(y_c), len(y_cp))} samples")
    return SampledDataFigures(3 * float(np.std(yc)), float(np.max(np.abs(yp))), 3 * float(np.std(yp)),
                              3 * float(np.std(yc[::steps_per_sample])),
                              float(np.max(np.abs(yp[::steps_per_sample]))), count,
                              int(np.count_nonzero(np.abs(yp) > stroke_limit)))


@dataclass(frozen=True)
class SampledDataRun:
    """One case simulated by the sampled-data protocol.

    Attributes
    ----------
    label : str
        The case.
    figures : SampledDataFigures
        In track.
    pes : PesMetrics
        The PES at the PES instants of the window by the PES-rate protocol (RPE, NRPE
        over its whole revolutions; its PZT figures at the PES instants).
    pes_consistency : float
        Largest difference [track] between the head position the PES-rate simulation
        saw at the PES instants and the replay's at the same instants (a check of the
        superposition; rounding level when all is well).
    diverged : bool
        The PES-rate simulation diverged (its figures are then meaningless).
    recorded : dict of str to ndarray
        The engine's traces of this case at the PES rate (``pes``, ``pzt``, ``uv``,
        ``um``, shape ``(n,)``), kept for the first case of a call only.
    """

    label: str
    figures: SampledDataFigures
    pes: PesMetrics
    pes_consistency: float
    diverged: bool
    recorded: dict[str, np.ndarray]


def _lift_m(plant: Plant, dt: float, M: int) -> control.StateSpace:
    """The plant's lifted model with its output at ``M`` instants of each period."""
    if not isinstance(plant, ModalPlant) or plant.multirate is None:
        raise ValueError("the sampled-data simulation needs modal plants with a multirate input")
    A, B, C, _ = continuous_ss(plant)
    return lift(A, B, C, dt, plant.multirate, outputs_per_period=M)


def _check_case(case: PlantCase, dual: bool) -> None:
    plants = [("VCM", case.vcm)] + ([("PZT", case.pzt)] if dual else [])
    for name, plant in plants:
        if not (isinstance(plant, ModalPlant) and plant.multirate is not None):
            raise ValueError(f"case {case.label!r}: the sampled-data simulation needs a modal {name} plant with a "
                             "multirate input")


def _open_loop(vcm: Plant, dist: SubsampledDisturbances) -> np.ndarray:
    """The open-loop head-position disturbance at every sub-step [track]: the VCM's
    response to ``dist.vcm_input`` (entering after its multirate filter) plus
    ``dist.head_position_track``."""
    assert isinstance(vcm, ModalPlant)
    h = dist.dt / dist.steps_per_sample
    return modal_response(replace(vcm, multirate=None), dist.vcm_input, h) + dist.head_position_track


def _pes_rate(d_open: np.ndarray, dist: SubsampledDisturbances) -> Disturbances:
    """The PES-rate realisation the engine runs: the open-loop disturbance at the PES
    instants as its output disturbance, ``-pes_track`` as its sensor noise
    (``e = -y_c(k T_s) + d_pes``)."""
    zeros = np.zeros(dist.n)
    return Disturbances(zeros, np.ascontiguousarray(d_open[::dist.steps_per_sample]), -dist.pes_track, zeros, zeros,
                        dist.dt, zeros)


def _case_run(design: DualStageDesign, case: PlantCase, d_open: np.ndarray, dist: SubsampledDisturbances,
              traces: dict[str, np.ndarray], diverged: bool, *, period: int, stroke_limit_track: float,
              keep: bool) -> SampledDataRun:
    """One case's figures from the engine's traces (``pes``, ``uv``, ``um`` at the PES
    rate): the lifted plants replayed at every sub-step."""
    M, dt, t = dist.steps_per_sample, dist.dt, dist.timing
    uv, um = traces["uv"], traces["um"]
    yv = intersample_outputs(_lift_m(case.vcm, dt, M), uv)
    yp = np.zeros_like(yv)
    if design.dual_stage and case.pzt is not None:  # _check_case saw to the PZT of a dual-stage design
        yp = intersample_outputs(_lift_m(case.pzt, dt, M), um)
    y_c = yv + yp + d_open[:yv.size]
    seen = traces["pes"] + dist.pes_track[:uv.size]
    consistency = float(np.max(np.abs(seen - y_c[::M])))
    fig = sampled_data_figures(y_c, yp, M, t.window_start, t.window_steps, stroke_limit=stroke_limit_track)
    a, b = t.window_start // M, (t.window_start + t.window_steps) // M
    pes = metrics_from_series(traces["pes"][a:b], yp[t.window_start:t.window_start + t.window_steps:M], period)
    return SampledDataRun(case.label, fig, pes, consistency, diverged, dict(traces) if keep else {})


def _group_runs(design: DualStageDesign, cases: list[PlantCase], dist: SubsampledDisturbances, *, period: int,
                stroke_limit_track: float, record_first: bool, pool: ThreadPoolExecutor | None) -> list[SampledDataRun]:
    """Cases sharing one VCM plant: one engine call over them, then each replayed."""
    d_open = _open_loop(cases[0].vcm, dist)
    res = simulate(design, cases, _pes_rate(d_open, dist), period=period, saturate=False, record=len(cases),
                   chunks=1)

    def one(j: int) -> SampledDataRun:
        traces = {k: v[j] for k, v in res.recorded.items()}
        return _case_run(design, cases[j], d_open, dist, traces, bool(res.diverged[j]), period=period,
                         stroke_limit_track=stroke_limit_track, keep=record_first and j == 0)

    if pool is None:
        return [one(j) for j in range(len(cases))]
    return [f.result() for f in [pool.submit(one, j) for j in range(len(cases))]]


def simulate_subsampled(design: DualStageDesign, cases: list[PlantCase] | tuple[PlantCase, ...],
                        dist: SubsampledDisturbances, *, period: int, stroke_limit_track: float = np.inf,
                        threads: int = 2) -> tuple[SampledDataRun, ...]:
    """Simulate ``design`` on every case by the sampled-data protocol, batched.

    The cases are grouped by their VCM plant: a group shares the open-loop disturbance
    and runs in one :func:`dualservo.validation.engine.simulate` call (the engine's
    vector lanes), then every case is replayed at the sub-steps. Groups run in
    ``threads`` threads, and the replays of a group too.

    Parameters
    ----------
    design : DualStageDesign
        The candidate (no PZT saturation is simulated: the protocol judges the stroke).
    cases : sequence of PlantCase
        Modal plants with their multirate inputs (:mod:`dualservo.design.multirate`).
    dist : SubsampledDisturbances
        One realisation (:func:`generate_subsampled`).
    period : int
        Sectors a revolution.
    stroke_limit_track : float
        Counted, not enforced: :attr:`SampledDataFigures.beyond_limit` [track].
    threads : int
        Threads for the groups and the replays (the compiled loops release the GIL).

    Returns
    -------
    tuple of SampledDataRun
        In the order of ``cases``; the first case's keeps its PES-rate traces.
    """
    cases = list(cases)
    if not cases:
        raise ValueError("no cases to simulate")
    for c in cases:
        _check_case(c, design.dual_stage)
    groups: dict[Plant, list[int]] = {}
    for i, c in enumerate(cases):
        groups.setdefault(c.vcm, []).append(i)
    out: list[SampledDataRun | None] = [None] * len(cases)
    with ThreadPoolExecutor(max_workers=max(1, threads)) as replays, \
            ThreadPoolExecutor(max_workers=max(1, threads)) as engine:
        futures = {engine.submit(_group_runs, design, [cases[i] for i in idx], dist, period=period,
                                 stroke_limit_track=stroke_limit_track, record_first=0 in idx,
                                 pool=replays if threads > 1 else None): idx for idx in groups.values()}
        for f, idx in futures.items():
            for i, run in zip(idx, f.result()):
                out[i] = run
    return tuple(r for r in out if r is not None)


def simulate_sampled_data(design: DualStageDesign, case: PlantCase, dist: SubsampledDisturbances, *, period: int,
                          stroke_limit_track: float = np.inf) -> SampledDataRun:
    """One case by the sampled-data protocol, in an engine call of its own (the
    reference :func:`simulate_subsampled` is tested against).

    The closed loop runs at the PES rate in :func:`dualservo.validation.engine.simulate`
    with the open-loop head-position disturbance (the VCM's response to the VCM-input
    sources plus the head-position sources) sampled at the PES instants and the PES
    sequence as ``e = -y_c(k T_s) + d_pes``; the head position between samples is then
    the lifted plants' replay on the controller outputs plus the open-loop disturbance
    at every sub-step.
    """
    _check_case(case, design.dual_stage)
    d_open = _open_loop(case.vcm, dist)
    res = simulate(design, [case], _pes_rate(d_open, dist), period=period, saturate=False, record=1)
    traces = {k: v[0] for k, v in res.recorded.items()}
    return _case_run(design, case, d_open, dist, traces, bool(res.diverged[0]), period=period,
                     stroke_limit_track=stroke_limit_track, keep=True)


def substep_metrics(run: SampledDataRun, track_pitch_nm: float) -> SubstepMetrics:
    """result.json's metrics of one case by the sampled-data protocol (:data:`PROTOCOL`):
    the CONTRACT's keys (the PZT figures over every sub-step, the PES figures at the PES
    instants) and the benchmark's head-position figures, in %TP and in nm."""
    f, p = run.figures, run.pes
    nm = track_pitch_nm
    return SubstepMetrics(
        nrpe_3sigma_pct=p.nrpe_3sigma_pct, rpe_pp_pct=p.rpe_pp_pct, tpe_pp_pct=p.tpe_pp_pct,
        pes_3sigma_pct=p.pes_3sigma_pct, pzt_stroke_peak_pct=100 * f.pzt_peak,
        pzt_stroke_3sigma_pct=100 * f.pzt_3sigma, pzt_saturated_samples=f.beyond_limit,
        head_position_3sigma_pct=100 * f.head_position_3sigma, head_position_3sigma_nm=nm * f.head_position_3sigma,
        pzt_stroke_peak_nm=nm * f.pzt_peak, pzt_stroke_3sigma_nm=nm * f.pzt_3sigma,
        head_position_3sigma_pes_instants_pct=100 * f.head_position_3sigma_pes,
        pzt_stroke_peak_pes_instants_nm=nm * f.pzt_peak_pes,
    )


def protocol_record(model: SampledDataModel, dt: float, period: int) -> dict:
    """result.json ``protocol`` of a sampled-data problem: the sub-step, the window and
    what each figure is (:data:`PROTOCOL`)."""
    t = model.timing(dt, period)
    return {"name": "sampled_data", "steps_per_sample": model.steps_per_sample, "substep_s": t.h,
            "duration_s": model.duration_s, "window_start_s": t.window_start * t.h,
            "window_s": t.window_steps * t.h, "window_substeps": t.window_steps,
            "sources": [s.name for s in model.sources], "pes_sequence": bool(model.pes_sequence_track),
            "figures": PROTOCOL}
