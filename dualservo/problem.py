"""The problem-file schema: one TOML file per design problem, every number with its unit.

Validated when loaded with pydantic (``extra="forbid"``, strict types, no NaN/inf):
an unknown key, a wrong type or an out-of-range value is a :class:`ProblemError`
carrying one ``(key, reason)`` per error, printed by the CLI as
``error: FILE: KEY: reason``. ``docs/problems.md`` is generated from this module.
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from dualservo.design.filters import lowpass_order_for_cutoff
from dualservo.disturbance_spec import ALTERNATIVES as _DISTURBANCE_ALTERNATIVES
from dualservo.disturbance_spec import DisturbancesSpec, resolve_paths

__all__ = [
    "ProblemError",
    "Problem",
    "load_problem",
    "parse_problem",
    "read_problem_data",
    "as_written_problem",
]


# Sizes of the derived quantities a run builds, beyond which a value is not a design
# but a typing slip (1e308 where 1e-5 was meant): refused as bad input, since they
# would otherwise overflow, or exhaust memory, far inside a run.
MAX_INPUT_DELAY_SAMPLES = 100
"""Longest input delay [samples of T]: each sample of delay is one more plant state."""
MAX_SECTORS = 2000
"""Most servo sectors a revolution, and the longest RDOB period [samples]: the period
``z^-N`` is ``N`` states of every closed loop."""
MAX_SIMULATED_SAMPLES = 10_000_000
"""Longest time simulation [samples]: each disturbance source is one float64 array of it."""


class ProblemError(ValueError):
    """Bad input in a problem file; ``errors`` holds ``(dotted key, reason)`` pairs."""

    def __init__(self, path: str, errors: list[tuple[str, str]]):
        self.path = path
        self.errors = errors
        super().__init__("; ".join(f"{k}: {r}" for k, r in errors))

    def lines(self) -> list[str]:
        return [f"error: {self.path}: {_one_line(k)}: {_one_line(r)}" for k, r in self.errors]


def _one_line(text: str) -> str:
    """Control characters escaped (a key may hold a newline), so one error stays one line."""
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode() for c in text)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


PositiveFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]


class ModeSpec(_Strict):
    """One resonance of a modal plant (Table 1)."""

    freq_hz: PositiveFloat = Field(description="natural frequency [Hz]")
    damping: NonNegFloat = Field(description="damping ratio [-]")
    gain: float = Field(description="modal gain [-], meaning set by the plant's mode_numerator")


class Assumption(_Strict):
    """A reconstruction: what the report prints (if anything), what is used, and why."""

    key: str = Field(description="dotted key of the problem value this assumption sets")
    printed: str = Field(default="not given", description="the report's value or wording")
    used: str = Field(description="the value used here")
    reason: str = Field(description="why; the equation, table or source it comes from")


class TimingSpec(_Strict):
    """Spindle speed, servo sectors and the PES sample time."""

    rpm: PositiveFloat = Field(7200.0, description="spindle speed [rev/min]")
    sectors: Annotated[int, Field(ge=1, le=MAX_SECTORS)] = Field(220, description="servo sectors per revolution [-]")
    input_rate_ratio: Annotated[int, Field(ge=1, le=64)] = Field(
        1, description="control-input rate over the PES rate, T_s/T_u [-]: the controller's output held over T_s, "
        "the multirate filters at T_u, the plants lifted to T_s (design.multirate)"
    )
    sample_time_s: PositiveFloat | None = Field(
        None, description="PES sample time [s]; default 60/(rpm*sectors)"
    )

    @property
    def dt(self) -> float:
        return self.sample_time_s if self.sample_time_s is not None else 60.0 / (self.rpm * self.sectors)

    @model_validator(mode="after")
    def _finite_rate(self) -> TimingSpec:
        # The sector rate rpm*sectors/60 is used beside 1/T (the seed checks compare
        # them), so it must be finite too when sample_time_s is given.
        sample_rate, sector_rate = _reciprocal(self.dt), self.rpm * self.sectors / 60.0
        for name, rate in (("the sample rate 1/T", sample_rate), ("the sector rate rpm*sectors/60", sector_rate)):
            if not (math.isfinite(rate) and rate > 0):
                raise ValueError(
                    f"{name} is not a finite positive rate (rpm = {self.rpm}, sectors = {self.sectors}, "
                    f"sample_time_s = {self.sample_time_s}); give a realistic spindle speed and sample time"
                )
        return self


def _reciprocal(x: float) -> float:
    try:
        return 1.0 / x
    except (OverflowError, ZeroDivisionError):
        return math.inf


class _DelayedInput(_Strict):
    """An actuator's input delay, in seconds or in samples of the PES sample time."""

    input_delay_s: NonNegFloat | None = Field(
        None, description=f"input delay (computation and hold) [s], at most {MAX_INPUT_DELAY_SAMPLES} samples of T; "
        "or give input_delay_samples (neither: no delay)"
    )
    input_delay_samples: Annotated[int, Field(ge=0, le=MAX_INPUT_DELAY_SAMPLES)] | None = Field(
        None, description="input delay in whole samples of the PES sample time T [samples]; or give input_delay_s"
    )

    @model_validator(mode="after")
    def _one_delay(self) -> _DelayedInput:
        if self.input_delay_s is not None and self.input_delay_samples is not None:
            raise ValueError("give the input delay once: input_delay_s or input_delay_samples, not both")
        return self

    def input_delay(self, dt: float) -> float:
        """The input delay [s] at the PES sample time ``dt`` [s]."""
        if self.input_delay_samples is not None:
            return self.input_delay_samples * dt
        return self.input_delay_s or 0.0


class PlantFileSpec(_Strict):
    """An actuator's full-order model read from a file instead of its modes: a continuous
    state space (arrays A, B, C, D) or transfer function (num, den in descending powers of
    s; prefer the state space above a few modes), from the actuator's input [A or V] to
    the head position in ``output_unit``. Its plant-set cases differ by loop gain only."""

    file: str = Field(description="a .json, .npz or .mat file, relative to the TOML that names it")
    prefix: str = Field("", description="the arrays' names in `file` start with this (say `Pv_` for Pv_A, ...)")
    output_unit: Literal["m", "nm", "track"] = Field("m", description="the unit of the model's output")


class MultirateFilterSpec(_Strict):
    """The multirate filter ``F_m`` of an actuator: a discrete state space at the input
    rate ``T_s / timing.input_rate_ratio``, between the held controller output and the
    plant's hold (``docs/ieej2022.md``, "Loop timing"; ``design.multirate``)."""

    file: str = Field(description="a .json, .npz or .mat file holding A, B, C, D (after `prefix`), relative to the "
                      "TOML that names it")
    prefix: str = Field("", description="the arrays' names in `file` start with this (say `Fmv_` for Fmv_A, ...)")
    dt_s: PositiveFloat | None = Field(
        None, description="its sample time [s], T_s / input_rate_ratio (also read from `file` as prefix + dt_s)"
    )


class VcmPlantSpec(_DelayedInput):
    """Full-order VCM model: eq. (1), ``K_V/s^2 + sum of modes`` with ``K_V = k_v k_y``, or
    the NSS benchmark's form without the double integrator (its first mode is the
    low-frequency "rigid-body" mode), any number of modes."""

    rigid_body: Literal["double_integrator", "none"] = Field(
        "double_integrator",
        description="the rigid body as K_V/s^2 (eq. (1)), or none (give it as a low-frequency mode)",
    )
    kv_m_per_s2_per_A: PositiveFloat = Field(951.2, description="acceleration constant k_v = K_f/m [m/(s^2 A)]")
    ky_track_per_m: PositiveFloat | None = Field(
        None, description="position measurement gain k_y [track/m]; default 1/track pitch of [drive]"
    )
    mode_numerator: Literal["g_wn2", "k_g", "k_g_wn2", "k_g_unit_dc"] = Field(
        "g_wn2", description="mode numerator: g*wn^2 (eq. (1) as printed), K_V*g (NSS benchmark), K_V*g*wn^2, "
        "K_V*g/|sum g_j/wn_j^2| (the modes' sum of DC gain K_V for any frequency variation)"
    )
    modes: list[ModeSpec] = Field(default_factory=list, description="resonances (Table 1)")
    model: PlantFileSpec | None = Field(
        None, description="the full-order model from a file, in place of rigid_body, mode_numerator and modes "
        "(kv_m_per_s2_per_A still sets the nominal design model)"
    )
    multirate_filter: MultirateFilterSpec | None = Field(
        None, description="the multirate filter at the input rate (timing.input_rate_ratio > 1); absent: the held "
        "controller output goes to the hold unfiltered"
    )


class PztPlantSpec(_DelayedInput):
    """Full-order PZT model, eq. (2): ``K_p + sum of modes``, the static term optional."""

    kp_track_per_V: PositiveFloat = Field(
        description="gain K_p [track/V]: the static term, and the K of the k_g mode numerators"
    )
    static_term: bool = Field(True, description="the feedthrough K_p of eq. (2); false: the modes alone")
    mode_numerator: Literal["g_wn2", "k_g", "k_g_wn2", "k_g_unit_dc"] = Field(
        "g_wn2", description="mode numerator: g*wn^2 (eq. (2) as printed), K_p*g, K_p*g*wn^2, K_p*g/|sum g_j/wn_j^2| "
        "(the modes' sum of DC gain K_p for any frequency variation: the IEEJ 2022 benchmark's PZT)"
    )
    modes: list[ModeSpec] = Field(default_factory=list, description="resonances (Table 1)")
    model: PlantFileSpec | None = Field(
        None, description="the full-order model from a file, in place of static_term, mode_numerator and modes"
    )
    multirate_filter: MultirateFilterSpec | None = Field(
        None, description="the multirate filter at the input rate (timing.input_rate_ratio > 1); absent: the held "
        "controller output goes to the hold unfiltered"
    )


class PlantSpec(_Strict):
    """The full-order plant the controllers are judged on: VCM and, for dual stage, PZT."""

    vcm: VcmPlantSpec = Field(default_factory=VcmPlantSpec)
    pzt: PztPlantSpec | None = None


class VariationSpec(_Strict):
    """Percent changes of one actuator's modes (the benchmark's variation tables): sets of
    one value a mode, and the rows that combine them (``design.plantsets.VariationTable``)."""

    freq_pct: list[list[float]] = Field(default_factory=list, description="sets of frequency changes, one a mode [%]")
    damping_pct: list[list[float]] = Field(default_factory=list, description="sets of damping changes, one a mode [%]")
    gain_pct: list[list[float]] = Field(default_factory=list, description="sets of modal-gain changes, one a mode [%]")
    rows: list[Annotated[list[Annotated[int, Field(ge=1)]], Field(min_length=3, max_length=3)]] | None = Field(
        None, description="1-based (frequency, damping, gain) set of each variant [-]; default every combination, "
        "frequency outermost"
    )


class RandomSpreadSpec(_Strict):
    """The spread of an actuator's random variation: standard deviation (normal) or
    half-width (uniform) of each percent change, one value for all modes or one a mode."""

    freq_pct: NonNegFloat | list[NonNegFloat] = Field(0.0, description="frequency spread [%]")
    damping_pct: NonNegFloat | list[NonNegFloat] = Field(0.0, description="damping spread [%]")
    gain_pct: NonNegFloat | list[NonNegFloat] = Field(0.0, description="modal-gain spread [%]")


class RandomSetSpec(_Strict):
    """A random population: the nominal plant and ``count - 1`` draws (``design.plantsets.random_population``)."""

    count: Annotated[int, Field(ge=1, le=100_000)] = Field(description="cases, the nominal first [-]")
    seed: Annotated[int, Field(ge=0)] = Field(description="seed of numpy.random.default_rng [-]")
    distribution: Literal["normal", "uniform"] = Field("normal", description="distribution of every percent change")
    vcm: RandomSpreadSpec = Field(default_factory=RandomSpreadSpec)
    pzt: RandomSpreadSpec = Field(default_factory=RandomSpreadSpec)
    loop_gain_pct: NonNegFloat = Field(0.0, description="spread of a common loop gain [%]")


class NamedPlantSet(_Strict):
    """A plant set of a drive: variation tables per actuator and gains, or a random population."""

    description: str = Field("", description="free text, with the source of the numbers")
    vcm: VariationSpec = Field(default_factory=VariationSpec)
    pzt: VariationSpec = Field(default_factory=VariationSpec)
    loop_gains: Annotated[list[PositiveFloat], Field(min_length=1)] = Field(
        [1.0], description="loop-gain multipliers on both actuators, the first 1 [-]"
    )
    pzt_gains: Annotated[list[PositiveFloat], Field(min_length=1)] = Field(
        [1.0], description="gain multipliers on the PZT alone, the first 1 [-]"
    )
    random: RandomSetSpec | None = Field(None, description="a random population instead of the tables")
    pair_actuators: bool = Field(
        False, description="the VCM's variant i with the PZT's variant i only (one cause moving both, as a "
        "temperature), instead of every pair"
    )


class DriveSpec(_Strict):
    """The drive a problem is about (problems/drives/*.toml): its name, track pitch and plant sets."""

    name: Annotated[str, Field(pattern=r"^[a-z0-9_]+$")] = Field("unnamed", description="drive name, [a-z0-9_]+")
    description: str = Field("", description="free text, with the sources of the numbers")
    track_pitch_nm: PositiveFloat = Field(254.0, description="track pitch [nm]; %TP and k_y derive from it")
    plant_sets: dict[str, NamedPlantSet] = Field(
        default_factory=dict, description="named plant sets the problems choose from with plant_set.use"
    )


class PlantSetSpec(_Strict):
    """Which plants every candidate is judged on: one of the drive's plant sets, or nominal."""

    use: str = Field("nominal", description="a name under [drive.plant_sets], or 'nominal' (the nominal plant)")
    loop_gains: Annotated[list[PositiveFloat], Field(min_length=1)] | None = Field(
        None, description="loop-gain multipliers [-] in place of the set's"
    )


class NotchParams(_Strict):
    """Second-order section, unit static gain, Tustin prewarped at ``freq_hz``:
    ``(s^2 + 2 zeta_zero w_z s + w_z^2)/(s^2 + 2 zeta_pole w_p s + w_p^2)`` scaled by ``w_p^2/w_z^2``."""

    freq_hz: PositiveFloat = Field(description="zero (centre) frequency w_z/2pi [Hz], below Nyquist")
    zeta_zero: NonNegFloat = Field(description="zero damping [-]")
    zeta_pole: PositiveFloat = Field(description="pole damping [-]")
    pole_freq_hz: PositiveFloat | None = Field(
        None, description="pole frequency w_p/2pi [Hz]; default freq_hz (a notch)"
    )


class LtrSpec(_Strict):
    """Discrete LQG/LTR parameters, eq. (13)-(19)."""

    mu: PositiveFloat = Field(description="measurement-noise variance mu, eq. (13) [track^2]")
    control_weight: PositiveFloat = Field(description="cheap-control weight R, eq. (17) [-]")
    form: Literal["filter", "predictor", "eq25"] = Field(
        "filter", description="controller (21); the predictor control (26); or (25) as printed (equals (21))"
    )


class VcmDesignSpec(_Strict):
    """VCM controller: integrator (11), LQG/LTR, notches, gain k (section 3.3)."""

    nominal_b: Literal["as_printed", "zoh"] = Field(
        "as_printed", description="B of eq. (4): [T^2, T] k_y k_v as printed, or the exact ZOH [T^2/2, T]"
    )
    ltr: LtrSpec = Field(default_factory=lambda: LtrSpec(mu=1e8, control_weight=1e-13))
    gain: PositiveFloat = Field(5000.0, description="bandwidth-extension gain k [-]")
    notches: list[NotchParams] = Field(default_factory=list, description="notch filters in series [-]")


class PztDesignSpec(_Strict):
    """PZT controller: lag compensator, LQG/LTR, notches, gain k (section 3.3)."""

    km_track_per_V: PositiveFloat = Field(description="nominal PZT gain K_m of eq. (5) [track/V]")
    lag_zero_hz: PositiveFloat = Field(description="lag compensator zero [Hz]")
    lag_pole_hz: PositiveFloat = Field(description="lag compensator pole [Hz], below the zero")
    lag_discretization: Literal["zoh", "tustin"] = Field("zoh", description="c2d method of the lag")
    ltr: LtrSpec = Field(default_factory=lambda: LtrSpec(mu=5e-5, control_weight=2e-4))
    gain: PositiveFloat = Field(20.0, description="gain k [-]")
    notches: list[NotchParams] = Field(default_factory=list, description="notch filters in series [-]")
    invert_resonances: bool = Field(
        False, description="add K_m / G_zoh(z): notches that invert the PZT model's resonances at the samples"
    )

    @model_validator(mode="after")
    def _lag(self) -> PztDesignSpec:
        if not self.lag_pole_hz < self.lag_zero_hz:
            raise ValueError("lag_pole_hz must be below lag_zero_hz for a lag compensator")
        return self


class RdobSpec(_Strict):
    """Enhanced RDOB, eq. (36)-(38)."""

    alpha: Annotated[float, Field(ge=0, lt=1)] = Field(description="tuning parameter alpha in [0, 1) [-]")
    period_samples: Annotated[int, Field(ge=1, le=MAX_SECTORS)] | None = Field(
        None, description="disturbance period N [samples]; default the servo sectors"
    )
    n0: Annotated[int, Field(ge=0, le=MAX_SECTORS)] | None = Field(
        None, description="order of the zero-phase low-pass q0, eq. (37) [-]; its n0 forward steps come out of the "
        "period; or give cutoff_hz"
    )
    cutoff_hz: PositiveFloat | None = Field(
        None, description="-3 dB frequency of q0 [Hz], below Nyquist: n0 the nearest order that gives it; or give n0"
    )
    band_hz: Annotated[list[PositiveFloat], Field(min_length=2, max_length=2)] | None = Field(
        None, description="zero-phase Butterworth band-pass edges, eq. (38) [Hz]"
    )
    band_order: Annotated[int, Field(ge=1, le=8)] = Field(2, description="band-pass prototype order [-]")
    band_tail_tolerance: PositiveFloat = Field(
        1e-9, description="l1 tail of the truncated anti-causal band-pass part [-]"
    )

    @model_validator(mode="after")
    def _band(self) -> RdobSpec:
        if self.band_hz is not None and not self.band_hz[0] < self.band_hz[1]:
            raise ValueError("band_hz: the low edge must be below the high edge")
        if (self.n0 is None) == (self.cutoff_hz is None):
            raise ValueError("give q0 once: n0 (its order) or cutoff_hz (its -3 dB frequency)")
        return self

    def q0_order(self, dt: float) -> int:
        """``n0`` of eq. (37): as given, or the nearest order whose ``|q0| = cos(pi f T)^(2 n0)``
        is ``1/sqrt(2)`` at ``cutoff_hz`` (at least 1)."""
        if self.n0 is not None:
            return self.n0
        assert self.cutoff_hz is not None  # the validator asks for one of the two
        return lowpass_order_for_cutoff(self.cutoff_hz, dt)


class DesignSpec(_Strict):
    """The controllers: VCM, PZT (dual stage) and the RDOBs of either loop."""

    vcm: VcmDesignSpec = Field(default_factory=VcmDesignSpec)
    pzt: PztDesignSpec | None = None
    vcm_rdob: RdobSpec | None = None
    pzt_rdob: RdobSpec | None = None


class ValidationSpec(_Strict):
    """Time-domain judgement by the benchmark's protocol (``hdd_benchmark.md``)."""

    revolutions: Annotated[int, Field(ge=1)] = Field(1000, description="simulated revolutions [-]")
    seed: Annotated[int, Field(ge=0)] = Field(
        1, description="seed of the disturbance realisation (numpy SeedSequence) [-]"
    )
    extra_seeds: Annotated[list[Annotated[int, Field(ge=0)]], Field(max_length=64)] = Field(
        default_factory=list,
        description="further seeds [-]: every candidate is simulated on each too (result.json seed_sweep); the "
        "headline metrics stay those of `seed`",
    )
    sources: list[Literal["sensor_noise", "force", "flutter", "rro", "windage"]] = Field(
        ["sensor_noise", "force", "flutter", "rro", "windage"],
        description="disturbance sources of [disturbances] switched on",
    )
    flutter_scale: NonNegFloat = Field(1.0, description="multiplier on the flutter amplitudes of [disturbances] [-]")
    rro_scale: NonNegFloat = Field(1.0, description="multiplier on the RRO sinusoids and sequence [-]")
    stroke_limit_track: PositiveFloat | None = Field(
        None, description="PZT stroke limit [track]; or give stroke_limit_nm (neither: 50 nm)"
    )
    stroke_limit_nm: PositiveFloat | None = Field(
        None, description="PZT stroke limit [nm], in tracks of the drive's pitch; or give stroke_limit_track"
    )
    report_claims: bool = Field(
        False, description="check the seed report's section-5 claims (its own configurations only)"
    )
    saturate: bool = Field(True, description="saturate the PZT drive at the stroke limit (a PES-rate run; the "
                           "sampled-data protocol of [disturbances.subsampled] saturates nothing)")
    spectrum_max_hz: PositiveFloat = Field(2000.0, description="upper end of the PES spectra in the report [Hz]")


class RedesignTargets(_Strict):
    """Figures against the baseline that the report says were met or not (not constraints)."""

    worst_pes_3sigma_ratio: PositiveFloat = Field(description="worst-case PES3σ over the baseline's [-]")
    rpe_pp_ratio: PositiveFloat = Field(description="nominal RPEpp over the baseline's [-]")


class RedesignSpec(_Strict):
    """Convex frequency-sampled redesign of the RDOB numerators, and its CasADi refinement.

    The structure of eq. (36) is kept, ``Q = (1 - a^N) h z^-(N-m) / (1 - a^N q z^-N)``,
    with ``q`` the baseline's pole shaping and the numerator ``h`` the decision: a
    zero-phase FIR with ``2 K + 1`` taps (convex), then a zero-phase IIR
    ``G(z) G(z^-1)`` with ``G`` of order ``refine_order`` (refined). On the PZT loop
    ``h`` is the band shaping that replaces the fixed Butterworth band-pass (38).
    """

    loops: Annotated[list[Literal["vcm", "pzt"]], Field(min_length=1, max_length=2)] = Field(
        description="which RDOB numerators to redesign, in the order they are solved"
    )
    objective: Literal["pes_variance", "pes_variance_worst", "harmonic_attenuation"] = Field(
        "pes_variance",
        description="expected PES variance [track^2] (NRRO spectra + RRO harmonics) on the nominal plant, or its "
        "mean over the nominal and the worst_plants plants (exact (30) on each), or the largest |S| at the "
        "harmonics [-]",
    )
    worst_plants: Annotated[int, Field(ge=1)] = Field(
        6, description="how many plants of the set (at most its size), those worst for the baseline, the robust "
        "objective pes_variance_worst averages and the convex problem's peak_sensitivity_db also covers [-]"
    )
    targets: RedesignTargets | None = Field(
        None, description="figures against the baseline reported as met or not; none by default"
    )
    vcm_half_taps: Annotated[int, Field(ge=1, le=200)] = Field(
        24, description="K of the VCM-loop FIR numerator: 2K+1 taps, K forward steps borrowed [samples]"
    )
    pzt_half_taps: Annotated[int, Field(ge=1, le=200)] = Field(
        60, description="K of the PZT-loop FIR numerator [samples]"
    )
    grid_log_points: Annotated[int, Field(ge=100, le=20000)] = Field(
        1200, description="log-spaced grid points from 1 Hz to Nyquist [-]"
    )
    grid_points_per_harmonic: Annotated[int, Field(ge=1, le=64)] = Field(
        9, description="grid points around every RRO harmonic k/(N T) [-]"
    )
    grid_halfwidth_hz: PositiveFloat = Field(6.0, description="half-width of the dense grid around a harmonic [Hz]")
    mismatch_gamma: Annotated[float, Field(gt=0, lt=1)] = Field(
        0.5, description="default bound on the model-mismatch term of eq. (30) on every plant [-] "
        "(a mismatch_bound constraint overrides it)"
    )
    vcm_mismatch_gamma: Annotated[float, Field(gt=0, lt=1)] | None = Field(
        None, description="a tighter design bound on the VCM loop's mismatch term of eq. (30) [-] (default: as the "
        "mismatch_bound constraint)"
    )
    low_band_hz: PositiveFloat = Field(720.0, description="upper edge of the band the PZT is kept out of [Hz]")
    solver: Literal["CLARABEL", "SCS"] = Field("CLARABEL", description="conic solver of the convex problems")
    sweeps: Annotated[int, Field(ge=1, le=5)] = Field(
        1, description="block-coordinate passes over the loops (joint redesign) [-]"
    )
    refine: bool = Field(False, description="CasADi/IPOPT refinement to a low-order IIR with the exact sensitivity")
    solve_approximation: bool = Field(
        True, description="also solve each loop under approximation (31), for the report's comparison with the exact "
        "(30) optimum (one more convex solve a loop)"
    )
    refine_loops: Annotated[list[Literal["vcm", "pzt"]], Field(min_length=1, max_length=2)] | None = Field(
        None, description="which of the redesigned loops the refinement refines (default: all of loops); the others "
        "keep their convex FIR numerators"
    )
    refine_order: Annotated[int, Field(ge=1, le=8)] = Field(
        4, description="order of G in the refined h = G(z) G(1/z), at most 8 [-]"
    )
    refine_max_iter: Annotated[int, Field(ge=1, le=5000)] = Field(300, description="IPOPT iteration limit [-]")
    refine_pole_radius: Annotated[float, Field(gt=0, lt=1)] = Field(
        0.9, description="largest pole radius of G, so its anti-causal copy fits the borrowed delay [-]"
    )


class ControlWeightSpec(_Strict):
    """A frequency-weighted control cost of the MIMO LQG's regulator, ``rho |W(z) u|^2``
    (``design.feedback.ControlWeight``)."""

    actuator: Literal["vcm", "pzt"] = Field(description="the input it weights")
    shape: Literal["high_pass", "low_pass", "band_pass"] = Field(
        description="first-order high- or low-pass (unit gain at Nyquist / DC), or second-order band-pass (unit "
        "gain at its centre)"
    )
    freq_hz: PositiveFloat = Field(description="corner or centre frequency [Hz]")
    rho: NonNegFloat = Field(description="weight [track^2/A^2 for the VCM, track^2/V^2 for the PZT] (0: off)")
    damping: PositiveFloat = Field(0.05, description="damping ratio of a band-pass weight [-]")


class FeedbackSpec(_Strict):
    """The feedback controllers as decision variables (kind ``feedback``): one MIMO
    discrete LQG of both actuators on the nominal full-order plant and the benchmark's
    disturbance model (``design.feedback``), realised in the decoupled structure with the
    problem's RDOBs on top; its weights optimised over the plant set for the least
    predicted PES variance with the margins at every crossing of every loop, the stroke
    and the stability of every case as constraints (``design.feedback_tuning``, COBYLA)."""

    rho_vcm: PositiveFloat = Field(description="control weight on u_v^2 [track^2/A^2] (the start)")
    rho_pzt: PositiveFloat = Field(description="control weight on u_m^2 [track^2/V^2] (the start)")
    noise_inflation: PositiveFloat = Field(
        1.0, description="sensor-noise sigma the Kalman filter assumes over the true one [-] (the start)"
    )
    vcm_input_noise_A: NonNegFloat = Field(0.0, description="fictitious white noise at the VCM input [A] (sigma)")
    pzt_input_noise_V: NonNegFloat = Field(0.0, description="fictitious white noise at the PZT input [V] (sigma)")
    shaping: list[ControlWeightSpec] = Field(default_factory=list, description="frequency-weighted control costs")
    model_harmonics: Annotated[int, Field(ge=0, le=40)] = Field(
        0, description="RRO harmonics the Kalman filter models: those the start design (RDOBs on) leaves the most "
        "of on the nominal plant [-]"
    )
    harmonic_bandwidth_hz: PositiveFloat = Field(1.0, description="half-power bandwidth of each modelled harmonic [Hz]")
    optimise: list[str] = Field(
        default_factory=list, description="the weights optimised, in log10: rho_vcm, rho_pzt, noise_inflation, "
        "vcm_input_noise_A, pzt_input_noise_V, shaping[i] (none: the start is the design)"
    )
    lower: list[float] = Field(default_factory=list, description="log10 lower bound of each optimised weight [-]")
    upper: list[float] = Field(default_factory=list, description="log10 upper bound of each optimised weight [-]")
    objective: Literal["nominal", "nominal_and_worst"] = Field(
        "nominal_and_worst", description="predicted PES variance on the nominal plant, or the mean of the nominal's "
        "and the worst case's"
    )
    max_evaluations: Annotated[int, Field(ge=1, le=500)] = Field(
        40, description="points the optimiser may evaluate [-]"
    )
    step: PositiveFloat = Field(0.3, description="the optimiser's first step in log10 units [-]")
    gain_margin_db: PositiveFloat = Field(4.0, description="|GM| asked at every phase crossing of every loop [dB]")
    phase_margin_deg: PositiveFloat = Field(30.0, description="|PM| asked at every gain crossing of every loop [deg]")
    firmware_order: Annotated[int, Field(ge=1)] | None = Field(
        None, description="order of the source = 'feedback_reduced' candidate: the LQG of each point reduced to it "
        "(closed-loop weighted balanced truncation) and its weights optimised again at that order [-]"
    )
    reduced_max_evaluations: Annotated[int, Field(ge=1, le=500)] = Field(
        15, description="points the optimiser may evaluate at firmware_order, from the full order's optimum [-]"
    )
    reduction_orders: list[Annotated[int, Field(ge=1)]] = Field(
        default_factory=list, description="orders to which the full-order optimum is reduced and reported (NRPE "
        "cost, stability, margins) [-]"
    )
    grid_points: Annotated[int, Field(ge=500, le=50000)] = Field(
        8000, description="uniform points to Nyquist of the variance grid of the prediction [-]"
    )
    grid_points_per_harmonic: Annotated[int, Field(ge=1, le=100)] = Field(
        20, description="grid points within 8 Hz of every harmonic [-]"
    )


class PublishedFigure(_Strict):
    """A published figure to set beside one of ours: its source, what it measured, and
    which of our candidates and metric it compares with."""

    source: str = Field(description="the publication (authors, venue, year, table or figure)")
    configuration: str = Field(description="the published controller, in the publication's words")
    metric: Literal["nrpe_3sigma_pct", "rpe_pp_pct", "tpe_pp_pct", "pes_3sigma_pct", "head_position_3sigma_pct",
                    "pzt_stroke_peak_nm"] = Field(
        description="the metric, as result.json names it [%TP, or nm for _nm]; head_position_3sigma_pct and "
        "pzt_stroke_peak_nm are the sampled-data protocol's ([disturbances.subsampled])"
    )
    value: float = Field(description="the published value [the metric's unit]")
    candidate: Annotated[str, Field(pattern=r"^[a-z0-9_]+$")] = Field(description="our candidate it compares with")
    where: Literal["nominal", "worst_case"] = Field(
        "nominal", description="our figure on the nominal plant or the worst case (unless `case` is given)"
    )
    case: Annotated[int, Field(ge=1)] | None = Field(
        None, description="compare with our figure on this case of the plant set, 1-based in its order [-]"
    )
    differences: str = Field("", description="how the set-ups differ (controller rate, disturbances, protocol)")


class ConstraintSpec(_Strict):
    """A constraint every candidate must satisfy (CONTRACT names)."""

    name: Literal[
        "robust_stability", "pzt_stroke_peak_pct", "pzt_stroke_3sigma_pct", "peak_sensitivity_db",
        "waterbed_amplification_db", "pzt_low_band_share", "mismatch_bound",
    ] = Field(description="constraint name (CONTRACT: result.json)")
    limit: float = Field(description="upper limit, in the unit of the name [dB, %TP or -]")


class ControllerSpec(_Strict):
    """A feedback controller the user brings, in place of the LQG/LTR recipe of
    ``[design]``: second-order sections, a transfer function or a state space, inline or
    read from a file. Polynomials in powers of z^-1, a section row ``[b0, b1, b2, a0, a1,
    a2]`` (MATLAB's ``tf2sos``); discrete at the PES sample time."""

    file: str | None = Field(
        None, description="a .json, .npz or .mat file holding the arrays (named as the keys below, after `prefix`; "
        "`g` is read as `gain`), relative to the TOML that names it; or give them inline"
    )
    prefix: str = Field("", description="the arrays' names in `file` start with this (say `Cv_` for Cv_A, Cv_B, ...)")
    sos: list[list[float]] | None = Field(None, description="second-order sections, rows of six [-]")
    gain: float | None = Field(None, description="the gain in front of `sos` (MATLAB's g) [-]; 1 when absent")
    num: list[float] | None = Field(None, description="transfer-function numerator b0, b1, ... [-]")
    den: list[float] | None = Field(None, description="transfer-function denominator a0, a1, ... [-]")
    A: list[list[float]] | None = Field(None, description="state matrix [-]")
    B: list[list[float]] | None = Field(None, description="input matrix, n x 1 [-]")
    C: list[list[float]] | None = Field(None, description="output matrix, 1 x n [-]")
    D: list[list[float]] | None = Field(None, description="feedthrough, 1 x 1 [-]")
    dt_s: PositiveFloat | None = Field(None, description="its sample time [s]: the drive's PES sample time")
    acts_on: Literal["e", "pes"] = Field(
        "e", description="its input: e = -PES (the framework's sign), or the PES itself (its output is negated)"
    )
    input_unit: Literal["track", "m"] = Field(
        "track", description="the unit of its input: track, or m (converted with the drive's track pitch)"
    )

    @model_validator(mode="after")
    def _one_source(self) -> ControllerSpec:
        inline = [k for k in ("sos", "num", "den", "A", "B", "C", "D") if getattr(self, k) is not None]
        if self.file is not None and inline:
            raise ValueError(f"give the coefficients in `file` or inline, not both (inline: {', '.join(inline)})")
        if self.file is None and not inline:
            raise ValueError("give `file`, or sos, num and den, or A, B, C, D")
        return self


class CandidateSpec(_Strict):
    """A controller configuration to judge: stages, which RDOBs are on, and the
    feedback controllers (the ``[design]`` recipe's, or the user's own)."""

    name: Annotated[str, Field(pattern=r"^[a-z0-9_]+$")] = Field(description="unique name, [a-z0-9_]+")
    role: Literal["baseline", "candidate"] = Field(
        "candidate", description="the baseline: the design every candidate is compared with"
    )
    stages: Literal["single", "dual"] = Field("dual", description="VCM only, or VCM + PZT")
    vcm_rdob: bool = Field(False, description="RDOB on the VCM loop (Figs. 12-13)")
    pzt_rdob: bool = Field(False, description="RDOB on the PZT loop (Fig. 14)")
    source: Literal["design", "convex", "refined", "feedback", "feedback_reduced"] = Field(
        "design", description="where its filters come from: the design sections, the convex or refined RDOB "
        "redesign (kind redesign), the optimised MIMO LQG at full order or reduced to feedback.firmware_order "
        "(kind feedback)"
    )
    vcm_controller: ControllerSpec | None = Field(
        None, description="the VCM controller C_v, given; absent: [design.vcm]'s LQG/LTR recipe"
    )
    pzt_controller: ControllerSpec | None = Field(
        None, description="the PZT controller C_m, given; absent: [design.pzt]'s LQG/LTR recipe"
    )
    pm_hat: Literal["nominal", "none"] = Field(
        "nominal", description="what the VCM controller sees of the PZT (Fig. 3): e + P_m_hat u_m with the nominal "
        "PZT model of [design.pzt] (the decoupled structure), or e alone (none: the parallel structure, two "
        "controllers on one error)"
    )


class Problem(_Strict):
    """A design problem."""

    schema_version: Literal[1] = Field(1, alias="schema", description="problem-file schema version")
    title: str = Field(description="one line")
    kind: Literal["seed_reproduction", "validation", "redesign", "feedback"] = Field(
        description="what the problem does"
    )
    description: str = Field("", description="free text")
    drive: DriveSpec = Field(default_factory=DriveSpec)
    timing: TimingSpec = Field(default_factory=TimingSpec)
    plant: PlantSpec = Field(default_factory=PlantSpec)
    plant_set: PlantSetSpec = Field(default_factory=PlantSetSpec)
    design: DesignSpec = Field(default_factory=DesignSpec)
    candidates: Annotated[list[CandidateSpec], Field(min_length=1)] = Field(
        description="at least one, exactly one baseline"
    )
    disturbances: DisturbancesSpec | None = Field(
        None, description="the drive's disturbances; absent: the NSS benchmark's, problems/drives/nss_disturbances.toml"
    )
    validation: ValidationSpec | None = Field(None, description="time-domain validation (kind validation, redesign)")
    redesign: RedesignSpec | None = Field(None, description="the convex redesign (kind redesign)")
    feedback: FeedbackSpec | None = Field(None, description="the MIMO LQG feedback design (kind feedback)")
    constraints: list[ConstraintSpec] = Field(default_factory=list, description="checked on every candidate")
    as_written: dict[str, bool | int | float | str | list] = Field(
        default_factory=dict,
        description="seed_reproduction: dotted keys and the report's literal values, for the as-written comparison",
    )
    assumptions: list[Assumption] = Field(default_factory=list, description="every reconstruction, with its reason")
    published: list[PublishedFigure] = Field(
        default_factory=list, description="published figures set beside ours in the report and result.json"
    )

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True, populate_by_name=True)

    @property
    def ky_track_per_m(self) -> float:
        """``k_y`` [track/m]: as given, or 1 / the drive's track pitch."""
        ky = self.plant.vcm.ky_track_per_m
        return 1e9 / self.drive.track_pitch_nm if ky is None else ky

    @model_validator(mode="before")
    @classmethod
    def _stroke_in_track(cls, data: object) -> object:
        """``validation.stroke_limit_nm`` (default 50 nm) as ``stroke_limit_track`` in the
        drive's pitch, so that every layer below reads one limit in track."""
        if not isinstance(data, dict) or not isinstance(data.get("validation"), dict):
            return data
        v = data["validation"]
        drive = data.get("drive") if isinstance(data.get("drive"), dict) else {}
        pitch, nm = drive.get("track_pitch_nm", 254.0), v.get("stroke_limit_nm", 50.0)
        if "stroke_limit_track" in v or not all(isinstance(x, (int, float)) and x > 0 for x in (pitch, nm)):
            return data  # given in track (both given: an error below), or a bad value the fields report
        rest = {k: x for k, x in v.items() if k != "stroke_limit_nm"}
        return {**data, "validation": {**rest, "stroke_limit_track": float(nm) / float(pitch)}}

    @model_validator(mode="after")
    def _consistency(self) -> Problem:
        names = [c.name for c in self.candidates]
        if len(set(names)) != len(names):
            raise ValueError(f"candidate names must be unique, got {names}")
        if sum(c.role == "baseline" for c in self.candidates) != 1:
            raise ValueError("exactly one candidate must have role = 'baseline'")
        if self.kind in ("validation", "redesign", "feedback") and self.validation is None:
            raise ValueError(f"a {self.kind} problem needs a [validation] section")
        if (self.kind == "redesign") != (self.redesign is not None):
            raise ValueError("a [redesign] section belongs to, and is needed by, kind = 'redesign'")
        if (self.kind == "feedback") != (self.feedback is not None):
            raise ValueError("a [feedback] section belongs to, and is needed by, kind = 'feedback'")
        if any(c.source in ("convex", "refined") for c in self.candidates) and self.kind != "redesign":
            raise ValueError("candidates with source 'convex' or 'refined' need kind = 'redesign'")
        if any(c.source in ("feedback", "feedback_reduced") for c in self.candidates) and self.kind != "feedback":
            raise ValueError("candidates with source 'feedback' or 'feedback_reduced' need kind = 'feedback'")
        if len(set(c.name for c in self.constraints)) != len(self.constraints):
            raise ValueError("each constraint name may appear once")
        for i, fig in enumerate(self.published):
            if fig.candidate not in names:
                raise ValueError(f"published[{i}].candidate: no candidate {fig.candidate!r} (candidates: {names})")
        return self


def _dotted(loc: tuple) -> str:
    parts = []
    for p in loc:
        if isinstance(p, int):
            parts[-1] = f"{parts[-1]}[{p}]" if parts else f"[{p}]"
        else:
            p = str(p)
            # an empty or blank key, or one holding control characters, quoted as TOML writes it
            parts.append(p if p.strip() and p.isprintable() else json.dumps(p, ensure_ascii=False))
    return ".".join(parts) if parts else "(file)"


def _semantic_checks(p: Problem) -> list[tuple[str, str]]:
    """Cross-field checks pydantic cannot express per field."""
    errors: list[tuple[str, str]] = []
    dt = p.timing.dt
    nyq = 0.5 / dt
    ratio = p.timing.input_rate_ratio
    for name, spec in (("plant.vcm", p.plant.vcm), ("plant.pzt", p.plant.pzt)):
        if spec is None:
            continue
        if spec.multirate_filter is not None and ratio == 1:
            errors.append((f"{name}.multirate_filter", "a multirate filter needs timing.input_rate_ratio > 1"))
        if ratio == 1:
            continue
        if spec.model is not None:
            errors.append((f"{name}.model", f"a multirate input (timing.input_rate_ratio = {ratio}) is lifted for a "
                           "modal plant only; give the modes"))
        if spec.input_delay(dt) != 0:
            errors.append((f"{name}.input_delay_s", f"a multirate input (timing.input_rate_ratio = {ratio}) is lifted "
                           "without input delay; put the delay in the multirate filter"))
        if isinstance(spec, PztPlantSpec) and spec.static_term:
            errors.append((f"{name}.static_term", f"a multirate input (timing.input_rate_ratio = {ratio}) needs a "
                           "strictly proper plant: static_term = false"))
    if p.plant_set.use != "nominal" and p.plant_set.use not in p.drive.plant_sets:
        names = ", ".join(["nominal", *p.drive.plant_sets]) or "nominal"
        errors.append(("plant_set.use", f"no plant set {p.plant_set.use!r} in [drive.plant_sets]; "
                       f"the drive has {names}"))
    ky = p.plant.vcm.ky_track_per_m
    if ky is not None and abs(ky * p.drive.track_pitch_nm * 1e-9 - 1) > 1e-3:
        errors.append(("plant.vcm.ky_track_per_m", f"{ky:g} track/m is not 1/track pitch "
                       f"({1e9 / p.drive.track_pitch_nm:g} track/m at {p.drive.track_pitch_nm:g} nm) to 0.1 %"))
    if p.validation is not None and p.validation.stroke_limit_track is not None \
            and p.validation.stroke_limit_nm is not None:
        errors.append(("validation", "give the stroke limit once: stroke_limit_track or stroke_limit_nm"))
    for name, rdob in (("design.vcm_rdob", p.design.vcm_rdob), ("design.pzt_rdob", p.design.pzt_rdob)):
        if rdob is not None and rdob.cutoff_hz is not None and rdob.cutoff_hz >= nyq:
            errors.append((f"{name}.cutoff_hz", f"{rdob.cutoff_hz} Hz is not below Nyquist {nyq:.1f} Hz"))
    for name, spec in (("plant.vcm", p.plant.vcm), ("plant.pzt", p.plant.pzt)):
        if spec is not None and spec.model is not None and spec.modes:
            errors.append((f"{name}.model", "give the modes or a model file, not both"))
    for c in p.candidates:
        recipe_needed = c.pzt_controller is None or c.pm_hat == "nominal" or c.pzt_rdob
        if c.stages == "dual" and (p.plant.pzt is None or (p.design.pzt is None and recipe_needed)):
            errors.append((f"candidates.{c.name}", "a dual-stage candidate needs [plant.pzt] and [design.pzt] (for "
                           "its controller, the nominal P_m_hat or the PZT RDOB's model)"))
        if c.stages == "single":
            for key in ("pzt_controller", "pm_hat"):
                if key in c.model_fields_set:
                    errors.append((f"candidates.{c.name}.{key}", "a single-stage candidate has no PZT loop"))
        if c.vcm_rdob and p.design.vcm_rdob is None:
            errors.append((f"candidates.{c.name}", "vcm_rdob = true needs a [design.vcm_rdob] section"))
        if c.pzt_rdob and (p.design.pzt_rdob is None or c.stages != "dual"):
            errors.append(
                (f"candidates.{c.name}", "pzt_rdob = true needs a dual-stage candidate and [design.pzt_rdob]")
            )
    for name, spec in (("plant.vcm", p.plant.vcm), ("plant.pzt", p.plant.pzt)):
        if spec is not None and spec.input_delay_s is not None and spec.input_delay_s / dt > MAX_INPUT_DELAY_SAMPLES:
            errors.append((f"{name}.input_delay_s", f"{spec.input_delay_s} s is {spec.input_delay_s / dt:.4g} samples "
                           f"of T = {dt:.6g} s; at most {MAX_INPUT_DELAY_SAMPLES} samples"))
    sub = p.disturbances.subsampled if p.disturbances is not None else None
    if sub is not None:
        if sub.steps_per_sample % ratio:
            errors.append(("disturbances.subsampled.steps_per_sample", f"{sub.steps_per_sample} sub-steps a PES "
                           f"period do not hold the {ratio} control-input steps of timing.input_rate_ratio "
                           f"(T_u = T_s/{ratio}): give a multiple of {ratio}"))
        v = p.validation
        for key in ("revolutions", "seed", "extra_seeds", "sources", "flutter_scale", "rro_scale"):
            if v is not None and key in v.model_fields_set:
                errors.append((f"validation.{key}", "set by [disturbances.subsampled] (its sources, seeds, "
                               "duration and window): the sampled-data protocol has no PES-rate realisation"))
        if v is not None and "saturate" in v.model_fields_set and v.saturate:
            errors.append(("validation.saturate", "the sampled-data protocol ([disturbances.subsampled]) judges "
                           "the PZT stroke against its limit and saturates nothing: remove saturate or set it false"))
    if p.validation is not None and sub is None:
        n = p.validation.revolutions * p.timing.sectors
        if n > MAX_SIMULATED_SAMPLES:
            errors.append(("validation.revolutions", f"{p.validation.revolutions} revolutions of {p.timing.sectors} "
                           f"sectors are {n} samples; at most {MAX_SIMULATED_SAMPLES} are simulated"))
        kept = (n - int(np.ceil(10e-3 / dt - 1e-9))) // p.timing.sectors
        if kept < 2:
            errors.append(("validation.revolutions", f"{p.validation.revolutions} revolutions leave {max(kept, 0)} "
                           "whole revolutions after the first 10 ms are discarded; at least 2 are needed for RPE "
                           "and NRPE"))
    if p.redesign is not None:
        r = p.redesign
        if len(set(r.loops)) != len(r.loops):
            errors.append(("redesign.loops", f"each loop may appear once, got {r.loops}"))
        if r.refine_loops is not None and not set(r.refine_loops) <= set(r.loops):
            errors.append(("redesign.refine_loops", f"{r.refine_loops} is not a subset of loops {r.loops}"))
        for loop in r.loops:
            if getattr(p.design, f"{loop}_rdob") is None:
                errors.append(
                    ("redesign.loops", f"redesigning the {loop} loop needs a [design.{loop}_rdob] to start from")
                )
        base = next((c for c in p.candidates if c.role == "baseline"), None)
        for c in p.candidates:
            if c.source == "refined" and not r.refine:
                errors.append((f"candidates.{c.name}", "source = 'refined' needs redesign.refine = true"))
            if c.source != "design" and base is not None and (c.stages, c.vcm_rdob, c.pzt_rdob) != (
                    base.stages, base.vcm_rdob, base.pzt_rdob):
                errors.append(
                    (f"candidates.{c.name}", "a convex or refined candidate has the baseline's stages and RDOBs")
                )
        if r.low_band_hz >= nyq:
            errors.append(("redesign.low_band_hz", f"{r.low_band_hz} Hz is not below Nyquist {nyq:.1f} Hz"))
        N = p.timing.sectors
        for loop in r.loops:
            K = getattr(r, f"{loop}_half_taps")
            if K >= N - 1:
                errors.append((f"redesign.{loop}_half_taps", f"{K} forward steps do not fit in z^-(N-m), N = {N}"))
    if p.feedback is not None:
        errors += _feedback_checks(p, nyq)
    for name, spec in (("design.vcm_rdob", p.design.vcm_rdob), ("design.pzt_rdob", p.design.pzt_rdob)):
        if spec is not None and spec.band_hz is not None and spec.band_hz[1] >= nyq:
            errors.append((f"{name}.band_hz", f"the high edge {spec.band_hz[1]} Hz is not below Nyquist {nyq:.1f} Hz"))
    for name, d in (("design.vcm", p.design.vcm), ("design.pzt", p.design.pzt)):
        if d is None:
            continue
        for i, n in enumerate(d.notches):
            for key in ("freq_hz", "pole_freq_hz"):
                v = getattr(n, key)
                if v is not None and v >= nyq:
                    errors.append((f"{name}.notches[{i}].{key}", f"{v} Hz is not below Nyquist {nyq:.1f} Hz"))
    return errors


def _feedback_checks(p: Problem, nyq: float) -> list[tuple[str, str]]:
    """The [feedback] section against itself and the candidates."""
    fb = p.feedback
    assert fb is not None
    errors: list[tuple[str, str]] = []
    known = ["rho_vcm", "rho_pzt", "noise_inflation", "vcm_input_noise_A", "pzt_input_noise_V",
             *(f"shaping[{i}]" for i in range(len(fb.shaping)))]
    for i, name in enumerate(fb.optimise):
        if name not in known:
            errors.append((f"feedback.optimise[{i}]", f"{name!r} is not a weight; known: {', '.join(known)}"))
    if len(set(fb.optimise)) != len(fb.optimise):
        errors.append(("feedback.optimise", f"each weight may appear once, got {fb.optimise}"))
    for key in ("lower", "upper"):
        if len(getattr(fb, key)) != len(fb.optimise):
            errors.append((f"feedback.{key}", f"{len(getattr(fb, key))} bounds for {len(fb.optimise)} optimised "
                           "weights"))
    if len(fb.lower) == len(fb.upper):
        for i, (lo, hi) in enumerate(zip(fb.lower, fb.upper)):
            if lo >= hi:
                errors.append((f"feedback.lower[{i}]", f"{lo} is not below upper[{i}] = {hi}"))
    for i, w in enumerate(fb.shaping):
        if w.freq_hz >= nyq:
            errors.append((f"feedback.shaping[{i}].freq_hz", f"{w.freq_hz} Hz is not below Nyquist {nyq:.1f} Hz"))
    if any(c.source == "feedback_reduced" for c in p.candidates) and fb.firmware_order is None:
        errors.append(("feedback.firmware_order", "a source = 'feedback_reduced' candidate needs the order to "
                       "reduce to"))
    for c in p.candidates:
        if c.source in ("feedback", "feedback_reduced") and (c.stages != "dual" or p.plant.pzt is None):
            errors.append((f"candidates.{c.name}", "the MIMO LQG is a dual-stage design: stages = 'dual' with a "
                           "[plant.pzt]"))
    return errors


def parse_problem(data: dict, path: str = "<problem>") -> Problem:
    """Validate a parsed TOML document; raise :class:`ProblemError` listing every error."""
    try:
        problem = Problem.model_validate(data)
    except ValidationError as exc:
        errors = []
        for e in exc.errors():
            msg = e["msg"]
            if e["type"] == "extra_forbidden":
                msg = "unknown key"
            errors.append((_dotted(e["loc"]), msg))
        raise ProblemError(path, errors) from None
    errors = _semantic_checks(problem)
    if errors:
        raise ProblemError(path, errors)
    return problem


# Keys that give one quantity in alternative forms: a file giving one replaces the
# base's value in any form.
_ALTERNATIVES = (frozenset({"input_delay_s", "input_delay_samples"}),) + _DISTURBANCE_ALTERNATIVES


def _merge(base: dict, over: dict) -> dict:
    """Tables merge key by key; ``[[assumptions]]`` merge by their ``key`` (an entry
    for the same key replaces, a new one is appended); any other value replaces, a key
    of :data:`_ALTERNATIVES` replacing its alternatives too."""
    out = dict(base)
    for group in _ALTERNATIVES:
        if group & over.keys():
            for k in group - over.keys():
                out.pop(k, None)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        elif k == "assumptions" and _keyed(v) and _keyed(out.get(k)):
            merged = {a["key"]: a for a in out[k]}
            merged.update({a["key"]: a for a in v})
            out[k] = list(merged.values())
        else:
            out[k] = v
    return out


def _keyed(v) -> bool:
    return isinstance(v, list) and all(isinstance(a, dict) and isinstance(a.get("key"), str) for a in v)


def _read_toml(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    try:
        text = path.read_bytes().decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ProblemError(str(path), [("(file)", f"cannot read: {exc}")]) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProblemError(str(path), [("(file)", f"malformed TOML: {exc}")]) from None
    _resolve_files(data, path.parent)  # file names relative to the file that gives them
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ProblemError(str(path), [("extends", "must be the file name of a problem to start from")])
    try:
        base_path = (path.parent / base).resolve()
        is_file = base_path.is_file()
    except (OSError, ValueError) as exc:  # a name too long, a NUL byte
        raise ProblemError(str(path), [("extends", f"not a usable file name: {exc}")]) from None
    if base_path in seen or len(seen) > 8:
        raise ProblemError(str(path), [("extends", f"circular or too deep: {base}")])
    if not is_file:
        raise ProblemError(str(path), [("extends", f"no such problem file: {base}")])
    return _merge(_read_toml(base_path, seen + (base_path,)), data)


def _resolve_file(spec: object, base_dir: Path) -> None:
    """``spec["file"]`` made absolute, relative to ``base_dir``, when it is a path string."""
    name = spec.get("file") if isinstance(spec, dict) else None
    if isinstance(name, str):
        try:
            spec["file"] = str((base_dir / name).resolve())  # type: ignore[index]
        except (OSError, ValueError):
            pass


def _resolve_files(data: dict, base_dir: Path) -> None:
    """Make the file names of one file's parsed TOML absolute, relative to ``base_dir``,
    in place: the RRO sequence, the plant model and multirate filter files and the
    candidates' controller files. A value that is not a usable path string is left for the schema or the reader
    to refuse."""
    resolve_paths(data, base_dir)
    plant = data.get("plant")
    for key in ("vcm", "pzt"):
        spec = plant.get(key) if isinstance(plant, dict) else None
        _resolve_file(spec.get("model") if isinstance(spec, dict) else None, base_dir)
        _resolve_file(spec.get("multirate_filter") if isinstance(spec, dict) else None, base_dir)
    candidates = data.get("candidates")
    for cand in candidates if isinstance(candidates, list) else ():
        for key in ("vcm_controller", "pzt_controller"):
            _resolve_file(cand.get(key) if isinstance(cand, dict) else None, base_dir)


def read_problem_data(path: str | Path) -> dict:
    """A problem file's data with ``extends`` resolved, not yet validated.

    ``extends = "other.toml"`` starts from another problem (a path relative to the
    file): its tables are merged key by key with this file's, its ``[[assumptions]]``
    by their ``key``, and this file's other values replace its; the chain is followed
    to its root (at most 8 files deep) and ``extends`` itself is removed. The result is
    what :func:`parse_problem` validates, and can be edited and written back as TOML as
    a self-contained problem.

    Parameters
    ----------
    path : str or Path
        The problem file.

    Returns
    -------
    dict
        The parsed TOML document, every base merged in.

    Raises
    ------
    ProblemError
        If a file cannot be read or is not TOML, or ``extends`` names no usable file
        or forms a cycle.
    """
    path = Path(path)
    return _read_toml(path, (path.resolve(),))


def load_problem(path: str | Path) -> Problem:
    """Read and validate a problem file (``extends`` resolved as :func:`read_problem_data` does).

    Raises
    ------
    ProblemError
        One ``(dotted key, reason)`` per error found.
    """
    return parse_problem(read_problem_data(path), str(path))


def _set_dotted(d: dict, key: str, value) -> None:
    parts = key.split(".")
    cur = d
    for p in parts[:-1]:
        if p not in cur or not isinstance(cur[p], dict):
            raise KeyError(key)
        cur = cur[p]
    if parts[-1] not in cur and not isinstance(cur, dict):
        raise KeyError(key)
    cur[parts[-1]] = value


def as_written_problem(problem: Problem, path: str) -> Problem:
    """The problem with its ``as_written`` values substituted (the report read literally)."""
    data = copy.deepcopy(problem.model_dump(by_alias=True, exclude_none=True))
    errors = []
    for key, value in problem.as_written.items():
        try:
            _set_dotted(data, key, value)
        except KeyError:
            errors.append((f"as_written.{key}", "no such key in the problem"))
    if errors:
        raise ProblemError(path, errors)
    data["as_written"] = {}
    return parse_problem(data, path)
