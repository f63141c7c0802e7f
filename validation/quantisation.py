"""What quantising the filter coefficients does to a design: each block's response, the
sensitivity ``|S|`` on the nominal plant and over the plant set, the margins, and the
sections whose poles leave the unit circle (result.json ``quantisation``).

The blocks and their fixed-point formats are :mod:`design.fixed_point`'s (as
``filters.h`` stores them). Only coefficient quantisation is analysed: signal round-off
and overflow depend on the firmware's scaling and are not.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from dualservo.design.dualstage import DualStageDesign
from dualservo.design.fixed_point import (
    FIXED_POINT_BITS,
    Format,
    RdobBlock,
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
from dualservo.design.lti import db, freqresp
from dualservo.design.margins import margins
from dualservo.design.plants import ModalPlant, PlantCase, discretize
from dualservo.design.rdob import DisturbanceObserver, equivalent_controller_response
from dualservo.validation.stability import design_digest

__all__ = ["quantisation_effects", "quantisation_key"]


@dataclass(frozen=True)
class _Quantised:
    """A candidate's blocks with the coefficients of ``fmt`` for those in ``names``."""

    design: DualStageDesign
    fw: dict[str, SosBlock | RdobBlock]
    docs: dict[str, dict]
    fmt: Format
    names: frozenset[str]

    def ratio(self, name: str, f: np.ndarray) -> np.ndarray:
        if name not in self.names or name not in self.fw:
            return np.ones(f.shape, complex)
        hq, h = self.fw[name].response(f, self.design.dt, self.fmt), doc_response(self.docs[name], f)
        # a block that is zero (the parallel structure's P_m_hat) stays zero: ratio 1
        return np.divide(hq, h, out=np.ones(f.shape, complex), where=(h != 0) | (hq != 0))

    def change(self, name: str, f: np.ndarray) -> np.ndarray:
        if name not in self.names or name not in self.fw:
            return np.zeros(f.shape, complex)
        return self.fw[name].response(f, self.design.dt, self.fmt) - doc_response(
            self.docs[name], f
        )

    def controllers(
        self,
        f: np.ndarray,
        parts: tuple[str, ...] = ("cv", "cm"),
        *,
        nominal: dict[str, np.ndarray] | None = None,
    ) -> dict[str, np.ndarray]:
        """``cv``, ``cm``, ``pm_hat`` on ``f`` [Hz] with the quantised blocks.

        The closed forms of :meth:`DualStageDesign.responses` (``nominal``, or its parts
        recomputed for ``parts`` only), each bare controller times
        the ratios ``H_q/H`` of its blocks; an RDOB's ``Q`` (which the ``q0`` roll-off
        takes to ~1e-15, where a ratio means nothing) changes by ``H_q - H`` and its
        ``P_n^-1`` by its ratio, and both enter eq. (29) / (34) through
        :func:`design.rdob.equivalent_controller_response`. ``nominal``: the design's
        ``responses(f)`` if already computed.
        """
        d, dt = self.design, self.design.dt
        out = {}
        loops: tuple[tuple[str, Literal["vcm", "pzt"], DisturbanceObserver | None], ...] = (
            ("cv", "vcm", d.vcm_dob), ("cm", "pzt", d.pzt_dob))
        for key, prefix, dob in loops:
            if key not in parts or (key == "cm" and not d.dual_stage):
                continue
            c0 = (
                nominal[key + "0"]
                if nominal is not None
                else _freqresp(d.bare_controller(prefix), f)
            )
            # in the blocks' order, not the set's (which changes with PYTHONHASHSEED), so
            # that the products, and result.json, are the same to the last bit every run
            for name in self.fw:
                if name in self.names and name.startswith(prefix + "_") and "_rdob_" not in name:
                    c0 = c0 * self.ratio(name, f)
            if dob is None:
                out[key] = c0
                continue
            q0, pn0 = (
                (nominal[f"{prefix}_q"], nominal[f"{prefix}_pn_inv"])
                if nominal is not None
                else _rdob_parts(dob, f, dt)
            )
            q = q0 + self.change(f"{prefix}_rdob_q", f)
            pn_inv = pn0 * self.ratio(f"{prefix}_rdob_nominal_inverse", f)
            out[key] = equivalent_controller_response(c0, q, pn_inv, delay_response(f, dt, dob.rel_degree))
        if d.dual_stage and "cm" in parts:
            pm_hat = nominal["pm_hat"] if nominal is not None else _freqresp(d.pm_hat, f)
            out["pm_hat"] = pm_hat * self.ratio("pm_hat", f)
        return out

    def loops(
        self, pv_sys, pm_sys, grid: np.ndarray, on_grid: dict[str, np.ndarray]
    ) -> tuple[Callable, Callable | None]:
        """``f -> C_v P_v`` and ``f -> C_m P_m`` as :meth:`DualStageDesign.loop_functions`
        forms them, with the quantised controllers. ``on_grid`` holds the nominal
        responses and plants (``pv``, ``pm``) on ``grid``, the margin search's grid, so
        that only its refinements are computed afresh."""

        def loop(key: str, plant_key: str, plant_sys) -> Callable:
            def fn(f: np.ndarray) -> np.ndarray:
                if f.shape == grid.shape and np.array_equal(f, grid):
                    return self.controllers(f, (key,), nominal=on_grid)[key] * on_grid[plant_key]
                return self.controllers(f, (key,))[key] * _freqresp(plant_sys, f)

            return fn

        return loop("cv", "pv", pv_sys), (None if pm_sys is None else loop("cm", "pm", pm_sys))


def _rdob_parts(dob, f: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``Q`` and ``P_n^-1`` of an RDOB on ``f`` [Hz] (the factors of eq. (29))."""
    return dob.q_filter.response(f, dt), _freqresp(dob.inverse, f)


def _nominal(d: DualStageDesign, f: np.ndarray) -> dict[str, np.ndarray]:
    """:meth:`DualStageDesign.responses` plus each RDOB's ``Q`` and ``P_n^-1``."""
    out = dict(d.responses(f))
    for prefix, dob in (("vcm", d.vcm_dob), ("pzt", d.pzt_dob)):
        if dob is not None:
            out[f"{prefix}_q"], out[f"{prefix}_pn_inv"] = _rdob_parts(dob, f, d.dt)
    return out


def _subset(arrays: dict[str, np.ndarray], idx: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[idx] for k, v in arrays.items()}


def _freqresp(sys, f: np.ndarray) -> np.ndarray:
    """:func:`design.lti.freqresp`, or batched solves for the few points of a refinement."""
    if np.size(f) > 8 or not sys.nstates:
        return freqresp(sys, f)
    return ss_response(sys.A, sys.B, sys.C, sys.D, f, sys.dt)


def _sensitivity(
    c: dict[str, np.ndarray], pv: np.ndarray, pm: np.ndarray | None, f: np.ndarray
) -> np.ndarray:
    """Eq. (8) (dual stage) or ``1/(1 + C_v P_v)`` from the controllers' responses ``c``."""
    if "cm" in c and pm is not None:
        return sensitivity(c["cv"], pv, c["cm"], pm, c["pm_hat"])
    return sensitivity(c["cv"], pv)


def _margin_change(q: dict, nominal: dict) -> dict:
    return {k: q[k] - nominal[k] for k in ("gain_margin_db", "phase_margin_deg")}


@dataclass(frozen=True)
class _Grid:
    """One candidate's frequency grid ``f`` [Hz] with what is evaluated on it once:
    the design's responses, the nominal plants and every plant of the set."""

    f: np.ndarray
    nominal: dict[str, np.ndarray]
    pv: np.ndarray
    pm: np.ndarray | None
    cases: list[tuple[np.ndarray, np.ndarray | None]]

    def sensitivity_db(self, c: dict[str, np.ndarray]) -> np.ndarray:
        """``20 log10 |S|`` on the nominal plant."""
        return db(_sensitivity(c, self.pv, self.pm, self.f))

    def worst_peak_db(self, c: dict[str, np.ndarray]) -> float:
        """``max 20 log10 |S|`` over the plant set (CONTRACT ``peak_sensitivity_db``)."""
        return max(float(np.max(db(_sensitivity(c, pv, pm, self.f)))) for pv, pm in self.cases)


def quantisation_key(
    designs: Mapping[str, DualStageDesign],
    filters_doc: dict,
    *,
    vcm_plant: ModalPlant,
    pzt_plant: ModalPlant | None,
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


def quantisation_effects(
    designs: Mapping[str, DualStageDesign],
    filters_doc: dict,
    *,
    vcm_plant: ModalPlant,
    pzt_plant: ModalPlant | None,
    cases: Sequence[PlantCase],
    dt: float,
    period: int,
    baseline: str,
    peak_sensitivity_limit_db: float | None = None,
    with_margins: bool = True,
) -> dict:
    """What Q15 and Q31 coefficients do to each candidate (result.json ``quantisation``).

    For each candidate and format:

    - per block: ``max |H_q/H - 1|`` up to Nyquist and where, ``max |H_q - H| / max |H|``
      (the meaningful figure where ``H`` is nearly zero, as in the RDOB's stop band), the
      largest section pole modulus before and after, and the ``|S|`` change with only that
      block quantised;
    - the sensitivity with every block quantised (each controller response times its
      blocks' ``H_q/H``, eq. (8) for dual stage, RDOBs by eq. (29)/(34)): its largest
      change ``max |20 log10 |S_q| - 20 log10 |S||`` [dB] on the nominal plant, its peak
      [dB] on the nominal plant and over the plant set, and the ``peak_sensitivity_db``
      constraint if ``peak_sensitivity_limit_db`` is given;
    - the margins of ``C_v P_v`` and ``C_m P_m`` on the nominal full-order plant, before
      and after (``with_margins``; the baseline candidate only, the margin search being
      the slow part);
    - the sections whose poles leave the unit circle once quantised.

    Parameters
    ----------
    designs : mapping of str to DualStageDesign
        The candidates by name; those with blocks in ``filters_doc`` are analysed.
    filters_doc : dict
        The filters.json document of the designs (``dualservo.export.filters_document``).
    vcm_plant, pzt_plant : ModalPlant
        The nominal full-order continuous plants; ``pzt_plant`` None for single stage.
    cases : sequence of PlantCase
        The plant set over which the peak ``|S|`` is taken.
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
        ``method``, ``formats`` (``word_bits``, ``frac_bits`` per format),
        ``peak_sensitivity_limit_db``, ``candidates`` (by name: ``float``, ``q15``,
        ``q31`` entries as listed above; frequencies in Hz, changes in dB and degrees),
        and ``refused_blocks`` (by candidate and block: why a block could not be
        realised as sections; it is left unquantised) when there are any.

    Only coefficient quantisation: signal round-off and overflow are not modelled.
    """
    fw_all, refused = firmware_blocks(filters_doc, strict=False)
    pv_sys = discretize(vcm_plant, dt)
    pm_sys = discretize(pzt_plant, dt) if pzt_plant is not None else None
    base = sensitivity_grid(dt, period)
    out: dict[str, Any] = {
        "method": "coefficient quantisation only (no signal round-off), formats as in filters.h; "
        "S by eq. (8) with each controller's response times its blocks' H_q/H "
        "(an RDOB Q plus H_q - H)",
        "formats": {f: {"word_bits": b + 1, "frac_bits": b} for f, b in FIXED_POINT_BITS.items()},
        "peak_sensitivity_limit_db": peak_sensitivity_limit_db,
        "candidates": {},
    }
    if refused:
        out["refused_blocks"] = refused  # not exported, so left unquantised below
    analysed = {c: designs[c] for c in fw_all if c in designs}
    # one grid for every candidate, so that the plant set is evaluated once
    parts = [base] + [
        np.concatenate([d.margin_grid_hz(pv_sys, pm_sys if d.dual_stage else None), block_grid(dt, fw_all[c])])
        for c, d in analysed.items()
    ]
    f = np.unique(np.concatenate(parts))
    pv, pm = freqresp(pv_sys, f), None if pm_sys is None else freqresp(pm_sys, f)
    on_cases = []
    for c in cases:
        a = discretize(c.vcm, dt)
        b = None if c.pzt is None else discretize(c.pzt, dt)
        on_cases.append(
            (
                ss_response(a.A, a.B, a.C, a.D, f, dt),
                None if b is None else ss_response(b.A, b.B, b.C, b.D, f, dt),
            )
        )
    for cand, d in analysed.items():
        dual = d.dual_stage
        grid = _Grid(
            f,
            _nominal(d, f),
            pv,
            pm if dual else None,
            [(a, b if dual else None) for a, b in on_cases],
        )
        out["candidates"][cand] = _candidate_effects(
            d,
            fw_all[cand],
            filters_doc["candidates"][cand],
            grid,
            d.margin_grid_hz(pv_sys, pm_sys if dual else None),
            pv_sys,
            pm_sys if dual else None,
            peak_sensitivity_limit_db,
            with_margins and cand == baseline,  # margins (the slow part) for the baseline only
        )
    return out


def _candidate_effects(
    d: DualStageDesign,
    fw: dict[str, SosBlock | RdobBlock],
    docs: dict[str, dict],
    grid: _Grid,
    mar_grid: np.ndarray,
    pv_sys,
    pm_sys,
    peak_limit: float | None,
    with_margins: bool,
) -> dict:
    dt, f = d.dt, grid.f
    s_db = grid.sensitivity_db(grid.nominal)
    worst = grid.worst_peak_db(grid.nominal)
    res: dict = {
        "float": {
            "peak_sensitivity_db": float(np.max(s_db)),
            "peak_sensitivity_db_all_plants": worst,
        }
    }
    # the margin search's own grid (margins() drops points below f_min_hz = 1 Hz), taken from f
    g = mar_grid[mar_grid >= 1.0]
    on_grid = {**grid.nominal, "pv": grid.pv, **({"pm": grid.pm} if grid.pm is not None else {})}
    on_grid = _subset(on_grid, np.searchsorted(f, g))

    def loop_margins(q: _Quantised) -> dict:
        lv, lm = q.loops(pv_sys, pm_sys, g, on_grid)
        out = {"vcm": margins(lv, dt=dt, grid_hz=g).as_dict()}
        if lm is not None:
            out["pzt"] = margins(lm, dt=dt, grid_hz=g).as_dict()
        return out

    if with_margins:
        # the closed forms of DualStageDesign.margins, so that the changes compare like with like
        res["float"]["margins"] = loop_margins(_Quantised(d, fw, docs, "float", frozenset()))
    for fmt in FIXED_POINT_BITS:
        blocks, unstable = {}, []
        for name, blk in fw.items():
            r0, rq = blk.pole_radii("float"), blk.pole_radii(fmt)
            alone = _Quantised(d, fw, docs, fmt, frozenset([name])).controllers(
                f, nominal=grid.nominal
            )
            entry = {
                **response_errors(blk, docs[name], f, fmt),
                "sensitivity_change_db": float(np.max(np.abs(grid.sensitivity_db(alone) - s_db))),
                "max_pole_radius": float(np.max(r0)),
                "max_pole_radius_quantised": float(np.max(rq)),
            }
            if isinstance(blk, RdobBlock):
                entry["comb_loop_gain"] = blk.comb_loop_gain(f, dt, fmt)
                entry["comb_stable"] = bool(entry["comb_loop_gain"] < 1 and np.max(rq) < 1)
            blocks[name] = entry
            unstable += [{"block": name, **u} for u in unstable_sections(blk, fmt)]
        every = _Quantised(d, fw, docs, fmt, frozenset(fw))
        cq = every.controllers(f, nominal=grid.nominal)
        sq_db = grid.sensitivity_db(cq)
        worst_q = grid.worst_peak_db(cq)
        change = np.abs(sq_db - s_db)
        i = int(np.argmax(change))
        entry = {
            "sensitivity_max_change_db": float(change[i]),
            "sensitivity_max_change_at_hz": float(f[i]),
            "peak_sensitivity_db": float(np.max(sq_db)),
            "peak_sensitivity_db_all_plants": worst_q,
            "unstable_sections": unstable,
        }
        if peak_limit is not None:
            entry["peak_sensitivity_constraint"] = {
                "value": worst_q,
                "limit": peak_limit,
                "satisfied": bool(worst_q <= peak_limit),
                "satisfied_unquantised": bool(worst <= peak_limit),
            }
        if with_margins:
            mq = loop_margins(every)
            entry["margins"] = mq
            entry["margin_changes"] = {
                k: _margin_change(mq[k], res["float"]["margins"][k]) for k in mq
            }
        entry["blocks"] = blocks
        res[fmt] = entry
    return res
