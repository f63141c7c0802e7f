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
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import control
import numpy as np
import scipy.signal as sig
from numba import njit

from dualservo.design.dualstage import DualStageDesign
from dualservo.design.multirate import lift
from dualservo.design.plants import ModalPlant, PlantCase, continuous_ss
from dualservo.validation.disturbances import Disturbances
from dualservo.validation.engine import simulate

__all__ = ["SubsampledNoise", "subsampled_noise", "modal_response", "intersample_outputs", "SampledDataFigures",
           "sampled_data_figures", "SampledDataRun", "simulate_sampled_data"]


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
        uses (metres at the head position, the plant's input unit at the VCM input).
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


def subsampled_noise(source: SubsampledNoise, h: float, n: int) -> np.ndarray:
    """``n`` samples at step ``h`` [s] of ``source``'s output, from rest.

    Output ``y(j) = C x(j) (+ D w(j))`` of the ZOH model at ``h`` driven by the uniform
    sequence ``w`` (``RandomState(seed).random_sample(n) - 0.5``), shape ``(n,)``.
    """
    w = np.random.RandomState(source.seed).random_sample(n) - 0.5
    A, B, C, D = sig.tf2ss(source.num, source.den)
    Ad, Bd, Cd, Dd, _ = sig.cont2discrete((A, B, C, D), h, method="zoh")
    return _ss_filter(Ad, Bd[:, 0], Cd[0], float(Dd.item()) if source.feedthrough else 0.0, w)


def _ss_filter(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: float, u: np.ndarray) -> np.ndarray:
    """``y(j) = C x(j) + D u(j)``, ``x(j+1) = A x(j) + B u(j)`` from rest, in state space
    (``A`` in compressed rows: a modal plant's ZOH model is block diagonal). A
    transfer-function form (``lfilter``) of these filters, with poles within 2e-5 of
    z = 1 at ``T_s/20``, loses 10 % of the rotational vibration to rounding."""
    rows, cols = np.nonzero(A)
    ptr = np.searchsorted(rows, np.arange(A.shape[0] + 1)).astype(np.int64)
    return _ss_filter_csr(ptr, cols.astype(np.int64), np.ascontiguousarray(A[rows, cols]),
                          np.ascontiguousarray(B, dtype=float), np.ascontiguousarray(C, dtype=float), float(D),
                          np.ascontiguousarray(u, dtype=float))


@njit(cache=True)
def _ss_filter_csr(ptr, cols, vals, B, C, D, u):  # pragma: no cover - compiled
    n = B.size
    x = np.zeros(n)
    t = np.zeros(n)
    y = np.empty(u.size)
    for j in range(u.size):
        acc = D * u[j]
        for i in range(n):
            acc += C[i] * x[i]
        y[j] = acc
        for i in range(n):
            s = B[i] * u[j]
            for p in range(ptr[i], ptr[i + 1]):
                s += vals[p] * x[cols[p]]
            t[i] = s
        for i in range(n):
            x[i] = t[i]
    return y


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
    u = np.ascontiguousarray(u, dtype=float)
    z = _ss_states(np.ascontiguousarray(A), np.ascontiguousarray(B[:, 0]), u)
    return (z @ C.T + np.outer(u, D[:, 0])).ravel()


@njit(cache=True)
def _ss_states(A, B, u):  # pragma: no cover - compiled
    """The states ``x(k)``, ``x(k+1) = A x(k) + B u(k)`` from rest, shape (n_u, n_x)."""
    n = A.shape[0]
    z = np.zeros((u.size, n))
    for k in range(u.size - 1):
        for i in range(n):
            s = B[i] * u[k]
            for j in range(n):
                s += A[i, j] * z[k, j]
            z[k + 1, i] = s
    return z


@dataclass(frozen=True)
class SampledDataFigures:
    """The benchmark's figures of one case over its window (every sub-step ``h``).

    Attributes
    ----------
    y_c_3sigma_m : float
        ``3 std(y_c)`` [m] (numpy ``std``, ``ddof = 0``, mean included as the benchmark).
    pzt_peak_m : float
        ``max |y_cp|`` [m].
    y_c_3sigma_pes_m, pzt_peak_pes_m : float
        The same at the PES instants alone [m] (what a PES-rate simulation sees).
    samples : int
        Sub-steps in the window.
    """

    y_c_3sigma_m: float
    pzt_peak_m: float
    y_c_3sigma_pes_m: float
    pzt_peak_pes_m: float
    samples: int


def sampled_data_figures(y_c: np.ndarray, y_cp: np.ndarray, steps_per_sample: int, start: int,
                         count: int) -> SampledDataFigures:
    """Figures over ``count`` sub-steps from sub-step ``start`` of ``y_c`` and ``y_cp``
    (both at step ``T_s / steps_per_sample``, the window starting at a PES instant)."""
    if start % steps_per_sample:
        raise ValueError(f"the window must start at a PES instant (a multiple of {steps_per_sample}), got {start}")
    yc = np.asarray(y_c)[start:start + count]
    yp = np.asarray(y_cp)[start:start + count]
    if yc.size != count or yp.size != count:
        raise ValueError(f"the window [{start}, {start + count}) runs past the {min(len(y_c), len(y_cp))} samples")
    return SampledDataFigures(3 * float(np.std(yc)), float(np.max(np.abs(yp))),
                              3 * float(np.std(yc[::steps_per_sample])), float(np.max(np.abs(yp[::steps_per_sample]))),
                              count)


@dataclass(frozen=True)
class SampledDataRun:
    """One case simulated by the benchmark's protocol.

    Attributes
    ----------
    figures : SampledDataFigures
        In metres.
    pes_consistency : float
        Largest difference [track] between the head position the PES-rate simulation
        saw at the PES instants and the replay's at the same instants (a check of the
        superposition; rounding level when all is well).
    diverged : bool
        The PES-rate simulation diverged.
    """

    figures: SampledDataFigures
    pes_consistency: float
    diverged: bool


def simulate_sampled_data(
    design: DualStageDesign,
    case: PlantCase,
    *,
    vcm_force: np.ndarray,
    head_position_track: np.ndarray,
    pes_track: np.ndarray,
    steps_per_sample: int,
    period: int,
    track_pitch_m: float,
    window_start: int,
    window_steps: int,
) -> SampledDataRun:
    """Simulate ``design`` on ``case`` (plants with their multirate input) with
    disturbances given at every sub-step ``h = T_s / steps_per_sample``.

    The closed loop runs at the PES rate in :func:`dualservo.validation.engine.simulate`
    with the open-loop head-position disturbance (the VCM's response to ``vcm_force``
    plus ``head_position_track``) sampled at the PES instants and ``-pes_track`` as
    its sensor noise, i.e. ``e = -y_c(k T_s) + d_pes``; the head position between samples
    is then the lifted plants' replay on the controller outputs plus the open-loop
    disturbance at every ``h``.

    Parameters
    ----------
    vcm_force : ndarray, shape (n * steps_per_sample,)
        Added to the VCM input at every sub-step [VCM input unit].
    head_position_track : ndarray, shape (n * steps_per_sample,)
        Added to the head position at every sub-step [track].
    pes_track : ndarray, shape (n,)
        Added to the PES only, at the PES instants [track] (the IEEJ benchmark's RRO).
    steps_per_sample, period : int
        Sub-steps a PES period; sectors a revolution.
    track_pitch_m : float
        Converts the figures to metres.
    window_start, window_steps : int
        The window of the figures, in sub-steps (starting at a PES instant).
    """
    M = steps_per_sample
    dt = design.dt
    h = dt / M
    n = pes_track.size
    if vcm_force.size != n * M or head_position_track.size != n * M:
        raise ValueError(f"the sub-step disturbances need {n * M} samples ({n} PES samples x {M})")
    vcm, pzt = case.vcm, case.pzt
    if not (isinstance(vcm, ModalPlant) and isinstance(pzt, ModalPlant)
            and vcm.multirate is not None and pzt.multirate is not None):
        raise ValueError("simulate_sampled_data needs a dual-stage case of modal plants with a multirate input")
    d_open = modal_response(replace(vcm, multirate=None), vcm_force, h) + head_position_track
    zeros = np.zeros(n)
    dist = Disturbances(zeros, np.ascontiguousarray(d_open[::M]), -np.asarray(pes_track, float), zeros, zeros, dt,
                        zeros)
    res = simulate(design, [case], dist, period=period, saturate=False, record=1)
    uv, um = res.recorded["uv"][0], res.recorded["um"][0]
    k_end = uv.size
    yv = intersample_outputs(_lift_m(vcm, dt, M), uv)
    yp = intersample_outputs(_lift_m(pzt, dt, M), um)
    y_c = yv + yp + d_open[:k_end * M]
    seen = res.recorded["pes"][0] + np.asarray(pes_track, float)[:k_end]
    consistency = float(np.max(np.abs(seen - y_c[::M])))
    fig = sampled_data_figures(y_c * track_pitch_m, yp * track_pitch_m, M, window_start, window_steps)
    return SampledDataRun(fig, consistency, bool(res.diverged[0]))


def _lift_m(plant: ModalPlant, dt: float, M: int) -> control.StateSpace:
    """The plant's lifted model with its output at ``M`` instants of each period."""
    if plant.multirate is None:
        raise ValueError("the plant has no multirate input")
    A, B, C, _ = continuous_ss(plant)
    return lift(A, B, C, dt, plant.multirate, outputs_per_period=M)
