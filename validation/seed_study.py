"""The seed-reproduction study: Table 2 and the other printed numbers for the
reconstructed design and for the report read literally, stability, and the figure data."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from design.margins import Margins
from design.plants import discretize
from dualservo.build import Built
from validation.reproduction import SeedCheck, figure_data, seed_checks, sensitivity_grid, table2_margins
from validation.stability import CaseStability, case_stability, stability_sweep

__all__ = ["LoopMargins", "SeedStudy", "seed_study", "candidate_margins"]


@dataclass(frozen=True)
class LoopMargins:
    vcm: Margins
    pzt: Margins | None


@dataclass(frozen=True)
class SeedStudy:
    checks: tuple[SeedCheck, ...]
    table2: LoopMargins
    as_written: LoopMargins | None
    as_written_stability: CaseStability | None
    as_written_note: str
    with_rdob: dict[str, LoopMargins]
    stability: dict[str, tuple[CaseStability, ...]]
    figures: dict
    f_hz: np.ndarray


def candidate_margins(built: Built) -> dict[str, LoopMargins]:
    """Margins of each candidate's loops (RDOBs included) on the nominal full plants."""
    pv = discretize(built.vcm_plant, built.dt)
    pm = discretize(built.pzt_plant, built.dt) if built.pzt_plant is not None else None
    out = {}
    for name, d in built.candidates.items():
        mv, mm = d.margins(pv, pm if d.dual_stage else None)
        out[name] = LoopMargins(mv, mm)
    return out


def seed_study(built: Built, as_written: Built | None, as_written_error: str = "", *, jobs: int = 1, cache=None) -> SeedStudy:
    base = built.candidates[built.baseline_name]
    mv, mm = table2_margins(base, built.vcm_plant, built.pzt_plant)
    p = built.problem
    alpha = p.design.vcm_rdob.alpha if p.design.vcm_rdob is not None else 0.999
    pzt_dpm = built.pzt_controller.ltr.dpm if built.pzt_controller is not None else None
    checks = seed_checks(
        built.dt, p.timing.rpm, p.timing.sectors, mv, mm, alpha=alpha,
        vcm_ltr_recovery=built.vcm_controller.ltr.recovery_error, pzt_dpm=pzt_dpm,
    )
    aw = aw_stab = None
    note = as_written_error
    if as_written is not None:
        aw_base = as_written.candidates[as_written.baseline_name]
        av, am = table2_margins(aw_base, as_written.vcm_plant, as_written.pzt_plant)
        aw = LoopMargins(av, am)
        bare = type(aw_base)(aw_base.dt, aw_base.vcm, aw_base.pzt, aw_base.pm_hat, name="as_written")
        aw_stab = case_stability(bare, as_written.cases[0], as_written.dt)
    stability = {
        name: stability_sweep(d, built.cases, built.dt, jobs=jobs, cache=cache) for name, d in built.candidates.items()
    }
    f = sensitivity_grid(built.dt, p.timing.sectors)
    figs = figure_data(base, built.vcm_plant, built.pzt_plant, built.vcm_nominal, f_hz=f, period=p.timing.sectors)
    return SeedStudy(tuple(checks), LoopMargins(mv, mm), aw, aw_stab, note, candidate_margins(built), stability, figs, f)
