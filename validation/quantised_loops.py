"""The quantised controllers in closed loop: each candidate rebuilt from its filters.json
blocks with the coefficients of ``filters.h``'s Q15 and Q31 (:mod:`design.fixed_point`,
form ``"delta"``), simulated by the engine (:func:`validation.engine.simulate`) on the
plant set, beside the float design on the same disturbance realisation
(result.json ``quantisation.closed_loop``).

Only the coefficients are quantised: the simulation runs in double precision, so the
figures are what the coefficients cost, not signal round-off (which depends on the
firmware's scaling). The comparison is paired: float and quantised loops see the same
disturbance samples, so the difference of their PES 3 sigma is the quantisation's, not
sampling noise; it is taken case by case and the worst case reported.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace

import control
import numpy as np

from dualservo.design.dualstage import DualStageDesign
from dualservo.design.errors import FirmwareError
from dualservo.design.fixed_point import FixedFormat, Form, RdobBlock, SosBlock, firmware_blocks
from dualservo.design.given import GivenController
from dualservo.design.lti import gain, pure_delay, series
from dualservo.design.plants import PlantCase
from dualservo.design.rdob import RdobQ
from dualservo.validation.disturbances import Disturbances
from dualservo.validation.engine import simulate
from dualservo.validation.metrics import PesMetrics, case_metrics, worst_case

__all__ = ["COST_LIMITS_PCT", "QUANTISED_REVOLUTIONS", "block_system", "quantised_design", "quantised_closed_loops"]

# The PES 3 sigma a format may cost [%]: what issue 15 asks of Q31 and Q15.
COST_LIMITS_PCT: dict[FixedFormat, float] = {"q31": 0.1, "q15": 1.0}
# Revolutions of the paired simulation (the problem's, when fewer): float and quantised
# loops see the same samples, so their difference is deterministic, not a sampling
# estimate, and 100 revolutions (22 000 samples at N = 220) hold it as well as 1000.
QUANTISED_REVOLUTIONS = 100


def block_system(blk: SosBlock, dt: float, fmt: str = "float", form: Form = "delta") -> control.StateSpace:
    """A :class:`SosBlock` with the coefficients of ``fmt``, ``form`` as a state space:
    its gain, each section in controllable canonical form (two states), in series, and
    its pure delay as a shift register."""
    g, sections = blk.coefficients(fmt, form)  # type: ignore[arg-type]
    parts = [gain(g, dt)]
    for b0, b1, b2, a1, a2 in sections:
        A = np.array([[-a1, -a2], [1.0, 0.0]])
        parts.append(control.ss(A, [[1.0], [0.0]], [[b1 - b0 * a1, b2 - b0 * a2]], [[b0]], dt))
    if blk.delay_samples:
        parts.append(pure_delay(blk.delay_samples, dt))
    return series(*parts)


@dataclass(frozen=True)
class _RingBufferQ(RdobQ):
    """An :class:`design.rdob.RdobQ` whose ring-buffer filters are given: the quantised
    ones of :meth:`design.fixed_point.RdobBlock.implementation` (``filters``:
    ``(alpha^N, n_q, d_q, D_q, n_h, d_h, D_h)``). The engine reads only these."""

    filters: tuple = ()

    @property
    def alpha_n(self) -> float:
        return float(self.filters[0])

    def implementation(self) -> tuple[np.ndarray, np.ndarray, int, np.ndarray, np.ndarray, int]:
        return self.filters[1:]  # type: ignore[return-value]

    def response(self, f_hz: np.ndarray, dt: float) -> np.ndarray:
        a_n, nq, dq, Dq, nh, dh, Dh = self.filters
        zi = np.exp(-2j * np.pi * np.asarray(f_hz, float) * dt)

        def poly(c: np.ndarray) -> np.ndarray:
            return np.polyval(np.asarray(c, float)[::-1], zi)

        return zi**Dh * poly(nh) / poly(dh) / (1 - a_n * zi**Dq * poly(nq) / poly(dq)) * (1 - a_n)


def quantised_design(
    design: DualStageDesign,
    blocks: Mapping[str, SosBlock | RdobBlock],
    docs: Mapping[str, dict],
    fmt: str,
    form: Form = "delta",
    *,
    names: frozenset[str] | None = None,
) -> DualStageDesign:
    """``design`` rebuilt from its filters.json blocks, those in ``names`` (default:
    all) with the coefficients of ``fmt``, ``form``, the others in double.

    Each bare controller becomes the series of its blocks in filters.json's order (the
    series :meth:`design.dualstage.LoopController.ss` forms), as a given state space, ``P_m_hat`` its block,
    each RDOB's ``P_n^-1`` its block and its ``Q`` the ring buffers of its structure.

    Raises
    ------
    FirmwareError
        For a controller block that could not be exported (the design cannot be
        rebuilt from the exports).
    """
    dt = design.dt
    chosen = frozenset(blocks) if names is None else names

    def system(name: str) -> control.StateSpace:
        blk = blocks.get(name)
        if not isinstance(blk, SosBlock):
            raise FirmwareError(f"block {name} is not exported as sections; the loop cannot be rebuilt from it")
        return block_system(blk, dt, fmt if name in chosen else "float", form)

    def controller(prefix: str) -> GivenController:
        chain = [n for n in docs if n.startswith(prefix + "_") and "_rdob_" not in n]
        sys = series(*(system(n) for n in chain))
        return GivenController("ss", {k: np.asarray(getattr(sys, k), float) for k in "ABCD"}, dt, "firmware blocks")

    def observer(prefix: str, dob):
        if dob is None:
            return None
        q = blocks.get(f"{prefix}_rdob_q")
        if not isinstance(q, RdobBlock):
            raise FirmwareError(f"block {prefix}_rdob_q is not exported by its structure")
        impl = q.implementation(fmt if f"{prefix}_rdob_q" in chosen else "float", form)  # type: ignore[arg-type]
        base = {f.name: getattr(dob.q_filter, f.name) for f in fields(dob.q_filter)}
        return replace(dob, q_filter=_RingBufferQ(**base, filters=impl),
                       inverse=system(f"{prefix}_rdob_nominal_inverse"))

    out = replace(design, vcm=controller("vcm"), vcm_dob=observer("vcm", design.vcm_dob))
    if design.dual_stage:
        out = replace(out, pzt=controller("pzt"), pm_hat=system("pm_hat"),
                      pzt_dob=observer("pzt", design.pzt_dob))
    return out


@dataclass(frozen=True)
class _Run:
    """One simulation's per-case metrics (None for a diverged case)."""

    cases: tuple[PesMetrics | None, ...]

    @classmethod
    def of(cls, design: DualStageDesign, cases: Sequence[PlantCase], dist: Disturbances, **kw) -> _Run:
        sim = simulate(design, list(cases), dist, record=0, **kw)
        return cls(tuple(None if div else m for m, div in zip(case_metrics(sim), sim.diverged)))

    def summary(self) -> dict:
        ok = [m for m in self.cases if m is not None]
        out: dict = {"diverged_cases": sum(m is None for m in self.cases)}
        if ok:
            out["nominal"] = None if self.cases[0] is None else self.cases[0].as_dict()
            out["worst_case"] = worst_case(ok).as_dict()
        return out

    def cost_pct(self, ref: _Run, key: str = "pes_3sigma_pct") -> float | None:
        """The largest relative increase of ``key`` over the cases ``ref`` kept [%]; None
        if this run diverged on one of them (or ``ref`` kept none)."""
        worst = None
        for m, r in zip(self.cases, ref.cases):
            if r is None:
                continue
            if m is None:
                return None
            rv = getattr(r, key)
            c = 100 * (getattr(m, key) / rv - 1) if rv else 0.0
            worst = c if worst is None else max(worst, c)
        return None if worst is None else float(worst)


def quantised_closed_loops(
    designs: Mapping[str, DualStageDesign],
    filters_doc: dict,
    cases: Sequence[PlantCase],
    dist: Disturbances,
    *,
    period: int,
    stroke_limit_track: float,
    saturate: bool,
    formats: Sequence[FixedFormat] = ("q15", "q31"),
    form: Form = "delta",
) -> dict:
    """Every candidate's quantised loops simulated on the plant set (module docstring).

    Parameters
    ----------
    designs : mapping of str to DualStageDesign
        The candidates as judged.
    filters_doc : dict
        Their filters.json document.
    cases : sequence of PlantCase
        The plant set, nominal first.
    dist : Disturbances
        One disturbance realisation, common to every loop and case.
    period : int
        Sectors per revolution ``N``.
    stroke_limit_track : float
        PZT stroke limit [track] (as the problem's validation sets it).
    saturate : bool
        Whether the PZT saturates (as the problem's validation sets it).
    formats : sequence of {"q15", "q31"}
        The formats simulated, each in ``form``.
    form : {"delta", "df1"}

    Returns
    -------
    dict
        ``method``, ``revolutions``, ``cost_limits_pct``, ``candidates`` (by name:
        ``float`` and each format: ``nominal`` and ``worst_case`` metrics (CONTRACT's
        ``X``, %TP) and ``diverged_cases``; each format also ``pes_3sigma_cost_pct``
        (the largest per-case relative increase of PES 3 sigma over float),
        ``pzt_stroke_peak_cost_pct`` likewise, ``within_limit`` against
        :data:`COST_LIMITS_PCT` and, when it is not, ``breaking_block``: the block whose
        quantisation alone costs most, found by simulating each block quantised on
        its own), ``pes_3sigma_cost_pct`` (by format, the largest over the
        candidates), ``within_limits`` and ``breaking_blocks`` (``candidate.block``).
    """
    fw, _ = firmware_blocks(filters_doc, strict=False)
    kw = dict(period=period, stroke_limit_track=stroke_limit_track, saturate=saturate)
    out: dict = {
        "method": "each candidate rebuilt from its filters.json blocks with filters.h's coefficients (form "
        f"{form!r}), simulated in double precision on every case beside the float design on the same "
        "disturbance realisation; cost = largest per-case relative increase over float",
        "form": form,
        "revolutions": int(dist.n // period),
        "cost_limits_pct": {f: COST_LIMITS_PCT[f] for f in formats},
        "candidates": {},
    }
    costs: dict[str, float] = {f: -np.inf for f in formats}
    breaking: list[str] = []
    for name, d in designs.items():
        if name not in fw:
            continue
        docs = filters_doc["candidates"][name]
        ref = _Run.of(d, cases, dist, **kw)
        entry: dict = {"float": ref.summary()}
        for fmt in formats:
            try:
                run = _Run.of(quantised_design(d, fw[name], docs, fmt, form), cases, dist, **kw)
            except FirmwareError as exc:
                entry[fmt] = {"error": str(exc)}
                continue
            cost = run.cost_pct(ref)
            e = {**run.summary(), "pes_3sigma_cost_pct": cost,
                 "pzt_stroke_peak_cost_pct": run.cost_pct(ref, "pzt_stroke_peak_pct") if d.dual_stage else 0.0,
                 "within_limit": cost is not None and cost < COST_LIMITS_PCT[fmt]}
            if not e["within_limit"]:
                e["block_costs_pct"] = _block_costs(d, fw[name], docs, fmt, form, cases, dist, ref, kw)
                e["breaking_block"] = max(e["block_costs_pct"], key=e["block_costs_pct"].get)
                breaking.append(f"{name}.{e['breaking_block']}")
            entry[fmt] = e
            costs[fmt] = max(costs[fmt], np.inf if cost is None else cost)
        out["candidates"][name] = entry
    # by format, the largest over the candidates (None: none simulated, or one diverged)
    out["pes_3sigma_cost_pct"] = {f: float(c) if np.isfinite(c) else None for f, c in costs.items()}
    out["within_limits"] = not breaking and all(
        "within_limit" in e[f] and e[f]["within_limit"] for e in out["candidates"].values() for f in formats)
    out["breaking_blocks"] = breaking
    return out


def _block_costs(d, blocks, docs, fmt, form, cases, dist, ref: _Run, kw) -> dict[str, float]:
    """Each block quantised on its own: its PES 3 sigma cost [%]."""
    out = {}
    for name in blocks:
        try:
            q = quantised_design(d, blocks, docs, fmt, form, names=frozenset([name]))
        except FirmwareError:
            continue
        cost = _Run.of(q, cases, dist, **kw).cost_pct(ref)
        out[name] = float("inf") if cost is None else cost
    return out
