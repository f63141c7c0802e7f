"""An automatic first design for a new drive: from the drive's model and plant set
alone, the report's structure (Fig. 3) with every number chosen by rule, checked on
every case, no hand-tuning.

The rules, loop by loop (the VCM loop, and the PZT loop for dual stage):

* **the loop**: the report's discrete LQG/LTR (section 3) on the nominal model with
  the desired dynamics (the integrator (11) for the VCM; for the PZT a lag with corners
  at a fifth and a half of its crossover, which lifts its low-frequency gain without
  an integrator fighting the VCM), the Kalman filter's noise ``mu`` chosen so that the
  target loop (16) crosses at the stated crossover and ``R`` small enough to recover
  it; the loop gain then puts the full-order nominal loop's crossover exactly there.
  The VCM nominal model is the double integrator fitted to the full model at a third
  of the crossover (the rigid body, or the NSS benchmark's low-frequency mode), in
  eq. (4)'s form; the PZT's is ``K_m z^-1`` with ``K_m`` its static gain (eq. (5)),
  which is also ``P_m_hat``.
* **notches from the modes**: every mode above twice the crossover (a low-frequency
  mode, the NSS benchmark's "rigid body", is the loop's to shape) whose aliased
  frequency the loop crosses with less than the asked gain margin plus 6 dB to spare
  gets a notch there, its
  zero damping set for the depth that leaves that much, its pole damping wide enough
  for the plant set's spread of that mode's frequency (twice the largest relative
  shift, at least 0.1); the VCM loop also gets a second-order roll-off (corner at six
  times its crossover): a notch follows a mode's nominal frequency, a roll-off
  gain-stabilises it wherever the plant set moves it.
* **checked on every case** (:func:`design.margin_set.margin_set`): while a crossing
  breaks the requirement, the notch of the mode it sits next to (the nearest, within
  25 % in frequency) is made deeper and wider (a mode without a notch gets one); a notch
  at its limit (60 dB, pole damping 0.7) lowers the roll-off by 15 % (down to 2.5 times
  the crossover), then the crossover by 10 %, as does a crossing that no mode explains;
  margins met on a closed loop that is unstable (a pole on the unit circle the
  classical margins do not read) lower the crossovers by 10 %. At most ``max_rounds``
  rounds, then :class:`FirstDesignError` names the cases and crossings still short.

Every case's closed loop is then stable by its eigenvalues (:func:`design.lti.spectral_radius`
of :meth:`design.dualstage.DualStageDesign.closed_loop`), which the result records.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import control
import numpy as np

from dualservo.design.dualstage import DualStageDesign, LoopController
from dualservo.design.errors import DesignError
from dualservo.design.filters import NotchSpec, integrator, lag_compensator
from dualservo.design.lqg_ltr import design_plant_model, lqg_ltr, target_feedback_loop
from dualservo.design.lti import spectral_radius
from dualservo.design.margin_set import MarginRequirement, MarginSet, MarginViolation, margin_set, siso_response
from dualservo.design.plants import ModalPlant, PlantCase, discretize

__all__ = ["FirstDesignError", "FirstDesignSpec", "FirstDesign", "first_design", "aliased_hz"]

MIN_NOTCH_POLE_DAMPING = 0.1
MAX_NOTCH_POLE_DAMPING = 0.7
MIN_NOTCH_DEPTH_DB = 6.0
MAX_NOTCH_DEPTH_DB = 60.0
ROLLOFF_START = 6.0
ROLLOFF_MIN = 2.5


class FirstDesignError(DesignError):
    """No first design meets the requirement on every case; ``violations`` are the
    crossings still short at the last round."""

    def __init__(self, message: str, violations: tuple[MarginViolation, ...] = (), log: tuple[str, ...] = ()):
        super().__init__(message)
        self.violations = violations
        self.log = log


@dataclass(frozen=True)
class FirstDesignSpec:
    """What the user states.

    Attributes
    ----------
    vcm_crossover_hz : float
        The VCM loop's crossover asked [Hz] (lowered by the rules if it cannot be met).
    pzt_crossover_hz : float or None
        The PZT loop's [Hz]; None: single stage.
    requirement : MarginRequirement
        Asked of every loop at every crossing on every case.
    max_rounds : int
        Rounds of the check-and-adjust rules.
    """

    vcm_crossover_hz: float
    pzt_crossover_hz: float | None = None
    requirement: MarginRequirement = MarginRequirement()
    max_rounds: int = 30

    def __post_init__(self) -> None:
        if not self.vcm_crossover_hz > 0 or (self.pzt_crossover_hz is not None and not self.pzt_crossover_hz > 0):
            raise DesignError(f"crossovers must be > 0 Hz, got {self.vcm_crossover_hz}, {self.pzt_crossover_hz}")


@dataclass(frozen=True)
class FirstDesign:
    """The first design and how it was reached.

    Attributes
    ----------
    design : DualStageDesign
        Its controllers (no RDOB).
    margins : MarginSet
        Every crossing of every loop on every case.
    spectral_radius : tuple of float
        Every case's closed loop (eigenvalues).
    vcm_crossover_hz, pzt_crossover_hz : float, float or None
        The crossovers reached on the nominal plant.
    rounds : int
        Rounds of the rules it took.
    log : tuple of str
        What each round changed.
    """

    design: DualStageDesign
    margins: MarginSet
    spectral_radius: tuple[float, ...]
    vcm_crossover_hz: float
    pzt_crossover_hz: float | None
    rounds: int
    log: tuple[str, ...] = field(default=())

    @property
    def stable(self) -> bool:
        return all(r < 1 for r in self.spectral_radius)


def aliased_hz(f_hz: float, dt: float) -> float:
    """``f_hz`` folded into ``[0, 1/(2 dt)]`` (where a mode above Nyquist shows)."""
    fs = 1.0 / dt
    r = f_hz % fs
    return float(min(r, fs - r))


def _double_integrator_gain(plant: ModalPlant, f_fit_hz: float) -> float:
    """``K`` of ``K / s^2`` matching ``|G|`` at ``f_fit_hz`` (the full model's low band)."""
    return float(abs(replace(plant, input_delay_s=0.0, loop_gain=1.0).response_s(np.array([f_fit_hz]))[0])
                 * (2 * np.pi * f_fit_hz) ** 2)


def _nominal_double_integrator(k: float, dt: float) -> control.StateSpace:
    """``k / s^2`` as eq. (4) prints it, ``B = [T^2 k, T k]``: its zero at ``z = 0``.

    The exact ZOH (``T^2/2`` in ``B``) has its zero at ``z = -1``, which the cheap-control
    recovery cancels with a controller pole at Nyquist: the classical margins do not see
    a pole on the unit circle, the closed loop on the full plant is then unstable at
    Nyquist (found so on the seed drive). eq. (4)'s model has no such zero."""
    return control.ss([[1.0, dt], [0.0, 1.0]], [[dt * dt * k], [dt * k]], [[1.0, 0.0]], [[0.0]], dt)


def _tfl_crossover(dpm: control.StateSpace, mu: float) -> float:
    """Crossover [Hz] of the target loop (16) for the Kalman noise ``mu``: its first
    0 dB crossing on a log grid (the loop falls through 0 dB once, as a Kalman filter
    loop does), interpolated in log frequency."""
    from dualservo.design.lqg_ltr import kalman_filter_gain

    A, B, C = (np.asarray(m, float) for m in (dpm.A, dpm.B, dpm.C))
    _, F = kalman_filter_gain(A, C, B, mu)
    f = np.logspace(-1, np.log10(0.49 / dpm.dt), 800)
    lm = np.log(np.abs(siso_response(target_feedback_loop(dpm, F))(f)))
    below = np.nonzero(lm < 0)[0]
    if below.size == 0 or below[0] == 0:
        return float("nan")
    i = below[0]
    t = lm[i - 1] / (lm[i - 1] - lm[i])
    return float(np.exp(np.log(f[i - 1]) + t * (np.log(f[i]) - np.log(f[i - 1]))))


def _ltr_for_crossover(nominal: control.StateSpace, desired: control.StateSpace, crossover_hz: float):
    """The LQG/LTR (section 3) whose target loop crosses at ``crossover_hz``: ``mu`` by
    bisection in log10 (a larger ``mu`` is a slower filter, a lower crossover)."""
    dpm = design_plant_model(nominal, desired)
    lo, hi = -20.0, 20.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        try:
            fc = _tfl_crossover(dpm, 10**mid)
        except DesignError:
            fc = float("nan")
        if not np.isfinite(fc) or fc < crossover_hz:
            hi = mid
        else:
            lo = mid
    return lqg_ltr(dpm, mu=10 ** (0.5 * (lo + hi)), R=1e-12 * _cheap_scale(dpm))


def _loop_controller(ltr, desired: control.StateSpace, full: control.StateSpace, crossover_hz: float,
                     notches: tuple[NotchSpec, ...]) -> LoopController:
    """``ltr``'s loop with ``notches`` and the gain that puts the full-order loop's
    crossing at ``crossover_hz``."""
    ctl = LoopController(ltr, desired, 1.0, notches)
    f = np.array([crossover_hz])
    g = abs(siso_response(ctl.ss())(f)[0] * siso_response(full)(f)[0])
    return replace(ctl, loop_gain=float(1.0 / g))


def _cheap_scale(dpm: control.StateSpace) -> float:
    """A control weight scale: ``|C B|^2`` of the design plant model (``R`` relative to
    it keeps the recovery the same for any plant gain)."""
    cb = float((np.asarray(dpm.C) @ np.asarray(dpm.B)).item())
    return cb * cb


def _mode_spread(cases: Sequence[PlantCase], actuator: str, index: int) -> float:
    """The largest relative shift of mode ``index``'s frequency over the cases."""
    plants = [c.vcm if actuator == "vcm" else c.pzt for c in cases]
    f = np.array([p.modes[index].freq_hz for p in plants if p is not None])
    return float(np.max(np.abs(f / f[0] - 1))) if f.size else 0.0


def _initial_notches(ctl: LoopController, plant: ModalPlant, full: control.StateSpace, cases: Sequence[PlantCase],
                     actuator: str, dt: float, gm_db: float, crossover_hz: float) -> list[NotchSpec]:
    """A notch at every mode whose resonance the loop crosses with less than ``gm_db +
    6`` dB to spare (see the module docstring)."""
    c = siso_response(ctl.ss())
    p = siso_response(full)
    out = []
    for i, m in enumerate(plant.modes):
        fa = aliased_hz(m.freq_hz, dt)
        # in-band modes (a low-frequency "rigid body" mode) are the loop's to shape, not notches'
        if fa < 2 * crossover_hz or fa >= 0.5 / dt * 0.999:
            continue
        spread = _mode_spread(cases, actuator, i)
        zp = float(np.clip(2 * spread + 2 * m.damping, MIN_NOTCH_POLE_DAMPING, MAX_NOTCH_POLE_DAMPING))
        f = fa * (1 + np.linspace(-1.5, 1.5, 61) * max(spread, m.damping, 0.01))
        f = f[(f > 1) & (f < 0.5 / dt)]
        peak_db = float(np.max(20 * np.log10(np.abs(c(f) * p(f)))))
        need = peak_db + gm_db + 6.0
        if need <= 0:
            continue
        depth = max(need, MIN_NOTCH_DEPTH_DB)
        out.append(NotchSpec(fa, zp * 10 ** (-depth / 20), zp))
    return out


@dataclass
class _Loop:
    """One loop being designed: its models, crossover and notches."""

    name: str
    plant: ModalPlant
    full: control.StateSpace
    nominal: control.StateSpace
    desired: control.StateSpace
    crossover_hz: float
    notches: list[NotchSpec]
    rolloff: float | None = None  # the roll-off's corner over the crossover [-] (None: no roll-off)
    dt: float = 0.0

    _ltr: dict = field(default_factory=dict)

    def rolloff_filter(self) -> NotchSpec | None:
        """A second-order low-pass at ``rolloff`` times the crossover (damping 0.6), its
        zeros near Nyquist: the gain stabilisation the modes above the band need
        whatever their shift (a notch follows the nominal frequency only)."""
        if self.rolloff is None:
            return None
        nyq = 0.5 / self.dt
        return NotchSpec(0.95 * nyq, 0.3, 0.6, min(self.rolloff * self.crossover_hz, 0.8 * nyq))

    def controller(self) -> LoopController:
        if self.crossover_hz not in self._ltr:  # the LQG/LTR once a crossover
            self._ltr[self.crossover_hz] = _ltr_for_crossover(self.nominal, self.desired, self.crossover_hz)
        lp = self.rolloff_filter()
        return _loop_controller(self._ltr[self.crossover_hz], self.desired, self.full, self.crossover_hz,
                                tuple(self.notches) + (() if lp is None else (lp,)))


def first_design(vcm: ModalPlant, pzt: ModalPlant | None, cases: Sequence[PlantCase], dt: float,
                 spec: FirstDesignSpec) -> FirstDesign:
    """The first design of a drive (module docstring).

    Parameters
    ----------
    vcm, pzt : ModalPlant
        The nominal full-order models (``pzt`` None, or ``spec.pzt_crossover_hz`` None:
        single stage).
    cases : sequence of PlantCase
        The drive's plant set, nominal first.
    dt : float
        PES sample time [s].
    spec : FirstDesignSpec

    Raises
    ------
    FirstDesignError
        The rules ran out of rounds with crossings short of the requirement (named).
    """
    dual = pzt is not None and spec.pzt_crossover_hz is not None
    if not cases:
        raise DesignError("a first design needs the plant set (at least the nominal case)")
    req = spec.requirement if dual else replace(spec.requirement, loops=("vcm", "pes"))
    pv = discretize(vcm, dt)
    loops = {"vcm": _Loop("vcm", vcm, pv, _nominal_double_integrator(
        _double_integrator_gain(vcm, spec.vcm_crossover_hz / 3), dt), integrator(dt), spec.vcm_crossover_hz, [],
        ROLLOFF_START, dt)}
    pm_hat = None
    if dual:
        assert pzt is not None and spec.pzt_crossover_hz is not None
        km = float(abs(replace(pzt, input_delay_s=0.0, loop_gain=1.0).response_s(np.array([1e-6]))[0]))
        if not km > 0:
            raise DesignError("the PZT model has no static gain: eq. (5)'s K_m z^-1 cannot stand for it")
        pm_hat = control.ss([[0.0]], [[km]], [[1.0]], [[0.0]], dt)
        fc = spec.pzt_crossover_hz
        loops["pzt"] = _Loop("pzt", pzt, discretize(pzt, dt), pm_hat, lag_compensator(fc / 2, fc / 5, dt), fc, [],
                             None, dt)
    for lp in loops.values():
        lp.notches = _initial_notches(lp.controller(), lp.plant, lp.full, cases, lp.name, dt,
                                      spec.requirement.gain_margin_db, lp.crossover_hz)
    log: list[str] = []
    cases = tuple(cases)
    for rnd in range(1, spec.max_rounds + 1):
        design = _assemble(loops, pm_hat, dt)
        ms = margin_set(design, cases, dt, loops=("vcm", "pzt", "pes") if dual else ("vcm", "pes"))
        bad = ms.violations(req)
        if not bad:
            radius = tuple(spectral_radius(np.asarray(design.closed_loop(discretize(c.vcm, dt), discretize(
                c.pzt, dt) if dual and c.pzt is not None else None).A, float)) for c in cases)
            if all(r < 1 for r in radius):
                return FirstDesign(design, ms, radius, loops["vcm"].crossover_hz,
                                   loops["pzt"].crossover_hz if dual else None, rnd, tuple(log))
            log.append(f"round {rnd}: margins met but unstable on "
                       f"{[c.label for c, r in zip(cases, radius) if r >= 1]}: crossovers lowered 10 %")
            for lp in loops.values():
                lp.crossover_hz *= 0.9
            continue
        log.append(f"round {rnd}: " + _adjust(loops, bad, cases, dt))
    raise FirstDesignError(
        f"no first design met |GM| >= {req.gain_margin_db} dB and |PM| >= {req.phase_margin_deg} deg in "
        f"{spec.max_rounds} rounds; short: " + "; ".join(str(v) for v in bad[:6]) + (" ..." if len(bad) > 6 else ""),
        tuple(bad), tuple(log))


def _assemble(loops: dict[str, _Loop], pm_hat: control.StateSpace | None, dt: float) -> DualStageDesign:
    vc = loops["vcm"].controller()
    pc = loops["pzt"].controller() if "pzt" in loops else None
    return DualStageDesign(dt, vc, pc, pm_hat, name="first_design")


def _adjust(loops: dict[str, _Loop], bad: Sequence[MarginViolation], cases: Sequence[PlantCase], dt: float) -> str:
    """One round of the rules: deepen and widen (or add) the notch next to each short
    crossing, or lower the crossover of a loop whose short crossing no mode explains."""
    done: list[str] = []
    lowered: set[str] = set()
    touched: set[tuple[str, int]] = set()
    for v in bad:
        names = ["vcm", "pzt"] if v.loop == "pes" else [v.loop]
        # the nearest mode (aliased) of the loops involved, within 25 % and above the crossover
        hit, best = None, 0.25
        for name in names:
            lp = loops.get(name)
            if lp is None:
                continue
            for i, m in enumerate(lp.plant.modes):
                fa = aliased_hz(m.freq_hz, dt)
                off = abs(v.freq_hz / fa - 1) if fa > 1 else np.inf
                if off <= best and v.freq_hz > 1.5 * lp.crossover_hz:
                    hit, best = (name, i, fa), off
        if hit is None:
            name = names[0] if v.freq_hz < 1.5 * loops["vcm"].crossover_hz or len(names) == 1 else names[-1]
            if name not in lowered:
                loops[name].crossover_hz *= 0.9
                lowered.add(name)
                done.append(f"{name} crossover to {loops[name].crossover_hz:.0f} Hz ({v})")
            continue
        name, i, fa = hit
        if (name, i) in touched:
            continue
        touched.add((name, i))
        lp = loops[name]
        k = next((j for j, n in enumerate(lp.notches) if abs(n.freq_hz / fa - 1) < 1e-9), None)
        if k is None:
            spread = _mode_spread(cases, name, i)
            zp = float(np.clip(2 * spread + 2 * lp.plant.modes[i].damping, MIN_NOTCH_POLE_DAMPING,
                               MAX_NOTCH_POLE_DAMPING))
            lp.notches.append(NotchSpec(fa, zp * 10 ** (-MIN_NOTCH_DEPTH_DB / 20), zp))
            done.append(f"{name} notch added at {fa:.0f} Hz ({v})")
        else:
            n = lp.notches[k]
            if n.zeta_pole >= MAX_NOTCH_POLE_DAMPING and n.depth_db <= -MAX_NOTCH_DEPTH_DB:
                # as wide and deep as a notch goes: the loop's gain must come down there, by
                # the roll-off first, by the crossover when the roll-off is at its limit
                if name in lowered:
                    continue
                lowered.add(name)
                if lp.rolloff is None or lp.rolloff > ROLLOFF_MIN:
                    lp.rolloff = ROLLOFF_START if lp.rolloff is None else max(lp.rolloff * 0.85, ROLLOFF_MIN)
                    done.append(f"{name} roll-off to {lp.rolloff * lp.crossover_hz:.0f} Hz (its notch at {fa:.0f} Hz "
                                f"is at its limit; {v})")
                    continue
                lp.crossover_hz *= 0.9
                done.append(f"{name} crossover to {lp.crossover_hz:.0f} Hz (its notch at {fa:.0f} Hz and its roll-off "
                            f"are at their limits; {v})")
                continue
            zp = min(n.zeta_pole * 1.3, MAX_NOTCH_POLE_DAMPING)
            zz = max(n.zeta_zero / 2 * zp / n.zeta_pole, zp * 10 ** (-MAX_NOTCH_DEPTH_DB / 20))
            lp.notches[k] = NotchSpec(n.freq_hz, zz, zp)
            done.append(f"{name} notch at {fa:.0f} Hz {lp.notches[k].depth_db:.1f} dB, pole damping {zp:.2f} ({v})")
    return "; ".join(done)
