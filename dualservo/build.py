"""From a validated problem to design objects: plants, controllers, RDOBs, candidates.

The design layer knows nothing about problem files; this module is the only place
where schema fields meet design functions.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import control
import numpy as np
import scipy.signal as sig

from dualservo.datafiles import read_arrays
from dualservo.design.dualstage import DualStageDesign, LoopController
from dualservo.design.filters import (
    NotchSpec,
    integrator,
    lag_compensator,
    zero_phase_bandpass,
    zero_phase_lowpass,
    zero_phase_product,
)
from dualservo.design.given import GivenController, given_controller
from dualservo.design.lqg_ltr import design_plant_model, lqg_ltr
from dualservo.design.lti import gain as static_gain
from dualservo.design.multirate import MultirateInput
from dualservo.design.plants import (
    ModalPlant,
    Mode,
    Plant,
    PlantCase,
    StatePlant,
    discretize,
    nominal_pzt,
    nominal_vcm,
    resonance_inverse,
)
from dualservo.design.plantsets import RandomSpread, VariationTable, plant_cases, random_population
from dualservo.design.rdob import DisturbanceObserver, rdob_q_filter, relative_degree
from dualservo.drive_disturbances import problem_disturbances
from dualservo.problem import (
    ControllerSpec,
    MultirateFilterSpec,
    NamedPlantSet,
    PlantFileSpec,
    Problem,
    ProblemError,
    RandomSpreadSpec,
    RdobSpec,
    VariationSpec,
)
from dualservo.validation.disturbances import DisturbanceModel
from dualservo.validation.metrics import SUBSTEP_KEYS
from dualservo.validation.sampled_data import SampledDataModel

__all__ = ["Built", "build"]


@dataclass(frozen=True)
class Built:
    """Everything a problem defines, built once.

    ``vcm_plant``, ``pzt_plant`` are the full-order models the candidates are judged on
    and ``vcm_zoh``, ``pzt_zoh`` their exact ZOH discretisations at ``dt``
    (:func:`design.plants.discretize`); ``vcm_nominal``, ``pzt_nominal`` the design
    models of eq. (3)-(5). ``disturbances``: what a run simulates, the drive's
    ``[disturbances]`` with the ``[validation]`` choices (None without ``[validation]``),
    or the sampled-data protocol of ``[disturbances.subsampled]``.
    """

    problem: Problem
    dt: float
    vcm_plant: ModalPlant
    pzt_plant: ModalPlant | None
    vcm_zoh: control.StateSpace
    pzt_zoh: control.StateSpace | None
    vcm_nominal: control.StateSpace
    pzt_nominal: control.StateSpace | None
    vcm_controller: LoopController
    pzt_controller: LoopController | None
    vcm_dob: DisturbanceObserver | None
    pzt_dob: DisturbanceObserver | None
    candidates: dict[str, DualStageDesign]
    cases: tuple[PlantCase, ...]
    disturbances: DisturbanceModel | SampledDataModel | None = None

    @property
    def baseline_name(self) -> str:
        return next(c.name for c in self.problem.candidates if c.role == "baseline")


def _modes(specs) -> tuple[Mode, ...]:
    return tuple(Mode(m.freq_hz, m.damping, m.gain) for m in specs)


def _notches(specs) -> tuple[NotchSpec, ...]:
    return tuple(NotchSpec(n.freq_hz, n.zeta_zero, n.zeta_pole, n.pole_freq_hz) for n in specs)


@contextmanager
def _section(key: str) -> Iterator[None]:
    """Turn a design step's failure into bad input keyed to the problem section it built.

    The design layer raises :class:`~design.errors.DesignError` (a ``ValueError``) for
    data it cannot design with, and numpy and scipy raise ``ValueError`` (``LinAlgError``
    among them) or ``ArithmeticError`` on values that overflow a derived quantity; each
    becomes one ``(key, reason)`` of a :class:`ProblemError`.
    """
    try:
        yield
    except ProblemError:
        raise
    except (ValueError, ArithmeticError) as exc:
        raise ProblemError("", [(key, str(exc) or type(exc).__name__)]) from None


def _finite_controller(c: LoopController, name: str) -> None:
    """Form the controller's state space once, refusing one that overflowed (a notch
    damping or a gain so large its coefficients are inf or NaN)."""
    sys = c.ss()
    if not all(np.all(np.isfinite(np.asarray(m, float))) for m in (sys.A, sys.B, sys.C, sys.D)):
        raise ValueError(f"the {name} controller (LQG/LTR, desired dynamics, notches, gain) is not finite")


def _given(spec: ControllerSpec, dt: float, key: str, track_pitch_m: float) -> GivenController:
    """A candidate's own controller (inline or from its file) at the PES sample time; an
    input in m (``input_unit``) taken to track by the pitch."""
    fields = {k: getattr(spec, k) for k in ("sos", "gain", "num", "den", "A", "B", "C", "D")}
    source, sample_time = "inline", spec.dt_s
    if spec.file is not None:
        source = Path(spec.file).name
        try:
            arrays = read_arrays(spec.file)
        except ValueError as exc:
            raise ProblemError("", [(f"{key}.file", str(exc))]) from None
        found = {k: arrays[spec.prefix + k] for k in (*fields, "dt_s") if spec.prefix + k in arrays}
        if "gain" not in found and spec.prefix + "g" in arrays:
            found["gain"] = arrays[spec.prefix + "g"]
        if not any(k in found for k in ("sos", "num", "den", "A", "B", "C", "D")):
            raise ProblemError("", [(f"{key}.file", f"{spec.file} holds none of {spec.prefix}sos, {spec.prefix}num/"
                                     f"{spec.prefix}den, {spec.prefix}A..D; it has {', '.join(sorted(arrays))}")])
        if "dt_s" in found:
            file_dt = float(np.ravel(found.pop("dt_s"))[0])
            if sample_time is not None and abs(sample_time - file_dt) > 1e-9 * file_dt:
                raise ProblemError("", [(f"{key}.dt_s", f"{sample_time:g} s, the file says {file_dt:g} s")])
            sample_time = file_dt
        fields = {k: (np.ravel(v) if k in ("num", "den") else v) for k, v in found.items()}
        if "gain" in fields:
            fields["gain"] = float(np.ravel(fields["gain"])[0])
    if sample_time is not None and abs(sample_time - dt) > 1e-9 * dt:
        raise ProblemError("", [(f"{key}.dt_s", f"{sample_time:.9g} s is not the drive's PES sample time {dt:.9g} s (a "
                                 "controller at another rate must be resampled, or the drive's timing changed)")])
    gain_value = fields.pop("gain", None)
    if spec.input_unit == "m":  # C(z) e_m = C(z) pitch e_track: the gain times the pitch
        if fields.get("B") is not None and fields.get("D") is not None:
            fields["B"] = np.asarray(fields["B"], float) * track_pitch_m
            fields["D"] = np.asarray(fields["D"], float) * track_pitch_m
        elif fields.get("num") is not None:
            fields["num"] = np.asarray(fields["num"], float) * track_pitch_m
        else:
            gain_value = (1.0 if gain_value is None else gain_value) * track_pitch_m
    return given_controller(dt=dt, gain=1.0 if gain_value is None else gain_value, acts_on=spec.acts_on,
                            source=source, **fields)


def _multirate(spec: MultirateFilterSpec | None, ratio: int, dt: float, key: str) -> MultirateInput | None:
    """The multirate input of an actuator (``timing.input_rate_ratio`` > 1): its filter
    read from its file and checked to run at ``T_s / ratio``."""
    if ratio == 1:
        return None
    if spec is None:
        return MultirateInput(ratio)
    try:
        arrays = read_arrays(spec.file)
    except ValueError as exc:
        raise ProblemError("", [(f"{key}.file", str(exc))]) from None
    missing = [spec.prefix + k for k in "ABCD" if spec.prefix + k not in arrays]
    if missing:
        raise ProblemError("", [(f"{key}.file", f"{spec.file} has no {', '.join(missing)}")])
    tu = dt / ratio
    file_dt = arrays.get(spec.prefix + "dt_s")
    for given, where in ((spec.dt_s, f"{key}.dt_s"), (None if file_dt is None else float(np.ravel(file_dt)[0]),
                                                       f"{key}.file")):
        if given is not None and abs(given - tu) > 1e-9 * tu:
            raise ProblemError("", [(where, f"the filter's sample time {given:.9g} s is not T_s / input_rate_ratio = "
                                     f"{tu:.9g} s")])
    try:
        A, B, C, D = (np.atleast_2d(np.asarray(arrays[spec.prefix + k], float)) for k in "ABCD")
        return MultirateInput(ratio, control.ss(A, B, C, D, tu))
    except ValueError as exc:
        raise ProblemError("", [(f"{key}.file", f"{spec.file}: not a SISO state space: {exc}")]) from None


def _file_plant(spec: PlantFileSpec, delay_s: float, ky: float, key: str) -> StatePlant:
    """An actuator's continuous model from its file, its output scaled to track."""
    try:
        arrays = read_arrays(spec.file)
    except ValueError as exc:
        raise ProblemError("", [(f"{key}.file", str(exc))]) from None
    names = ("A", "B", "C", "D", "num", "den", "dt_s")
    named = {k: arrays[spec.prefix + k] for k in names if spec.prefix + k in arrays}
    if "dt_s" in named:
        raise ProblemError("", [(f"{key}.file", f"{spec.file} gives {spec.prefix}dt_s: a discrete model; the "
                                 "simulator discretises the continuous model at the drive's rate, give that")])
    scale = {"m": ky, "nm": ky * 1e-9, "track": 1.0}[spec.output_unit]
    with _section(f"{key}.file"):
        if all(k in named for k in "ABCD"):
            A, B, C, D = (np.atleast_2d(named[k]) for k in "ABCD")
        elif "num" in named and "den" in named:
            num, den = np.trim_zeros(np.ravel(named["num"]), "f"), np.ravel(named["den"])
            if num.size > den.size or den[0] == 0:
                raise ValueError(f"{spec.prefix}num / {spec.prefix}den is not proper (polynomials in descending "
                                 "powers of s, den[0] != 0)")
            A, B, C, D = sig.tf2ss(num, den)
        else:
            raise ValueError(f"{spec.file} holds neither {spec.prefix}A..{spec.prefix}D nor {spec.prefix}num and "
                             f"{spec.prefix}den; it has {', '.join(sorted(arrays))}")
        return StatePlant(A, B, scale * np.asarray(C, float), scale * np.asarray(D, float), delay_s,
                          source=Path(spec.file).name)


def _table(spec: VariationSpec) -> VariationTable:
    return VariationTable(tuple(map(tuple, spec.freq_pct)), tuple(map(tuple, spec.damping_pct)),
                          tuple(map(tuple, spec.gain_pct)),
                          None if spec.rows is None else tuple((r[0], r[1], r[2]) for r in spec.rows))


def _spread(spec: RandomSpreadSpec) -> RandomSpread:
    def one(v: float | list[float]) -> float | tuple[float, ...]:
        return tuple(v) if isinstance(v, list) else v
    return RandomSpread(one(spec.freq_pct), one(spec.damping_pct), one(spec.gain_pct))


def _plant_set(problem: Problem, vcm: ModalPlant, pzt: ModalPlant | None) -> tuple[PlantCase, ...]:
    """The cases of the drive's plant set the problem uses (``plant_set.use``; nominal:
    the nominal plant at the loop gains asked)."""
    ps = problem.plant_set
    named = problem.drive.plant_sets.get(ps.use, NamedPlantSet())
    gains = ps.loop_gains if ps.loop_gains is not None else named.loop_gains
    if named.random is not None:
        rnd = named.random
        return tuple(random_population(vcm, pzt, count=rnd.count, seed=rnd.seed, vcm_spread=_spread(rnd.vcm),
                                       pzt_spread=_spread(rnd.pzt), loop_gain_pct=rnd.loop_gain_pct,
                                       distribution=rnd.distribution))
    return tuple(plant_cases(vcm, pzt, vcm_table=_table(named.vcm), pzt_table=_table(named.pzt), loop_gains=gains,
                             pzt_gains=named.pzt_gains, paired=named.pair_actuators))


def _rdob(spec: RdobSpec, nominal: control.StateSpace, sectors: int, dt: float) -> DisturbanceObserver:
    N = spec.period_samples or sectors
    n0 = spec.q0_order(dt)
    q0 = zero_phase_lowpass(n0)
    q = q0
    m = relative_degree(nominal)
    if spec.band_hz is not None:
        bp = zero_phase_bandpass(
            spec.band_order,
            spec.band_hz[0],
            spec.band_hz[1],
            dt,
            max_advance=N - m - n0,
            tol=spec.band_tail_tolerance,
        )
        q = zero_phase_product(q0, bp)
    return DisturbanceObserver.for_nominal(nominal, rdob_q_filter(spec.alpha, N, m, q=q))


def build(problem: Problem, path: str = "<problem>") -> Built:
    """Build plants, baseline controllers, RDOBs, candidates and the plant set.

    Parameters
    ----------
    problem : Problem
        A validated problem.
    path : str
        The problem file, for the error lines.

    Returns
    -------
    Built
        Every object the problem defines; the nominal full-order plants also
        discretised at the PES sample time, and every controller's state space formed
        once, so that a problem a run would fail on fails here.

    Raises
    ------
    ProblemError
        For data on which a design step fails (the LTR conditions, an unstable
        nominal inverse, a Q filter that cannot borrow enough delay, a value that
        overflows a plant or filter), keyed to the problem section that caused it;
        and for ``[disturbances]`` that do not fit the drive (a sequence file missing
        or of the wrong length, an unstable or improper filter, a bad PSD table).
    """
    try:
        return _build(problem)
    except ProblemError as exc:
        raise ProblemError(path, exc.errors) from None


def _build(problem: Problem) -> Built:
    dt = problem.timing.dt
    ratio = problem.timing.input_rate_ratio
    pitch_m = problem.drive.track_pitch_nm * 1e-9
    pv = problem.plant.vcm
    vcm_plant: Plant
    with _section("plant.vcm"):
        if pv.model is not None:
            vcm_plant = _file_plant(pv.model, pv.input_delay(dt), problem.ky_track_per_m, "plant.vcm.model")
        else:
            vcm_plant = ModalPlant(
                pv.rigid_body,
                pv.kv_m_per_s2_per_A * problem.ky_track_per_m,
                _modes(pv.modes),
                pv.mode_numerator,
                pv.input_delay(dt),
                multirate=_multirate(pv.multirate_filter, ratio, dt, "plant.vcm.multirate_filter"),
            )
        vcm_zoh = discretize(vcm_plant, dt)
    pzt_plant: Plant | None = None
    pzt_zoh = None
    if problem.plant.pzt is not None:
        pp = problem.plant.pzt
        with _section("plant.pzt"):
            if pp.model is not None:
                pzt_plant = _file_plant(pp.model, pp.input_delay(dt), problem.ky_track_per_m, "plant.pzt.model")
            else:
                pzt_plant = ModalPlant("static" if pp.static_term else "none", pp.kp_track_per_V,
                                       _modes(pp.modes), pp.mode_numerator, pp.input_delay(dt),
                                       multirate=_multirate(pp.multirate_filter, ratio, dt,
                                                            "plant.pzt.multirate_filter"))
            pzt_zoh = discretize(pzt_plant, dt)

    dv = problem.design.vcm
    with _section("design.vcm"):
        vcm_nominal = nominal_vcm(pv.kv_m_per_s2_per_A, problem.ky_track_per_m, dt, b_convention=dv.nominal_b)
        desired = integrator(dt)
        ltr = lqg_ltr(
            design_plant_model(vcm_nominal, desired), mu=dv.ltr.mu, R=dv.ltr.control_weight, form=dv.ltr.form
        )
        vcm_controller = LoopController(ltr, desired, dv.gain, _notches(dv.notches))
        _finite_controller(vcm_controller, "VCM")

    pzt_nominal = pzt_controller = None
    if problem.design.pzt is not None:
        dm = problem.design.pzt
        with _section("design.pzt"):
            pzt_nominal = nominal_pzt(dm.km_track_per_V, dt)
            lag = lag_compensator(dm.lag_zero_hz, dm.lag_pole_hz, dt, method=dm.lag_discretization)
            ltr_m = lqg_ltr(
                design_plant_model(pzt_nominal, lag), mu=dm.ltr.mu, R=dm.ltr.control_weight, form=dm.ltr.form
            )
            shaping = None
            if dm.invert_resonances:
                if pzt_plant is None:
                    raise ValueError("invert_resonances needs a [plant.pzt] model")
                shaping = resonance_inverse(pzt_plant, dm.km_track_per_V, dt)
            pzt_controller = LoopController(ltr_m, lag, dm.gain, _notches(dm.notches), shaping)
            _finite_controller(pzt_controller, "PZT")

    sectors = problem.timing.sectors
    vcm_dob = None
    if problem.design.vcm_rdob is not None:
        with _section("design.vcm_rdob"):
            vcm_dob = _rdob(problem.design.vcm_rdob, vcm_nominal, sectors, dt)
    pzt_dob = None
    if problem.design.pzt_rdob is not None:
        if pzt_nominal is None:
            raise ProblemError("", [("design.pzt_rdob", "needs a [design.pzt] section")])
        with _section("design.pzt_rdob"):
            pzt_dob = _rdob(problem.design.pzt_rdob, pzt_nominal, sectors, dt)

    candidates = {}
    for c in problem.candidates:
        dual = c.stages == "dual"
        key = f"candidates.{c.name}"
        cv: LoopController | GivenController = vcm_controller
        if c.vcm_controller is not None:
            with _section(f"{key}.vcm_controller"):
                cv = _given(c.vcm_controller, dt, f"{key}.vcm_controller", pitch_m)
        cm: LoopController | GivenController | None = pzt_controller if dual else None
        if dual and c.pzt_controller is not None:
            with _section(f"{key}.pzt_controller"):
                cm = _given(c.pzt_controller, dt, f"{key}.pzt_controller", pitch_m)
        pm_hat = None  # parse_problem saw to [design.pzt] where the candidate needs it
        if dual:
            pm_hat = static_gain(0.0, dt) if c.pm_hat == "none" else pzt_nominal
        with _section(key):
            candidates[c.name] = DualStageDesign(
                dt,
                cv,
                cm,
                pm_hat,
                vcm_dob if c.vcm_rdob else None,
                pzt_dob if (dual and c.pzt_rdob) else None,
                name=c.name,
            )
    use = problem.plant_set.use
    with _section("plant_set" if use == "nominal" else f"drive.plant_sets.{use}"):
        cases = _plant_set(problem, vcm_plant, pzt_plant)
    r = problem.redesign
    if r is not None and "worst_plants" in r.model_fields_set and r.worst_plants > len(cases):
        raise ProblemError("", [("redesign.worst_plants", f"{r.worst_plants} plants asked for, the plant set has "
                                 f"{len(cases)}")])
    disturbances = problem_disturbances(problem)
    errors = []
    for i, fig in enumerate(problem.published):
        if fig.case is not None and fig.case > len(cases):
            errors.append((f"published[{i}].case", f"case {fig.case} of a plant set of {len(cases)} cases"))
        if fig.metric in SUBSTEP_KEYS and not isinstance(disturbances, SampledDataModel):
            errors.append((f"published[{i}].metric", f"{fig.metric} is a figure of the sampled-data protocol "
                           "([disturbances.subsampled]); this problem is judged at the PES rate"))
    if errors:
        raise ProblemError("", errors)
    return Built(
        problem, dt, vcm_plant, pzt_plant, vcm_zoh, pzt_zoh, vcm_nominal, pzt_nominal, vcm_controller,
        pzt_controller, vcm_dob, pzt_dob, candidates, cases, disturbances,
    )
