"""Closed-loop simulation of the dual-stage structure on a set of full-order plants.

The whole structure of Figs. 3, 9, 12-14 is simulated sample by sample: the VCM and
PZT controllers, ``P_m_hat``, the notches, both RDOBs (``z^-N`` as ring buffers, the
zero-phase filters with their borrowed delay), PZT stroke saturation and the input
delay of the plants. One call simulates one candidate on every case, vectorised over
cases, in a compiled loop (:mod:`validation._kernels`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import control
import numpy as np
from threadpoolctl import threadpool_limits

from dualservo.design.dualstage import DualStageDesign
from dualservo.design.plants import Plant, PlantCase, discretize
from dualservo.design.rdob import DisturbanceObserver
from dualservo.validation._kernels import simulate_chunks
from dualservo.validation.disturbances import Disturbances

__all__ = ["FlopCount", "SimulationResult", "fir_block_size", "flops_per_sample", "pzt_voltage_limit", "simulate",
           "skip_samples"]

LANES = 4  # cases a chunk is padded to a multiple of (one AVX2 vector of doubles)

# The kernel's arguments, spelled out so that a call's argument count is checked
# statically: a plant set in compressed rows (ptr, cols, A_nz, B, C), a controller
# (A, B, C, D) and an RDOB (on, its inverse's A, B, C, D, alpha^N, m, then the two
# filters' numerator, denominator and delay, then the block of outputs computed ahead).
PlantSetArrays = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
SisoArrays = tuple[np.ndarray, np.ndarray, np.ndarray, float]
RdobArrays = tuple[bool, np.ndarray, np.ndarray, np.ndarray, float, float, int,
                   np.ndarray, np.ndarray, int, np.ndarray, np.ndarray, int, int]
FIR_BLOCK = 32  # the most RDOB filter outputs computed a block ahead (the results do not depend on it)


@dataclass(frozen=True)
class SimulationResult:
    """Per-case accumulators of one simulation (case order as given)."""

    labels: tuple[str, ...]
    sector_sum: np.ndarray  # (N, n_cases) sum of PES per sector [track]
    sector_sq: np.ndarray  # (N, n_cases)
    stats: np.ndarray  # (10, n_cases), see simulate_chunks
    revolutions: int
    recorded: dict[str, np.ndarray]  # pes, pzt, uv, um for the recorded cases, (n_rec, n)
    u_limit_V: float
    dt: float

    @property
    def diverged(self) -> np.ndarray:
        return self.stats[9] > 0


def skip_samples(dt: float, skip_s: float = 10e-3) -> int:
    """Samples discarded at the start (the benchmark drops the first 10 ms)."""
    return int(np.ceil(skip_s / dt - 1e-9))


def _siso(sys: control.StateSpace) -> SisoArrays:
    A = np.ascontiguousarray(np.asarray(sys.A, float).reshape(sys.nstates, sys.nstates))
    B = np.ascontiguousarray(np.asarray(sys.B, float).reshape(sys.nstates))
    C = np.ascontiguousarray(np.asarray(sys.C, float).reshape(sys.nstates))
    D = float(np.asarray(sys.D).item())
    if sys.nstates == 0:
        A, B, C = np.zeros((1, 1)), np.zeros(1), np.zeros(1)
    return A, B, C, D


def _stack(plants: list[control.StateSpace]) -> PlantSetArrays:
    """Per-case plant matrices, case index last; ``A`` in compressed rows over the
    union of the cases' sparsity patterns: ``(ptr, cols, A_nz, B, C)``."""
    n = plants[0].nstates
    if any(p.nstates != n for p in plants):
        raise ValueError("every plant of a set must have the same state dimension")
    for p in plants:
        if np.any(np.asarray(p.D) != 0):
            raise ValueError("the simulator needs strictly proper discrete plants (D = 0)")
    A = np.stack([np.asarray(p.A, float) for p in plants], axis=-1)
    rows, cols = np.nonzero(np.any(A != 0, axis=-1))  # row-major order
    ptr = np.searchsorted(rows, np.arange(n + 1)).astype(np.int64)
    B = np.stack([np.asarray(p.B, float)[:, 0] for p in plants], axis=-1)
    C = np.stack([np.asarray(p.C, float)[0] for p in plants], axis=-1)
    return (ptr, cols.astype(np.int64), np.ascontiguousarray(A[rows, cols]), np.ascontiguousarray(B),
            np.ascontiguousarray(C))


def fir_block_size(delay_q: int, delay_h: int, most: int = FIR_BLOCK) -> int:
    """Outputs of the RDOB filters computed a block ahead: the largest power of two
    ``<= most`` whose block reads only inputs known at its first sample, ``<= D_q`` (the
    filter of ``d_hat``, not yet known at the current sample) and ``<= D_h + 1`` (that
    of ``w``, known); 1 is the direct form, one output a sample."""
    if most < 1:
        raise ValueError(f"the FIR block must be >= 1 output, got {most}")
    limit = min(most, delay_q, delay_h + 1)
    return 1 << (max(limit, 1).bit_length() - 1)


def _rdob_args(dob: DisturbanceObserver | None, dt: float, fir_block: int) -> RdobArrays:
    if dob is None:
        one = np.ones(1)
        return (False, np.zeros((1, 1)), np.zeros(1), np.zeros(1), 0.0, 0.0, 1, one, one, 1, one, one, 0, 1)
    A, B, C, D = _siso(dob.inverse)
    q = dob.q_filter
    if q.form != "corrected":
        raise ValueError("the simulator implements the Q filter that satisfies identity (28)")
    nq, dq, Dq, nh, dh, Dh = q.implementation()
    contiguous = np.ascontiguousarray
    return (True, A, B, C, D, q.alpha_n, q.rel_degree, contiguous(nq), contiguous(dq), Dq, contiguous(nh),
            contiguous(dh), Dh, fir_block_size(Dq, Dh, fir_block))


def _pzt(case: PlantCase) -> Plant:
    if case.pzt is None:
        raise ValueError(f"a dual-stage candidate needs a PZT plant in every case; case {case.label!r} has none")
    return case.pzt


def pzt_voltage_limit(case: PlantCase, stroke_limit_track: float) -> float:
    """The PZT drive-voltage limit [V] that holds ``case``'s PZT to ``stroke_limit_track``
    [track] at its static gain with loop gain 1: ``stroke_limit / |G_pzt(0)|``.

    One limit for a whole plant set (the amplifier's, set on the nominal plant): a
    case with a larger PZT gain reaches a larger stroke at the same voltage.

    Returns
    -------
    float
        The limit [V]; ``inf`` when ``stroke_limit_track`` is infinite.
    """
    if not np.isfinite(stroke_limit_track):
        return float("inf")
    dc = float(abs(replace(_pzt(case), loop_gain=1.0).response_s(np.array([1e-9]))[0]))
    return stroke_limit_track / dc


def simulate(
    design: DualStageDesign,
    cases: list[PlantCase],
    dist: Disturbances,
    *,
    period: int,
    stroke_limit_track: float = np.inf,
    saturate: bool = True,
    record: int = 1,
    chunks: int = 2,
    limit_case: PlantCase | None = None,
    fir_block: int = FIR_BLOCK,
) -> SimulationResult:
    """Simulate ``design`` on every case with the same disturbance realisation.

    Parameters
    ----------
    period : int
        Sectors per revolution ``N`` (for the RPE/NRPE split).
    stroke_limit_track : float
        PZT stroke limit [track]; enforced as the drive-voltage limit
        ``stroke_limit / G_pzt(0)`` of each case's nominal static gain.
    saturate : bool
        False leaves the PZT unsaturated (samples beyond the limit are still counted).
    record : int
        How many leading cases to record sample by sample (PES, PZT, inputs).
    chunks : int
        Contiguous chunks of cases, one thread each (the kernel releases the GIL).
    limit_case : PlantCase, optional
        The case whose PZT sets the voltage limit (:func:`pzt_voltage_limit`); default
        ``cases[0]``. A call on part of a set passes the whole set's first case (its
        nominal), so that every case sees the limit it sees in one call on the set.

    Every case runs in its own vector lane on the same disturbance realisation: a
    case's result does not depend on which other cases share the call, nor on
    ``chunks`` (``tests/test_population.py`` checks it bit for bit).
    """
    dt = dist.dt
    nc = len(cases)
    chunks = max(1, min(chunks, -(-nc // LANES)))
    per_chunk = LANES * -(-nc // (chunks * LANES))
    # Padded with copies of the last case to whole vector lanes per chunk: a partial
    # vector runs as a scalar loop in every tap (28 cases a chunk take less time than 27).
    run_cases = cases + [cases[-1]] * (per_chunk * chunks - nc)
    has_pzt = design.dual_stage
    # One BLAS thread for the many small matrix exponentials: OpenBLAS's threads, woken
    # for each 13 x 13 expm, made it 17x slower here (4.3 against 0.25 ms a plant).
    with threadpool_limits(1):
        vcm_plants = _stack([discretize(c.vcm, dt) for c in run_cases])
        if has_pzt:
            pzt_plants = _stack([discretize(_pzt(c), dt) for c in run_cases])
    if has_pzt:
        u_lim = pzt_voltage_limit(cases[0] if limit_case is None else limit_case, stroke_limit_track)
    else:
        zero = np.zeros((1, len(run_cases)))
        pzt_plants = (np.zeros(2, np.int64), np.zeros(0, np.int64), np.zeros((0, len(run_cases))), zero, zero)
        u_lim = np.inf
    cv = _siso(design.bare_controller("vcm"))
    if has_pzt:
        cm, ph = _siso(design.bare_controller("pzt")), _siso(design.pm_hat)
    else:
        cm = ph = (np.zeros((1, 1)), np.zeros(1), np.zeros(1), 0.0)
    if ph[3] != 0.0:
        raise ValueError("P_m_hat must be strictly proper (eq. (5) has a one-sample delay)")
    vargs = _rdob_args(design.vcm_dob, dt, fir_block)
    margs = _rdob_args(design.pzt_dob if has_pzt else None, dt, fir_block)
    n = dist.n
    k0 = skip_samples(dt)
    revs = (n - k0) // period
    n_keep_end = k0 + revs * period  # whole revolutions only
    bounds = per_chunk * np.arange(chunks + 1, dtype=np.int64)
    record = min(record, nc, per_chunk)
    sec_sum = np.zeros((period, len(run_cases)))
    sec_sq = np.zeros_like(sec_sum)
    stats = np.zeros((10, len(run_cases)))
    stats[0] = -np.inf
    stats[1] = np.inf
    rec_shape = (max(record, 1), n_keep_end)
    rec = (np.zeros(rec_shape), np.zeros(rec_shape), np.zeros(rec_shape), np.zeros(rec_shape))  # pes, pzt, uv, um
    simulate_chunks(
        chunks, bounds,
        np.ascontiguousarray(dist.force_A[:n_keep_end]), np.ascontiguousarray(dist.output_track[:n_keep_end]),
        np.ascontiguousarray(dist.noise_track[:n_keep_end]),
        *vcm_plants, *pzt_plants, has_pzt,
        *cv, *cm, *ph,
        *vargs, *margs,
        float(u_lim), k0, period, saturate, sec_sum, sec_sq, stats, record, *rec,
    )
    names = ("pes", "pzt", "uv", "um")
    recorded = {k: v[:record] for k, v in zip(names, rec)} if record else {}
    return SimulationResult(tuple(c.label for c in cases), sec_sum[:, :nc], sec_sq[:, :nc], stats[:, :nc], revs,
                            recorded, float(u_lim), dt)


@dataclass(frozen=True)
class FlopCount:
    """Floating-point operations of the compiled loop per PES sample of one case, by
    the part of the loop that does them (a multiply-add counts two, as a multiply and
    an add; sign changes, comparisons and copies count none).

    Attributes
    ----------
    parts : dict of str to int
        Operations of each part [FLOP per PES sample].
    """

    parts: dict[str, int]

    @property
    def total(self) -> int:
        """All the operations [FLOP per PES sample]."""
        return sum(self.parts.values())


def _lti_flops(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> int:
    """``y = C x + D u`` then ``x <- A x + B u`` as the loop does them: ``D u`` and each
    ``B_i u`` a multiply, each nonzero of ``C`` and ``A`` a multiply-add."""
    return 1 + 2 * int(np.count_nonzero(C)) + B.shape[0] + 2 * int(np.count_nonzero(A))


def flops_per_sample(design: DualStageDesign, cases: list[PlantCase], dt: float) -> FlopCount:
    """The operations :func:`simulate` does per PES sample of one case of ``cases``
    (their plants' common sparsity pattern, as the loop runs them), counted from the
    matrices and filters it is given.

    Returns
    -------
    FlopCount
        By part: the plants (their per-case matrices over the pattern), the controllers
        and ``P_m_hat``, each RDOB (inverse, FIR numerators, denominators), the PES sum
        and the running statistics.
    """
    def plant(ps: list[control.StateSpace]) -> int:
        ptr, _, _, B, _ = _stack(ps)
        n = B.shape[0]
        return 2 * n + n + 2 * int(ptr[-1])  # y = C x, then x <- A x + B u over the pattern

    with threadpool_limits(1):
        parts = {"VCM plants": plant([discretize(c.vcm, dt) for c in cases]) + 1}  # + the force disturbance
        if design.dual_stage:
            parts["PZT plants"] = plant([discretize(_pzt(c), dt) for c in cases])
    parts["PES sum"] = 3
    parts["C_v"] = _lti_flops(*_siso(design.bare_controller("vcm"))[:3])
    if design.dual_stage:
        parts["C_m"] = _lti_flops(*_siso(design.bare_controller("pzt"))[:3])
        parts["P_m_hat"] = _lti_flops(*_siso(design.pm_hat)[:3]) + 1  # + e_v = e + y_m_hat
    for name, dob in (("VCM RDOB", design.vcm_dob), ("PZT RDOB", design.pzt_dob if design.dual_stage else None)):
        if dob is None:
            continue
        nq, dq, _, nh, dh, _ = dob.q_filter.implementation()
        A, B, C, _ = _siso(dob.inverse)
        count = _lti_flops(A, B, C) + 1 + 1  # P_n^-1 y_hat, w = ... - u, u -= d_hat
        count += 2 * (nq.size + dq.size - 1)  # the numerator a block ahead, the denominator a sample
        if _same_filter(dob):
            count += 3  # v = aN d_hat + (1 - aN) w
        else:
            count += 2 * (nh.size + dh.size - 1) + 3  # d_hat = aN s_q + (1 - aN) s_h
        parts[name] = count
    parts["statistics"] = 10  # sector sums of PES and PES^2, sums of PES, PES^2, y_m, y_m^2, count
    return FlopCount(parts)


def _same_filter(dob: DisturbanceObserver) -> bool:
    """The loop's test (:func:`validation._kernels._same_filter`): one shared filter when
    ``h`` is ``q`` coefficient for coefficient."""
    nq, dq, Dq, nh, dh, Dh = dob.q_filter.implementation()
    return (nq.size == nh.size and dq.size == dh.size and Dq == Dh + dob.q_filter.rel_degree
            and bool(np.all(nq == nh)) and bool(np.all(dq == dh)))
