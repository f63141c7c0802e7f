"""Assemble the seed design: LQG/LTR loop controllers, notches, the PZT estimate
``P_m_hat`` of Fig. 3 and the RDOBs of Figs. 12-14, and form its loops and closed loop.

Sign convention: the PES is the measured head position relative to the track centre,
``pes = y_v + y_m + d_out + n``; the controllers act on ``e = -pes``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol

import control
import numpy as np

from dualservo.design.errors import DesignError
from dualservo.design.filters import NotchSpec, notch_bank
from dualservo.design.given import GivenController
from dualservo.design.lqg_ltr import LtrDesign
from dualservo.design.lti import close_plant, freqresp, gain, series
from dualservo.design.margins import Margins, margin_grid, margins
from dualservo.design.rdob import DisturbanceObserver

__all__ = [
    "LoopController", "RealisedController", "FeedbackController", "DualStageDesign", "CLOSED_LOOP_INPUTS",
    "CLOSED_LOOP_OUTPUTS",
]

CLOSED_LOOP_INPUTS = ("force_disturbance_A", "output_disturbance_track", "sensor_noise_track")
CLOSED_LOOP_OUTPUTS = ("pes_track", "pzt_displacement_track", "vcm_input_A", "pzt_input_V")


@dataclass(frozen=True)
class LoopController:
    """One actuator's feedback controller from ``e`` to ``u``:
    ``C = k * H(z) * N(z) * D(z) * G_LQG(z)`` with ``D`` the desired dynamics of the DPM
    (integrator (11) for the VCM, lag for the PZT), ``N`` the notch bank and ``H`` an
    optional shaping filter (the PZT's resonance inverse)."""

    ltr: LtrDesign
    desired: control.StateSpace
    loop_gain: float
    notches: tuple[NotchSpec, ...] = ()
    shaping: control.StateSpace | None = None

    def ss(self) -> control.StateSpace:
        dt = self.desired.dt
        blocks = [self.ltr.controller, self.desired, notch_bank(self.notches, dt)]
        if self.shaping is not None:
            blocks.append(self.shaping)
        return series(*blocks, gain(self.loop_gain, dt))


class RealisedController(Protocol):
    """A loop controller known by its realisation alone: one loop of the MIMO LQG
    (:class:`design.feedback.DecoupledController`)."""

    @property
    def export_note(self) -> str:
        """How the block is implemented (filters.json)."""
        ...

    def ss(self) -> control.StateSpace:
        """The controller from its loop's error to its actuator's input."""
        ...

    def response_evaluator(self) -> Callable[[np.ndarray], np.ndarray]:
        """``f_hz -> C(e^{j 2 pi f T})``, in closed form."""
        ...


FeedbackController = LoopController | GivenController | RealisedController
"""A loop's feedback controller: the LQG/LTR recipe's, one the user gave, or one known
by its realisation (a loop of the MIMO LQG)."""


@dataclass(frozen=True)
class DualStageDesign:
    """A single- or dual-stage design in the decoupled structure, RDOBs optional.

    Attributes
    ----------
    dt : float
        PES sample time [s].
    vcm, pzt : FeedbackController
        Baseline controllers ``C_v``, ``C_m`` (``pzt`` None for single stage): the
        LQG/LTR recipe's (:class:`LoopController`), given (:class:`GivenController`) or
        a loop of the MIMO LQG (:class:`RealisedController`).
    pm_hat : control.StateSpace or None
        The PZT output estimate used to decouple the loops (the nominal PZT model; zero
        for the parallel structure, both controllers on ``e``).
    vcm_dob, pzt_dob : DisturbanceObserver or None
        RDOB on the VCM loop (Figs. 12-13) and on the PZT loop (Fig. 14).
    """

    dt: float
    vcm: FeedbackController
    pzt: FeedbackController | None = None
    pm_hat: control.StateSpace | None = None
    vcm_dob: DisturbanceObserver | None = None
    pzt_dob: DisturbanceObserver | None = None
    name: str = ""
    # not an __init__ argument, so that dataclasses.replace gives the copy a cache of its own
    _cache: dict = field(default_factory=dict, init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        if (self.pzt is None) != (self.pm_hat is None):
            raise ValueError("a dual-stage design needs both a PZT controller and P_m_hat")
        if self.pzt is None and self.pzt_dob is not None:
            raise ValueError("a PZT-loop RDOB needs a PZT loop")

    @property
    def dual_stage(self) -> bool:
        return self.pzt is not None

    def dob(self, loop: Literal["vcm", "pzt"]) -> DisturbanceObserver | None:
        """The RDOB of ``loop`` (``"vcm"``: Figs. 12-13, ``"pzt"``: Fig. 14), or None."""
        if loop not in ("vcm", "pzt"):
            raise ValueError(f"loop must be 'vcm' or 'pzt', got {loop!r}")
        return self.vcm_dob if loop == "vcm" else self.pzt_dob

    def bare_controller(self, which: Literal["vcm", "pzt"]) -> control.StateSpace:
        """``C_v`` or ``C_m`` without RDOB, built once."""
        key = f"{which}0"
        if key not in self._cache:
            if which not in ("vcm", "pzt"):
                raise ValueError(f"which must be 'vcm' or 'pzt', got {which!r}")
            ctl = self.vcm if which == "vcm" else self.pzt
            if ctl is None:
                raise DesignError("a single-stage design has no PZT controller C_m")
            self._cache[key] = ctl.ss()
        return self._cache[key]

    def vcm_controller(self) -> control.StateSpace:
        """``C_v`` or, with the VCM RDOB, ``C_v,eq`` of eq. (29) (input ``e_v``)."""
        if "cv" not in self._cache:
            c = self.bare_controller("vcm")
            self._cache["cv"] = c if self.vcm_dob is None else self.vcm_dob.equivalent_controller(c)
        return self._cache["cv"]

    def pzt_controller(self) -> control.StateSpace | None:
        """``C_m`` or, with the PZT RDOB, ``C_m,eq`` of eq. (34)."""
        if self.pzt is None:
            return None
        if "cm" not in self._cache:
            c = self.bare_controller("pzt")
            self._cache["cm"] = c if self.pzt_dob is None else self.pzt_dob.equivalent_controller(c)
        return self._cache["cm"]

    def loops(
        self, vcm_plant: control.StateSpace, pzt_plant: control.StateSpace | None
    ) -> tuple[control.StateSpace, control.StateSpace | None]:
        """``L_vcm = C_v P_v`` and ``L_pzt = C_m P_m`` (RDOBs inside the controllers)."""
        lv = series(self.vcm_controller(), vcm_plant)
        if self.pzt is None or pzt_plant is None:
            return lv, None
        return lv, series(self.pzt_controller(), pzt_plant)

    def responses(self, f_hz: np.ndarray) -> dict[str, np.ndarray]:
        """Controller frequency responses on ``f_hz`` (RDOBs in closed form):
        ``cv`` (``C_v`` or ``C_v,eq``), ``cm``, ``pm_hat``; ``cv0``, ``cm0`` without RDOBs."""
        f = np.asarray(f_hz, float)
        cv0, cv = self._controller_response("vcm", f)
        out = {"cv0": cv0, "cv": cv}
        if self.dual_stage:
            out["cm0"], out["cm"] = self._controller_response("pzt", f)
            out["pm_hat"] = freqresp(self.pm_hat, f)
        return out

    def _controller_response(self, loop: Literal["vcm", "pzt"], f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One loop's controller on ``f``: without its RDOB, and with it (eq. (29) / (34))."""
        c0 = freqresp(self.bare_controller(loop), f)
        dob = self.dob(loop)
        return c0, (c0 if dob is None else dob.equivalent_response(c0, f, self.dt))

    def loop_functions(
        self, vcm_plant: control.StateSpace, pzt_plant: control.StateSpace | None
    ) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray], np.ndarray] | None]:
        """``f -> L_vcm(f)`` and ``f -> L_pzt(f)``, RDOBs evaluated in closed form."""

        # Each loop's function evaluates its own controller only (a margin search calls
        # them thousands of times on a few points).
        def lv(f: np.ndarray) -> np.ndarray:
            f = np.asarray(f, float)
            return self._controller_response("vcm", f)[1] * freqresp(vcm_plant, f)

        if not self.dual_stage or pzt_plant is None:
            return lv, None

        def lm(f: np.ndarray) -> np.ndarray:
            f = np.asarray(f, float)
            return self._controller_response("pzt", f)[1] * freqresp(pzt_plant, f)

        return lv, lm

    def margin_grid_hz(self, *plants: control.StateSpace | None) -> np.ndarray:
        """A crossover-search grid resolving the plants' resonances, the controllers'
        poles and the RDOB combs."""
        poles = [np.linalg.eigvals(np.asarray(p.A, float)) for p in plants if p is not None and p.nstates]
        for c in (self.bare_controller("vcm"), None if self.pzt is None else self.bare_controller("pzt")):
            if c is not None and c.nstates:
                poles.append(np.linalg.eigvals(np.asarray(c.A, float)))
        parts = [margin_grid(self.dt, poles=np.concatenate(poles) if poles else None)]
        for dob in (self.vcm_dob, self.pzt_dob):
            if dob is not None:
                parts.append(dob.grid_hz(self.dt))
        return np.unique(np.concatenate(parts))

    def margins(
        self, vcm_plant: control.StateSpace, pzt_plant: control.StateSpace | None
    ) -> tuple[Margins, Margins | None]:
        """Margins of ``L_vcm`` and ``L_pzt`` (Table 2's measurement, RDOBs included)."""
        grid = self.margin_grid_hz(vcm_plant, pzt_plant)
        lv, lm = self.loop_functions(vcm_plant, pzt_plant)
        mv = margins(lv, dt=self.dt, grid_hz=grid)
        return mv, (None if lm is None else margins(lm, dt=self.dt, grid_hz=grid))

    def controller_side(self) -> control.StateSpace:
        """Everything of the closed loop but the plants, built once.

        Inputs: ``y_v`` [track], ``y_m`` [track] (dual stage only), then the closed
        loop's inputs. Outputs: ``u_v + d_f`` [A], ``u_m`` [V] (dual stage only), then
        ``pes`` [track] and ``u_v`` [A]. Every block is named:
        python-control's automatic names (``sys[k]``) come from a per-process counter
        and collide between systems made in different processes.
        """
        if "controller_side" in self._cache:
            return self._cache["controller_side"]
        dt = self.dt
        cv = control.ss(self.vcm_controller(), inputs="ev", outputs="uv", name="Cv")
        sum_u = control.summing_junction(["uv", "df"], "uv_tot", dt=dt, name="sum_u")
        if self.dual_stage:
            cm = control.ss(self.pzt_controller(), inputs="e", outputs="um", name="Cm")
            ph = control.ss(self.pm_hat, inputs="um", outputs="ym_hat", name="Pm_hat")
            sum_y = control.summing_junction(["yv", "ym", "do", "n"], "pes", dt=dt, name="sum_y")
            sum_ev = control.summing_junction(["-pes", "ym_hat"], "ev", dt=dt, name="sum_ev")
            neg = control.summing_junction(["-pes"], "e", dt=dt, name="neg")
            blocks = [cv, cm, ph, sum_y, sum_ev, neg, sum_u]
            inputs, outputs = ["yv", "ym", "df", "do", "n"], ["uv_tot", "um", "pes", "uv"]
        else:
            sum_y = control.summing_junction(["yv", "do", "n"], "pes", dt=dt, name="sum_y")
            sum_ev = control.summing_junction(["-pes"], "ev", dt=dt, name="sum_ev")
            blocks = [cv, sum_y, sum_ev, sum_u]
            inputs, outputs = ["yv", "df", "do", "n"], ["uv_tot", "pes", "uv"]
        k = control.interconnect(blocks, inputs=inputs, outputs=outputs, check_unused=False)
        self._cache["controller_side"] = k
        return k

    def closed_loop(
        self, vcm_plant: control.StateSpace, pzt_plant: control.StateSpace | None
    ) -> control.StateSpace:
        """The linear closed loop (saturation left out), CONTRACT's ``closed_loops.npz``.

        The plants (strictly proper) closed around :meth:`controller_side` by
        :func:`design.lti.close_plant`; states ``(x_v, x_m, x_controllers)``.

        Inputs: force disturbance at the VCM input [A], output disturbance [track],
        sensor noise [track]. Outputs: PES [track], PZT displacement [track], VCM input
        [A], PZT input [V] (the last rows zero for single stage).
        """
        k = self.controller_side()
        if not self.dual_stage:
            A, B, C, D = close_plant(k, control.ss(vcm_plant))  # rows: u_v + d_f, pes, u_v
            # pes, (pzt displacement = 0), u_v, (pzt input = 0)
            z, zd = np.zeros((1, A.shape[0])), np.zeros((1, 3))
            C = np.vstack([C[1:2], z, C[2:3], z])
            D = np.vstack([D[1:2], zd, D[2:3], zd])
            return control.ss(A, B, C, D, self.dt)
        if pzt_plant is None:
            raise ValueError("a dual-stage closed loop needs a PZT plant")
        plant = control.append(control.ss(vcm_plant), control.ss(pzt_plant))
        A, B, C, D = close_plant(k, plant)  # rows: u_v + d_f, u_m, pes, u_v
        # pes, the PZT displacement (the PZT plant's output), u_v, u_m
        nv = vcm_plant.nstates
        ym = np.zeros((1, A.shape[0]))
        ym[0, nv : nv + pzt_plant.nstates] = np.asarray(pzt_plant.C, float)[0]
        C = np.vstack([C[2:3], ym, C[3:4], C[1:2]])
        D = np.vstack([D[2:3], np.zeros((1, 3)), D[3:4], D[1:2]])
        return control.ss(A, B, C, D, self.dt)
