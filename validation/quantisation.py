"""What quantising the filter coefficients does to a design: each block's response, the
sensitivity ``|S|`` on the nominal plant and over the plant set, the margins, closed-loop
stability on every case, and the sections whose poles leave the unit circle
(result.json ``quantisation``); :mod:`validation.quantised_loops` simulates the
quantised loops in the time domain.

The blocks, their fixed-point formats and forms are :mod:`design.fixed_point`'s (as
``filters.h`` stores them): ``q15`` / ``q31`` are form ``"delta"`` (the sections near
``z = 1`` as delta-operator sections, the rest CMSIS-DSP direct form I), ``q15_df1`` /
``q31_df1`` every section as CMSIS's ``arm_biquad_cascade_df1`` has it. Only coefficient
quantisation is analysed here: signal round-off and overflow depend on the firmware's
scaling.

Cost: every distinct block's response is evaluated once per format on one grid shared
by every candidate; the plant set is evaluated once on that grid, and ``|S|`` over it is
one array operation per candidate and format.
"""

from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Any, Literal

import numpy as np
from threadpoolctl import threadpool_limits

from dualservo.design.dualstage import DualStageDesign
from dualservo.design.fixed_point import (
    FIXED_POINT_BITS,
    FixedFormat,
    Form,
    RdobBlock,
    SchurForm,
    SosBlock,
    block_grid,
    delay_response,
    doc_response,
    firmware_blocks,
    response_errors,
    ss_response,
    unstable_sections,
)
from dualservo.design.grids import sensitivity_grid
from dualservo.design.loop import sensitivity
from dualservo.design.lti import db
from dualservo.design.margins import margins
from dualservo.design.plants import Plant, PlantCase, discretize
from dualservo.design.rdob import equivalent_controller_response
from dualservo.validation.stability import design_digest

__all__ = ["VARIANTS", "Variant", "quantisation_effects", "quantisation_key"]


@dataclass(frozen=True)
class Variant:
    """One fixed-point realisation analysed: its result.json key, format and form."""

    key: str
    fmt: FixedFormat
    form: Form


# result.json keys: "q15" / "q31" are what filters.h recommends (delta sections near z = 1);
# "q15_df1" / "q31_df1" every section as a CMSIS direct-form-I stage
VARIANTS: tuple[Variant, ...] = (
    Variant("q15", "q15", "delta"),
    Variant("q31", "q31", "delta"),
    Variant("q15_df1", "q15", "df1"),
    Variant("q31_df1", "q31", "df1"),
)
# the frequency of the low-frequency |S| figure [Hz] (in every sensitivity grid)
LOW_FREQUENCY_HZ = 1.0


def _block_key(block: dict) -> str:
    return hashlib.sha1(json.dumps(block, sort_keys=True).encode()).hexdigest()


class _BlockResponses:
    """Every distinct block's response on ``f`` [Hz], in double (its sections or RDOB
    structure) and in each variant, computed once: candidates share most of their
    blocks."""

    def __init__(self, f: np.ndarray, dt: float) -> None:
        self.f, self.dt = f, dt
        self.unit_delay = delay_response(f, dt, 1)
        self._delays: dict[int, np.ndarray] = {1: self.unit_delay}
        self._store: dict[tuple[str, str, str], np.ndarray] = {}
        self._keys: dict[int, tuple[dict, str]] = {}
        self._bare: dict[tuple[str, str, str], tuple[DualStageDesign, np.ndarray]] = {}

    def key(self, block: dict) -> str:
        """:func:`_block_key`, memoised by identity (the documents outlive the analysis)."""
        hit = self._keys.get(id(block))
        if hit is None or hit[0] is not block:
            hit = self._keys[id(block)] = (block, _block_key(block))
        return hit[1]

    def doc(self, block: dict) -> np.ndarray:
        """The block's filters.json realisation on ``f`` (what the response errors are of)."""
        k = (self.key(block), "doc", "")
        if k not in self._store:
            self._store[k] = doc_response(block, self.f)
        return self._store[k]

    def delay(self, n: int) -> np.ndarray:
        """``z^-n`` on ``f`` (:func:`delay_response`), once per ``n``."""
        if n not in self._delays:
            self._delays[n] = delay_response(self.f, self.dt, n)
        return self._delays[n]

    def comb_loop_gain(self, blk: RdobBlock, block: dict, fmt: FixedFormat, form: Form) -> float:
        """:meth:`RdobBlock.comb_loop_gain` on ``f``, once per block and variant."""
        k = (self.key(block), fmt + ":comb", form)
        if k not in self._store:
            self._store[k] = np.array(blk.comb_loop_gain(self.f, self.dt, fmt, form))
        return float(self._store[k])

    def bare(self, design: DualStageDesign, prefix: Literal["vcm", "pzt"]) -> np.ndarray:
        """A design's bare controller ``prefix`` on ``f`` (in double: no variant changes
        it), once per design; a state space of some fifty states (the MIMO LQG's loops,
        exported as ss) costs 0.1 s a grid."""
        k = (f"bare:{id(design)}", prefix, "")
        hit = self._bare.get(k)
        if hit is None or hit[0] is not design:
            bare = design.bare_controller(prefix)
            hit = self._bare[k] = (design, ss_response(bare.A, bare.B, bare.C, bare.D, self.f, self.dt))
        return hit[1]

    def get(self, blk: SosBlock | RdobBlock, block: dict, fmt: str, form: Form) -> np.ndarray:
        k = (self.key(block), fmt, form if fmt != "float" else "")
        if k not in self._store:
            self._store[k] = blk.response(self.f, self.dt, fmt, form, unit_delay=self.unit_delay)  # type: ignore[arg-type]
        return self._store[k]


_LOOPS: tuple[tuple[str, Literal["vcm", "pzt"]], ...] = (("cv", "vcm"), ("cm", "pzt"))


@dataclass(frozen=True)
class _Quantised:
    """A candidate's blocks with the coefficients of ``fmt``, ``form`` for those in
    ``names`` (the others in double); ``responses`` caches the blocks' responses on its
    grid (other frequencies, as a margin refinement asks for, are computed afresh)."""

    design: DualStageDesign
    fw: dict[str, SosBlock | RdobBlock]
    docs: dict[str, dict]
    fmt: Literal["float", "q15", "q31"]
    names: frozenset[str]
    form: Form = "delta"
    responses: _BlockResponses | None = None

    def block(self, name: str, f: np.ndarray, *, quantised: bool = True) -> np.ndarray:
        """Block ``name`` on ``f``: quantised if it is in ``names``, else in double."""
        blk = self.fw[name]
        fmt = self.fmt if quantised and name in self.names else "float"
        if self.responses is not None and f is self.responses.f:
            return self.responses.get(blk, self.docs[name], fmt, self.form)
        return blk.response(f, self.design.dt, fmt, self.form)  # type: ignore[arg-type]

    def _chain(self, prefix: str) -> list[str]:
        """The blocks of one bare controller, in filters.json's order."""
        return [n for n in self.docs if n.startswith(prefix + "_") and "_rdob_" not in n]

    def controllers(self, f: np.ndarray, parts: tuple[str, ...] = ("cv", "cm")) -> dict[str, np.ndarray]:
        """``cv``, ``cm``, ``pm_hat`` on ``f`` [Hz] with the quantised blocks, each RDOB's
        ``1 - z^-m Q`` as ``vcm_comb`` / ``pzt_comb``, and the bare ``cv0``, ``cm0``.

        Each bare controller is the product of its blocks (the series of
        :meth:`design.dualstage.LoopController.ss`; the design's own response where a
        block could not be exported, times the others' ``H_q/H``); an RDOB's ``Q`` and
        ``P_n^-1`` enter eq. (29) / (34) through
        :func:`design.rdob.equivalent_controller_response`. The products run in the
        blocks' order (not a set's, which changes with PYTHONHASHSEED), so that
        result.json is the same to the last bit every run.
        """
        d, dt = self.design, self.design.dt
        out: dict[str, np.ndarray] = {}
        for key, prefix in _LOOPS:
            if key not in parts or (key == "cm" and not d.dual_stage):
                continue
            chain = self._chain(prefix)
            if all(n in self.fw for n in chain):
                c0 = np.ones(f.shape, complex)
                for name in chain:
                    c0 = c0 * self.block(name, f)
            else:  # a block was refused: the design's controller, the exported blocks quantised
                if self.responses is not None and f is self.responses.f:
                    c0 = self.responses.bare(d, prefix)
                else:
                    bare = d.bare_controller(prefix)
                    c0 = ss_response(bare.A, bare.B, bare.C, bare.D, f, dt)
                for name in chain:
                    if name in self.fw and name in self.names:
                        c0 = c0 * self.block(name, f) / self.block(name, f, quantised=False)
            out[key + "0"] = c0
            dob = d.dob(prefix)
            if dob is None:
                out[key] = c0
                continue
            qn, inv = f"{prefix}_rdob_q", f"{prefix}_rdob_nominal_inverse"
            q = self.block(qn, f) if qn in self.fw else dob.q_filter.response(f, dt)
            pn = dob.inverse
            pn_inv = self.block(inv, f) if inv in self.fw else ss_response(pn.A, pn.B, pn.C, pn.D, f, dt)
            zm = (self.responses.delay(dob.rel_degree) if self.responses is not None and f is self.responses.f
                  else delay_response(f, dt, dob.rel_degree))  # on the grid as block() tells it
            out[key] = equivalent_controller_response(c0, q, pn_inv, zm)
            out[f"{prefix}_comb"] = 1 - zm * q
        if d.dual_stage and "cm" in parts:
            ph = d.pm_hat
            if "pm_hat" in self.fw or ph is None:
                out["pm_hat"] = self.block("pm_hat", f)
            else:
                out["pm_hat"] = ss_response(ph.A, ph.B, ph.C, ph.D, f, dt)
        return out

    def dc_characteristic_ratio(self) -> complex:
        """``lim Phi_q/Phi`` as ``z -> 1``, where the grid cannot go: the VCM loop's poles
        at ``z = 1`` (plant and integrator) dominate, so the limit is the ratio of the
        bare VCM controllers' leading terms (:meth:`SosBlock.dc_leading`; 0 or inf when
        quantisation changes their order, as a zero put on ``z = 1`` does) times, dual
        stage, that of ``(1 - z^-m Q_m)(1 + C_m,eq P_m_hat)`` at ``z = 1``. NaN where the
        blocks do not allow it (a VCM block refused or not a section block, a PZT pole at
        ``z = 1``)."""
        d = self.design
        order, coef = {}, {}
        for quantised in (False, True):
            k, c = 0.0, 1.0
            for name in self._chain("vcm"):
                blk = self.fw.get(name)
                if not isinstance(blk, SosBlock):
                    return complex("nan")
                kb, cb = blk.dc_leading(self.fmt if quantised and name in self.names else "float", self.form)
                k, c = k + kb, c * cb
            order[quantised], coef[quantised] = k, c
        if order[True] != order[False]:
            return complex(0.0 if order[True] > order[False] else float("inf"))
        ratio = complex(coef[True] / coef[False])
        if d.dual_stage:
            f0 = np.zeros(1)
            pzt = []
            for q in (_Quantised(d, self.fw, self.docs, "float", frozenset(), self.form), self):
                parts = q.controllers(f0, ("cm",))
                comb = parts.get("pzt_comb", np.ones(1))
                pzt.append(complex((comb * (1 + parts["cm"] * parts["pm_hat"]))[0]))
            if not (np.isfinite(pzt[0]) and np.isfinite(pzt[1]) and pzt[0] != 0):
                return complex("nan")
            ratio *= pzt[1] / pzt[0]
        return ratio

    def loops(
        self, pv: SchurForm, pm: SchurForm | None, grid: np.ndarray, on_grid: dict[str, np.ndarray]
    ) -> tuple[Callable, Callable | None]:
        """``f -> C_v P_v`` and ``f -> C_m P_m`` as :meth:`DualStageDesign.loop_functions`
        forms them, with the quantised controllers and the nominal plants ``pv``, ``pm``;
        ``on_grid``: the loops on ``grid``, the margin search's grid, so that only its
        refinements are computed afresh."""

        def loop(key: str, plant: SchurForm) -> Callable:
            def fn(f: np.ndarray) -> np.ndarray:
                if f.shape == grid.shape and np.array_equal(f, grid):
                    return on_grid[key]
                return self.controllers(f, (key,))[key] * plant.response(f)

            return fn

        return loop("cv", pv), (None if pm is None else loop("cm", pm))


def _schur(sys) -> SchurForm:
    return SchurForm.of(sys.A, sys.B, sys.C, sys.D, sys.dt)


def _sensitivity(c: dict[str, np.ndarray], pv: np.ndarray, pm: np.ndarray | None) -> np.ndarray:
    """Eq. (8) (dual stage) or ``1/(1 + C_v P_v)`` from the controllers' responses ``c``;
    ``pv``, ``pm`` of shape ``(n_f,)`` or ``(n_cases, n_f)``."""
    if "cm" in c and pm is not None:
        return sensitivity(c["cv"], pv, c["cm"], pm, c["pm_hat"])
    return sensitivity(c["cv"], pv)


def _comb(c: dict[str, np.ndarray]) -> np.ndarray | float:
    """``prod (1 - z^-m Q)`` over the RDOBs (1 without)."""
    out: np.ndarray | float = 1.0
    for k in ("vcm_comb", "pzt_comb"):
        if k in c:
            out = out * c[k]
    return out


def _margin_change(q: dict, nominal: dict) -> dict:
    return {k: q[k] - nominal[k] for k in ("gain_margin_db", "phase_margin_deg")}


@dataclass(frozen=True)
class _Grid:
    """The analysis grid ``f`` [Hz] with what is evaluated on it once: the nominal
    plants (``pv``, ``pm``) and every plant of the set (``pv_cases``, ``pm_cases``:
    ``(n_cases, n_f)``)."""

    f: np.ndarray
    pv: np.ndarray
    pm: np.ndarray | None
    pv_cases: np.ndarray
    pm_cases: np.ndarray | None

    @property
    def low(self) -> int:
        """Index of :data:`LOW_FREQUENCY_HZ` in ``f``."""
        return int(np.argmin(np.abs(self.f - LOW_FREQUENCY_HZ)))

    @cached_property
    def single_stage(self) -> _Grid:
        """The grid without the PZT (for single-stage candidates), made once."""
        return _Grid(self.f, self.pv, None, self.pv_cases, None)

    def sensitivity_db(self, c: dict[str, np.ndarray]) -> np.ndarray:
        """``20 log10 |S|`` on the nominal plant."""
        return db(_sensitivity(c, self.pv, self.pm))

    @cached_property
    def pv_cases_abs(self) -> np.ndarray:
        """``|P_v|`` of every case (shared by the candidates)."""
        return np.abs(self.pv_cases)

    @cached_property
    def pm_cases_abs(self) -> np.ndarray | None:
        """``|P_m|`` of every case, None single stage."""
        return None if self.pm_cases is None else np.abs(self.pm_cases)

    def plant_set(self, c: dict[str, np.ndarray]) -> _PlantSet:
        """The controllers ``c`` on every plant of the set."""
        # (n_cases, n_f) arrays of 30 MB and more: computed in place, one scratch for the products
        a = _outer_factor(c)
        f_cases = self.pv_cases * a  # 1/S = 1 + C_m P_m + C_v (1 + C_m P_m_hat) P_v
        pm_cases, pm_abs = (self.pm_cases, self.pm_cases_abs) if "cm" in c else (None, None)
        if pm_cases is not None:
            f_cases += np.multiply(pm_cases, c["cm"])
        f_cases += 1
        s_abs = np.abs(f_cases)
        np.divide(1, s_abs, out=s_abs)
        scratch = np.multiply(self.pv_cases_abs, s_abs)
        mv = np.max(scratch, axis=0)
        mm = None if pm_abs is None else np.max(np.multiply(pm_abs, s_abs, out=scratch), axis=0)
        return _PlantSet(self, c, a, f_cases, s_abs, np.max(s_abs, axis=0), mv, mm)


def _outer_factor(c: dict[str, np.ndarray]) -> np.ndarray:
    """``A`` of ``1/S = 1 + C_m P_m + A P_v``: ``C_v (1 + C_m P_m_hat)`` (``C_v`` single stage)."""
    return c["cv"] * (1 + c["cm"] * c["pm_hat"]) if "cm" in c else c["cv"]


@dataclass(frozen=True)
class _PlantSet:
    """A candidate's float controllers ``c`` on every plant of the set: the return
    differences ``F = 1/S`` (``(n_cases, n_f)``), ``|S|``, and
    ``M_v = max_cases |P_v S|``, ``M_m = max_cases |P_m S|`` (``(n_f,)``), which bound
    what a change of the controllers does on every case at once:
    ``|F_q/F - 1| <= |dC_m| M_m + |dA| M_v`` (:func:`_outer_factor`)."""

    grid: _Grid
    c: dict[str, np.ndarray]
    a: np.ndarray
    f_cases: np.ndarray
    s_abs: np.ndarray
    s_max: np.ndarray
    mv: np.ndarray
    mm: np.ndarray | None

    def relative_bound(self, cq: dict[str, np.ndarray]) -> np.ndarray:
        """``max_cases |F_q/F - 1|`` bounded from above, ``(n_f,)``."""
        out = np.abs(_outer_factor(cq) - self.a) * self.mv
        if self.mm is not None:
            out += np.abs(cq["cm"] - self.c["cm"]) * self.mm
        return out

    def exact(self, cq: dict[str, np.ndarray], rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """``F_q`` at the points ``(rows, cols)`` (case, frequency)."""
        g = self.grid
        out = self.f_cases[rows, cols] + (_outer_factor(cq) - self.a)[cols] * g.pv_cases[rows, cols]
        if self.mm is not None and g.pm_cases is not None:
            out += (cq["cm"] - self.c["cm"])[cols] * g.pm_cases[rows, cols]
        return out

    def peak_db(self) -> float:
        """``max 20 log10 |S|`` over the set (CONTRACT ``peak_sensitivity_db``)."""
        return float(db(np.max(self.s_abs)))

    def quantised(self, cq: dict[str, np.ndarray], low: int) -> dict:
        """What ``cq`` gives on every case, exactly where it matters and bounded elsewhere:

        - ``peak_db``: ``max 20 log10 |S_q|``, exact: ``|S_q|`` lies within
          ``|S| / (1 +- e)`` with ``e`` the relative bound, so only the points whose upper
          bound reaches the largest lower bound can hold the maximum, and those are
          evaluated;
        - ``low_change_db``: ``max |20 log10 |S_q| - 20 log10 |S||`` at ``f[low]``, exact;
        - ``characteristic_bound``: ``max |Phi_q/Phi - 1|`` bounded from above, with
          ``Phi = prod(1 - z^-m Q) / S``; ``characteristic`` its exact value, computed
          only when the bound does not already prove it below 1 (else None).
        """
        e = self.relative_bound(cq)
        sure = e < 1
        lower = float(np.max(self.s_max[sure] / (1 + e[sure]))) if sure.any() else 0.0
        with np.errstate(divide="ignore"):
            scale = np.where(sure, 1 / np.where(sure, 1 - e, 1), np.inf)
        cols = np.nonzero(self.s_max * scale >= lower)[0]  # the frequencies that can hold the peak
        rows, sub = np.nonzero(self.s_abs[:, cols] * scale[cols] >= lower)
        peak = float(-db(np.min(np.abs(self.exact(cq, rows, cols[sub])))))
        n = self.f_cases.shape[0]
        col = np.full(n, low)
        low_change = np.abs(db(np.abs(self.exact(cq, np.arange(n), col))) - db(np.abs(self.f_cases[:, low])))
        kr = _comb(cq) / _comb(self.c)
        bound = float(np.max(np.abs(kr - 1) + np.abs(kr) * e))
        exact = None
        if not bound < 1:
            rows, cols = np.indices(self.f_cases.shape).reshape(2, -1)
            fq = self.exact(cq, rows, cols).reshape(self.f_cases.shape)
            exact = float(np.max(np.abs(kr * fq / self.f_cases - 1)))
        return {"peak_db": peak, "low_change_db": float(np.max(low_change)),
                "characteristic_bound": bound, "characteristic": exact}


def quantisation_key(
    designs: Mapping[str, DualStageDesign],
    filters_doc: dict,
    *,
    vcm_plant: Plant,
    pzt_plant: Plant | None,
    cases: Sequence[PlantCase],
    dt: float,
    period: int,
    baseline: str,
    peak_sensitivity_limit_db: float | None = None,
    with_margins: bool = True,
) -> tuple:
    """A :class:`validation.cache.RunCache` key naming everything
    :func:`quantisation_effects` reads, given the same arguments: the filters, the
    designs, the plants, the limit. ``filters_doc`` must be JSON-serialisable."""
    filters = hashlib.sha1(json.dumps(filters_doc, sort_keys=True).encode()).hexdigest()
    return (
        "quantisation",
        filters,
        tuple((name, design_digest(d)) for name, d in designs.items()),
        dt,
        period,
        peak_sensitivity_limit_db,
        baseline,
        vcm_plant,
        pzt_plant,
        tuple((c.vcm, c.pzt) for c in cases),
        with_margins,
    )


def _plant_responses(cases: Sequence[PlantCase], f: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray | None]:
    """``P_v`` and ``P_m`` (ZOH) of every case on ``f``, ``(n_cases, n_f)``; ``P_m`` None
    when a case has no PZT. A plant set's cases mostly differ by the loop gain, a factor
    of the response: each plant is evaluated once at loop gain 1 (in its Schur form)."""
    memo: dict[Plant, np.ndarray] = {}

    def one(plant: Plant) -> np.ndarray:
        unit = replace(plant, loop_gain=1.0)
        if unit not in memo:
            memo[unit] = _schur(discretize(unit, dt)).response(f)
        return plant.loop_gain * memo[unit]

    pv = np.array([one(c.vcm) for c in cases])
    if any(c.pzt is None for c in cases):
        return pv, None
    return pv, np.array([one(c.pzt) for c in cases if c.pzt is not None])


def quantisation_effects(
    designs: Mapping[str, DualStageDesign],
    filters_doc: dict,
    *,
    vcm_plant: Plant,
    pzt_plant: Plant | None,
    cases: Sequence[PlantCase],
    dt: float,
    period: int,
    baseline: str,
    peak_sensitivity_limit_db: float | None = None,
    with_margins: bool = True,
) -> dict:
    """What fixed-point coefficients do to each candidate (result.json ``quantisation``).

    For each candidate and each of :data:`VARIANTS` (``q15``, ``q31``: filters.h's
    recommended form, delta sections near ``z = 1``; ``q15_df1``, ``q31_df1``: every
    section CMSIS direct form I):

    - per block: ``max |H_q/H - 1|`` up to Nyquist and where, ``max |H_q - H| / max |H|``
      (the meaningful figure where ``H`` is nearly zero, as in the RDOB's stop band), the
      largest section pole modulus before and after, and the ``|S|`` change (largest,
      and at 1 Hz) with only that block quantised;
    - the sensitivity with every block quantised (each bare controller the product of
      its blocks, eq. (8) for dual stage, RDOBs by eq. (29)/(34)): its largest
      change ``max |20 log10 |S_q| - 20 log10 |S||`` [dB] on the nominal plant, its
      change at 1 Hz on the nominal plant and the largest over the plant set, its peak
      [dB] on the nominal plant and over the plant set (exact: the points a bound
      leaves are evaluated), and the
      ``peak_sensitivity_db`` constraint if ``peak_sensitivity_limit_db`` is given;
    - closed-loop stability on every case, by Rouché's theorem: with
      ``Phi = prod(1 - z^-m Q) / S`` (zeros: the closed-loop poles; poles: the blocks'),
      ``|Phi_q/Phi - 1| < 1`` on the unit circle and no block pole leaving it
      (sections, and each RDOB's comb by the small gain ``|alpha^N q| < 1``) keep the
      number of unstable closed-loop poles -- none, for a design stable on the case.
      On the grid the maximum over the cases is bounded from above without forming
      every case (:class:`_PlantSet`; ``characteristic_change_bound_all_plants``, the
      exact value ``characteristic_change_all_plants`` only when the bound is not below
      1); at ``z = 1``, which the grid cannot reach, the limit comes from the blocks'
      leading terms (``characteristic_change_at_dc``: 1 when a zero lands on ``z = 1``
      and cancels the integrator). ``stability_kept_all_plants`` says whether it all
      holds;
    - the margins of ``C_v P_v`` and ``C_m P_m`` on the nominal full-order plant, before
      and after (``with_margins``; the baseline candidate only, and ``q15`` / ``q31``
      only, the margin search being the slow part);
    - the sections whose poles leave the unit circle once quantised.

    Parameters
    ----------
    designs : mapping of str to DualStageDesign
        The candidates by name; those with blocks in ``filters_doc`` are analysed.
    filters_doc : dict
        The filters.json document of the designs (``dualservo.export.filters_document``).
    vcm_plant, pzt_plant : Plant (ModalPlant or StatePlant)
        The nominal full-order continuous plants; ``pzt_plant`` None for single stage.
    cases : sequence of PlantCase
        The plant set over which the peak ``|S|`` and the stability are taken.
    dt : float
        Sample time [s] of the designs and of ``filters_doc``.
    period : int
        Samples (sectors) per revolution: the sensitivity grid resolves its harmonics.
    baseline : str
        The candidate whose margins are computed (with ``with_margins``).
    peak_sensitivity_limit_db : float, optional
        The problem's ``peak_sensitivity_db`` limit [dB], if it has one.
    with_margins : bool
        Compute the margins before and after quantisation (the slow part).

    Returns
    -------
    dict
        ``method``, ``formats`` (``word_bits``, ``frac_bits``, ``form`` per variant),
        ``peak_sensitivity_limit_db``, ``candidates`` (by name: ``float`` and one entry
        per variant as listed above; frequencies in Hz, changes in dB and degrees), and
        ``refused_blocks`` (by candidate and block: why a block could not be realised as
        sections; it is left unquantised) when there are any.

    Only coefficient quantisation: signal round-off and overflow are not modelled.
    """
    # one BLAS thread: the work is element-wise over the grid and small matrix products,
    # which extra threads only slow down (they spin; measured 3.9 s of CPU instead of 1.7)
    with threadpool_limits(1), _small_pages():
        return _effects(designs, filters_doc, vcm_plant=vcm_plant, pzt_plant=pzt_plant, cases=cases, dt=dt,
                        period=period, baseline=baseline, peak_sensitivity_limit_db=peak_sensitivity_limit_db,
                        with_margins=with_margins)


@contextmanager
def _small_pages() -> Iterator[None]:
    """numpy's new arrays on ordinary pages while the analysis runs, then as before.

    The analysis fills (cases x grid) arrays of 30 MB and more, each once or twice.
    numpy asks the kernel for huge pages for any array of 4 MB or more; where the kernel
    compacts memory to find them at the first touch (transparent huge pages on
    ``madvise``, as on this project's machines), filling a fresh 32 MB array took 90-100
    ms against 13 ms on ordinary pages, and redesign_feedback's analysis, the first in its
    process, 2.37 s against 1.81 s. numpy's switch (``NUMPY_MADVISE_HUGEPAGE``'s, at run
    time) is private: where it is missing nothing changes."""
    try:
        from numpy._core.multiarray import _set_madvise_hugepage  # type: ignore[attr-defined]
    except ImportError:
        yield
        return
    previous = _set_madvise_hugepage(False)
    try:
        yield
    finally:
        _set_madvise_hugepage(previous)


def _effects(
    designs: Mapping[str, DualStageDesign],
    filters_doc: dict,
    *,
    vcm_plant: Plant,
    pzt_plant: Plant | None,
    cases: Sequence[PlantCase],
    dt: float,
    period: int,
    baseline: str,
    peak_sensitivity_limit_db: float | None,
    with_margins: bool,
) -> dict:
    fw_all, refused = firmware_blocks(filters_doc, strict=False)
    pv_sys = discretize(vcm_plant, dt)
    pm_sys = discretize(pzt_plant, dt) if pzt_plant is not None else None
    out: dict[str, Any] = {
        "method": "coefficient quantisation only (no signal round-off), formats and forms as in filters.h; "
        "S by eq. (8) with each bare controller the product of its blocks' responses and each RDOB by "
        "eq. (29)/(34); stability on every case by Rouche's theorem on the grid",
        "formats": {
            v.key: {"word_bits": FIXED_POINT_BITS[v.fmt] + 1, "frac_bits": FIXED_POINT_BITS[v.fmt], "form": v.form}
            for v in VARIANTS
        },
        "forms": {
            "delta": "sections with a pole or zero within 0.1 of z = 1 as delta-operator sections "
            "(each coefficient its own shift), the others CMSIS-DSP direct form I",
            "df1": "every section a CMSIS-DSP arm_biquad_cascade_df1 stage (one postShift per block)",
        },
        "low_frequency_hz": LOW_FREQUENCY_HZ,
        "peak_sensitivity_limit_db": peak_sensitivity_limit_db,
        "candidates": {},
    }
    if refused:
        out["refused_blocks"] = refused  # not exported, so left unquantised below
    analysed = {c: designs[c] for c in fw_all if c in designs}
    mar_grids = {c: d.margin_grid_hz(pv_sys, pm_sys if d.dual_stage else None) for c, d in analysed.items()}
    # one grid for every candidate, so that the plant set and the shared blocks are evaluated once
    every_block: dict[str, SosBlock | RdobBlock] = {}
    for c in analysed:
        for name, blk in fw_all[c].items():
            every_block.setdefault(_block_key(filters_doc["candidates"][c][name]), blk)
    parts = [sensitivity_grid(dt, period), np.array([LOW_FREQUENCY_HZ]), block_grid(dt, every_block),
             *mar_grids.values()]
    f: np.ndarray = np.unique(np.concatenate(parts))
    responses = _BlockResponses(f, dt)
    pv_form = _schur(pv_sys)
    pm_form = None if pm_sys is None else _schur(pm_sys)
    pv = pv_form.response(f)
    pm = None if pm_form is None else pm_form.response(f)
    pv_cases, pm_cases = _plant_responses(cases, f, dt)
    grid = _Grid(f, pv, pm, pv_cases, pm_cases)
    done: dict[tuple, dict] = {}
    for cand, d in analysed.items():
        docs = filters_doc["candidates"][cand]
        margins_too = with_margins and cand == baseline  # margins (the slow part) for the baseline only
        # a design is analysed once: candidates with the same blocks and RDOBs share the result
        key = (tuple((n, responses.key(b)) for n, b in docs.items()), d.dual_stage, margins_too)
        if key not in done:
            done[key] = _candidate_effects(
                d, fw_all[cand], docs, grid if d.dual_stage else grid.single_stage, responses,
                mar_grids[cand], pv_form, pm_form if d.dual_stage else None, peak_sensitivity_limit_db, margins_too,
            )
        out["candidates"][cand] = copy.deepcopy(done[key])
    return out


def _candidate_effects(
    d: DualStageDesign,
    fw: dict[str, SosBlock | RdobBlock],
    docs: dict[str, dict],
    grid: _Grid,
    responses: _BlockResponses,
    mar_grid: np.ndarray,
    pv_form: SchurForm,
    pm_form: SchurForm | None,
    peak_limit: float | None,
    with_margins: bool,
) -> dict:
    dt, f, low = d.dt, grid.f, grid.low
    nominal = _Quantised(d, fw, docs, "float", frozenset(), responses=responses).controllers(f)
    s_db = grid.sensitivity_db(nominal)
    # on the plant set through the return difference F = 1/S; Phi = prod(1 - z^-m Q) F
    on_set = grid.plant_set(nominal)
    worst = on_set.peak_db()
    res: dict = {
        "float": {
            "peak_sensitivity_db": float(np.max(s_db)),
            "peak_sensitivity_db_all_plants": worst,
            "sensitivity_at_1hz_db": float(s_db[low]),
        }
    }
    # the margin search's own grid (margins() drops points below f_min_hz = 1 Hz), taken from f
    g = mar_grid[mar_grid >= 1.0]
    on_g = np.searchsorted(f, g)

    def loop_margins(q: _Quantised, c: dict[str, np.ndarray]) -> dict:
        on_grid = {"cv": c["cv"][on_g] * grid.pv[on_g]}
        if grid.pm is not None:
            on_grid["cm"] = c["cm"][on_g] * grid.pm[on_g]
        lv, lm = q.loops(pv_form, pm_form, g, on_grid)
        out = {"vcm": margins(lv, dt=dt, grid_hz=g, refine="batched").as_dict()}
        if lm is not None:
            out["pzt"] = margins(lm, dt=dt, grid_hz=g, refine="batched").as_dict()
        return out

    if with_margins:
        # the same closed forms before and after, so that the changes compare like with like
        res["float"]["margins"] = loop_margins(_Quantised(d, fw, docs, "float", frozenset()), nominal)
    for v in VARIANTS:
        blocks, unstable, poles_kept = {}, [], True
        for name, blk in fw.items():
            r0, rq = blk.pole_radii("float"), blk.pole_radii(v.fmt, v.form)
            part = ("cm",) if name == "pm_hat" or name.startswith("pzt_") else ("cv",)
            alone = {**nominal, **_Quantised(d, fw, docs, v.fmt, frozenset([name]), v.form, responses).controllers(
                f, part)}
            alone_db = grid.sensitivity_db(alone)
            entry = {
                **response_errors(blk, docs[name], f, v.fmt, v.form, reference=responses.doc(docs[name]),
                                  quantised=responses.get(blk, docs[name], v.fmt, v.form)),
                "sensitivity_change_db": float(np.max(np.abs(alone_db - s_db))),
                "sensitivity_change_at_1hz_db": float(abs(alone_db[low] - s_db[low])),
                "max_pole_radius": float(np.max(r0)),
                "max_pole_radius_quantised": float(np.max(rq)),
            }
            if isinstance(blk, RdobBlock):
                entry["comb_loop_gain"] = responses.comb_loop_gain(blk, docs[name], v.fmt, v.form)
                entry["comb_stable"] = bool(entry["comb_loop_gain"] < 1 and np.max(rq) < 1)
                poles_kept &= entry["comb_stable"]
            blocks[name] = entry
            flagged = unstable_sections(blk, v.fmt, v.form)
            poles_kept &= not flagged
            unstable += [{"block": name, **u} for u in flagged]
        every = _Quantised(d, fw, docs, v.fmt, frozenset(fw), v.form, responses)
        cq = every.controllers(f)
        sq_db = grid.sensitivity_db(cq)
        q_set = on_set.quantised(cq, low)
        worst_q = q_set["peak_db"]
        change = np.abs(sq_db - s_db)
        i = int(np.argmax(change))
        rouche = q_set["characteristic"] if q_set["characteristic"] is not None else q_set["characteristic_bound"]
        at_dc = float(abs(every.dc_characteristic_ratio() - 1))
        entry = {
            "form": v.form,
            "sensitivity_max_change_db": float(change[i]),
            "sensitivity_max_change_at_hz": float(f[i]),
            "sensitivity_change_at_1hz_db": float(change[low]),
            "sensitivity_change_at_1hz_db_all_plants": q_set["low_change_db"],
            "peak_sensitivity_db": float(np.max(sq_db)),
            "peak_sensitivity_db_all_plants": worst_q,
            "characteristic_change_bound_all_plants": q_set["characteristic_bound"],
            "characteristic_change_all_plants": q_set["characteristic"],
            "characteristic_change_at_dc": at_dc,
            "stability_kept_all_plants": bool(rouche < 1 and at_dc < 1 and poles_kept),
            "unstable_sections": unstable,
        }
        if peak_limit is not None:
            entry["peak_sensitivity_constraint"] = {
                "value": worst_q,
                "limit": peak_limit,
                "satisfied": bool(worst_q <= peak_limit),
                "satisfied_unquantised": bool(worst <= peak_limit),
            }
        if with_margins and v.form == "delta":
            mq = loop_margins(every, cq)
            entry["margins"] = mq
            entry["margin_changes"] = {
                k: _margin_change(mq[k], res["float"]["margins"][k]) for k in mq
            }
        entry["blocks"] = blocks
        res[v.key] = entry
    return res
