"""The seed-reproduction study: Table 2 and the other printed numbers for the
reconstructed design and for the report read literally, stability, and the figure data."""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np

from dualservo.design.dualstage import DualStageDesign, LoopController
from dualservo.design.grids import sensitivity_grid
from dualservo.design.plants import ModalPlant, PlantCase
from dualservo.validation.cache import RunCache
from dualservo.validation.judge import LoopMargins, candidate_margins
from dualservo.validation.reproduction import SeedCheck, figure_data, seed_checks, table2_margins
from dualservo.validation.stability import CaseStability, case_stability, stability_sweep

__all__ = ["AsWritten", "SeedStudy", "seed_study"]


@dataclass(frozen=True)
class AsWritten:
    """The report's design read literally: its baseline, nominal plants and nominal case."""

    baseline: DualStageDesign
    vcm_plant: ModalPlant
    pzt_plant: ModalPlant | None
    nominal_case: PlantCase


@dataclass(frozen=True)
class SeedStudy:
    """What the seed reproduction computed: the seed checks, Table 2 as reconstructed
    and as written, the as-written closed loop's stability, every candidate's margins
    (RDOBs included) and stability on every case, and the figure data on ``f_hz`` [Hz]."""

    checks: tuple[SeedCheck, ...]
    table2: LoopMargins
    as_written: LoopMargins | None
    as_written_stability: CaseStability | None
    as_written_note: str
    with_rdob: dict[str, LoopMargins]
    stability: dict[str, tuple[CaseStability, ...]]
    figures: dict
    f_hz: np.ndarray


def seed_study(
    designs: dict[str, DualStageDesign],
    baseline: str,
    *,
    vcm_plant: ModalPlant,
    pzt_plant: ModalPlant | None,
    vcm_nominal: control.StateSpace,
    vcm_controller: LoopController,
    pzt_controller: LoopController | None,
    cases: tuple[PlantCase, ...],
    dt: float,
    rpm: float,
    sectors: int,
    rdob_alpha: float,
    as_written: AsWritten | None = None,
    as_written_error: str = "",
    jobs: int = 1,
    cache: RunCache | None = None,
) -> SeedStudy:
    """Table 2 and every other printed number for the reconstructed design (the
    ``baseline`` of ``designs``) and, if given, the design read literally; stability of
    every candidate on every case; the data of the report's figures.

    Parameters
    ----------
    designs, baseline : dict of str to DualStageDesign, str
        The candidates by name and the baseline's name.
    vcm_plant, pzt_plant : ModalPlant
        Nominal full-order plants (``pzt_plant`` None for single stage).
    vcm_nominal : control.StateSpace
        The VCM design model of eq. (4).
    vcm_controller, pzt_controller : LoopController
        The baseline controllers (their LQG/LTR records feed the Theorem-1 checks).
    cases : tuple of PlantCase
        The plant set.
    dt, rpm, sectors : float, float, int
        PES sample time [s], spindle speed [rev/min], servo sectors [-].
    rdob_alpha : float
        The VCM RDOB's alpha [-] (the report's 0.999 where there is none).
    as_written, as_written_error : AsWritten or None, str
        The design read literally, or why it could not be built.
    """
    base = designs[baseline]
    mv, mm = table2_margins(base, vcm_plant, pzt_plant)
    pzt_ltr = None if pzt_controller is None else pzt_controller.ltr
    checks = seed_checks(
        dt, rpm, sectors, mv, mm, alpha=rdob_alpha, vcm_ltr_recovery=vcm_controller.ltr.recovery_error,
        pzt_ltr_recovery=None if pzt_ltr is None else pzt_ltr.recovery_error,
        pzt_control_weight=None if pzt_ltr is None else pzt_ltr.R,
    )
    aw = aw_stab = None
    if as_written is not None:
        av, am = table2_margins(as_written.baseline, as_written.vcm_plant, as_written.pzt_plant)
        aw = LoopMargins(av, am)
        b = as_written.baseline
        bare = DualStageDesign(b.dt, b.vcm, b.pzt, b.pm_hat, name="as_written")
        aw_stab = case_stability(bare, as_written.nominal_case, b.dt)
    stability = {name: stability_sweep(d, cases, dt, jobs=jobs, cache=cache) for name, d in designs.items()}
    f = sensitivity_grid(dt, sectors)
    figs = figure_data(base, vcm_plant, pzt_plant, vcm_nominal, f_hz=f, period=sectors)
    with_rdob = candidate_margins(designs, vcm_plant, pzt_plant, dt, cache)
    return SeedStudy(tuple(checks), LoopMargins(mv, mm), aw, aw_stab, as_written_error, with_rdob, stability, figs, f)
