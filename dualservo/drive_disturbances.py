"""From a problem's ``[disturbances]`` table (:mod:`dualservo.disturbance_spec`) to the
:class:`~dualservo.validation.disturbances.DisturbanceModel` a run simulates.

Converts nm to track with the drive's track pitch, reads the RRO sequence file, and
checks what the schema cannot on its own: the sequence's length against the servo
sectors, the RRO harmonics below Nyquist, every shaped part proper, stable and at the
PES sample time (a PSD table sorted, non-negative, below Nyquist). Each failure is one
``(key, reason)`` of a :class:`~dualservo.problem.ProblemError`. A problem without a
``[disturbances]`` table takes the NSS benchmark's, ``problems/drives/nss_disturbances.toml``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import ValidationError

from dualservo.datafiles import read_sequence
from dualservo.disturbance_spec import (
    DisturbancesSpec,
    ForceShapedSpec,
    PositionNoiseSpec,
    PositionShapedSpec,
    RroSpec,
    SectionSpec,
    SubsampledSpec,
)
from dualservo.problem import MAX_SIMULATED_SAMPLES, Problem, ProblemError, read_problem_data
from dualservo.validation.disturbances import (
    DisturbanceModel,
    FilteredNoise,
    FlutterMode,
    Noise,
    PsdNoise,
    Rro,
    ShapedNoise,
)
from dualservo.validation.sampled_data import SampledDataModel, SubsampledNoise, SubsampledSource
from dualservo.validation.study import disturbance_model

__all__ = [
    "NSS_DISTURBANCES",
    "drive_disturbances",
    "nss_disturbances_spec",
    "problem_disturbances",
    "track_pitch_nm",
]

NSS_DISTURBANCES = Path(__file__).resolve().parents[1] / "problems" / "drives" / "nss_disturbances.toml"
"""The NSS benchmark's ``[disturbances]``: the default of a problem that gives none."""

def track_pitch_nm(problem: Problem) -> float:
    """The drive's track pitch [nm] (``[drive].track_pitch_nm``), which converts the nm
    keys of ``[disturbances]``."""
    return problem.drive.track_pitch_nm


def nss_disturbances_spec() -> DisturbancesSpec:
    """The NSS benchmark's ``[disturbances]`` (:data:`NSS_DISTURBANCES`).

    Raises
    ------
    ProblemError
        The bundled file is missing (an install without ``problems/``) or invalid.
    """
    try:
        data = read_problem_data(NSS_DISTURBANCES)
    except ProblemError as exc:
        raise ProblemError("", [("disturbances", f"no [disturbances] given, and the default {NSS_DISTURBANCES} "
                                 f"cannot be used ({'; '.join(r for _, r in exc.errors)}); give the drive's "
                                 "[disturbances]")]) from None
    try:
        return DisturbancesSpec.model_validate(data.get("disturbances", {}))
    except ValidationError as exc:
        raise ProblemError(str(NSS_DISTURBANCES), [
            (".".join(["disturbances", *map(str, e["loc"])]), e["msg"]) for e in exc.errors()]) from None


def _position_part(part: PositionShapedSpec, pitch: float) -> ShapedNoise:
    if part.form == "tf":
        gain = 1.0 / pitch if part.unit == "nm" else 1.0
        return FilteredNoise(tuple(c * gain for c in part.num or ()), tuple(part.den or ()), part.dt_s)
    key = part.psd_key()
    gain = 1.0 / pitch**2 if key == "psd_nm2_per_hz" else 1.0
    return PsdNoise(tuple(part.f_hz or ()), tuple(v * gain for v in getattr(part, key)))


def _force_part(part: ForceShapedSpec) -> ShapedNoise:
    if part.form == "tf":
        return FilteredNoise(tuple(part.num or ()), tuple(part.den or ()), part.dt_s)
    return PsdNoise(tuple(part.f_hz or ()), tuple(part.psd_A2_per_hz or ()))


def _checked(parts: list[ShapedNoise], key: str, dt: float, errors: list[tuple[str, str]]) -> tuple[ShapedNoise, ...]:
    for k, part in enumerate(parts):
        try:
            part.check(dt)
        except ValueError as exc:
            errors.append((f"{key}.shaped[{k}]", str(exc)))
    return tuple(parts)


def _position_noise(spec: PositionNoiseSpec | None, key: str, pitch: float, dt: float,
                    errors: list[tuple[str, str]]) -> Noise:
    if spec is None:
        return Noise()
    parts = _checked([_position_part(p, pitch) for p in spec.shaped], key, dt, errors)
    return Noise(spec.sigma(pitch), parts)


def _polynomial(sections: list[SectionSpec]) -> np.ndarray:
    """``prod (s + w)`` and ``(s^2 + 2 zeta w s + w^2)``, ``w = 2 pi f``, descending powers of s."""
    p = np.array([1.0])
    for sec in sections:
        w = 2 * np.pi * sec.freq_hz
        p = np.polymul(p, [1.0, w] if sec.damping is None else [1.0, 2 * sec.damping * w, w * w])
    return p


def _rro_sequence(r: RroSpec, key: str, pitch: float, errors: list[tuple[str, str]], *,
                  sectors: int | None = None) -> tuple[float, ...]:
    """The RRO sequence file of ``r`` in track (empty without one); a file that cannot be
    read, or whose length is not ``sectors`` (when given), is an error of ``key``."""
    if r.sequence_file is None:
        return ()
    try:
        values = read_sequence(r.sequence_file)
    except ValueError as exc:
        errors.append((f"{key}.rro.sequence_file", str(exc)))
        return ()
    if sectors is not None and values.size != sectors:
        errors.append((f"{key}.rro.sequence_file", f"has {values.size} samples, the drive has {sectors} "
                       f"sectors per revolution ({r.sequence_file})"))
    return tuple(values / pitch) if r.sequence_unit == "nm" else tuple(values)


def _sampled_data(spec: DisturbancesSpec, sub: SubsampledSpec, *, sectors: int, dt: float, pitch: float, key: str,
                  errors: list[tuple[str, str]]) -> SampledDataModel | None:
    """``[disturbances.subsampled]`` (and the RRO at the PES) as a :class:`SampledDataModel`
    [track at the head position]; every other source is refused (the protocol has no
    PES-rate sources)."""
    for name in ("sensor_noise", "force", "windage"):
        if getattr(spec, name) is not None:
            errors.append((f"{key}.{name}", "a drive with [disturbances.subsampled] gives its sources there; a "
                           "PES-rate source is not simulated with them"))
    if spec.flutter:
        errors.append((f"{key}.flutter", "a drive with [disturbances.subsampled] gives its sources there (flutter "
                       "as a head-position source)"))
    sequence: tuple[float, ...] = ()
    if spec.rro is not None:
        r = spec.rro
        if r.at != "pes":
            errors.append((f"{key}.rro.at", "with [disturbances.subsampled] the RRO is given at the PES (at = 'pes'): "
                           "a sequence has one value a PES sample, not one a sub-step"))
        if r.harmonics:
            errors.append((f"{key}.rro.harmonics", "with [disturbances.subsampled] the RRO is a sequence file only"))
        sequence = _rro_sequence(r, key, pitch, errors)
    sources = []
    for i, src in enumerate(sub.sources):
        scale = 1.0 / (pitch * 1e-9) if src.at == "head_position_m" else 1.0  # m to track
        try:
            noise = SubsampledNoise(tuple(src.gain * scale * _polynomial(src.numerator)),
                                    tuple(_polynomial(src.denominator)), src.seed, src.feedthrough)
        except ValueError as exc:
            errors.append((f"{key}.subsampled.sources[{i}]", str(exc)))
            continue
        sources.append(SubsampledSource(src.name, "vcm_input" if src.at == "vcm_input" else "head_position", noise))
    model = SampledDataModel(tuple(sources), sub.steps_per_sample, sub.duration_s, sub.transient_s,
                             sub.window_revolutions, sequence)
    for field, reason in model.timing_errors(dt, sectors, max_steps=MAX_SIMULATED_SAMPLES):
        errors.append((f"{key}.rro.sequence_file" if field == "pes_sequence_track" else f"{key}.subsampled.{field}",
                       reason))
    return model


def drive_disturbances(spec: DisturbancesSpec, *, sectors: int, dt: float, track_pitch_nm: float,
                       key: str = "disturbances") -> DisturbanceModel | SampledDataModel:
    """A ``[disturbances]`` table as a :class:`DisturbanceModel` [track, A], every source
    on, seed 1; with ``[disturbances.subsampled]``, a
    :class:`~dualservo.validation.sampled_data.SampledDataModel` (the IEEJ 2022
    benchmark's sources and protocol).

    Parameters
    ----------
    spec : DisturbancesSpec
        The validated table.
    sectors : int
        Servo sectors per revolution [-]: the RRO sequence's length.
    dt : float
        PES sample time [s].
    track_pitch_nm : float
        Track pitch [nm], converting the nm keys to track.
    key : str
        The dotted key of the table, for the error lines.

    Raises
    ------
    ProblemError
        Every error found, keyed below ``key`` (path left for the caller to set).
    """
    errors: list[tuple[str, str]] = []
    pitch = track_pitch_nm
    if spec.subsampled is not None:
        sampled = _sampled_data(spec, spec.subsampled, sectors=sectors, dt=dt, pitch=pitch, key=key, errors=errors)
        if errors or sampled is None:
            raise ProblemError("", errors)
        return sampled
    if spec.rro is not None and spec.rro.at == "pes":
        errors.append((f"{key}.rro.at", "an RRO in the PES alone is simulated with the sources of "
                       "[disturbances.subsampled] (the sampled-data protocol), not by a PES-rate run"))
    sensor = _position_noise(spec.sensor_noise, f"{key}.sensor_noise", pitch, dt, errors)
    windage = _position_noise(spec.windage, f"{key}.windage", pitch, dt, errors)
    force = Noise()
    if spec.force is not None:
        parts = _checked([_force_part(p) for p in spec.force.shaped], f"{key}.force", dt, errors)
        force = Noise(spec.force.sigma_A or 0.0, parts)
    flutter = tuple(
        FlutterMode(m.freq_hz, m.damping, m.peak_track if m.peak_track is not None else (m.peak_nm or 0.0) / pitch)
        for m in spec.flutter
    )
    rro = Rro()
    if spec.rro is not None:
        r = spec.rro
        high = [h for h in r.harmonics if 2 * h >= sectors]
        if high:
            errors.append((f"{key}.rro.harmonics", f"{high} at or above Nyquist: a revolution of {sectors} "
                           f"sectors holds harmonics below {sectors / 2:g}"))
        sequence = _rro_sequence(r, key, pitch, errors, sectors=sectors)
        rro = Rro(tuple(r.harmonics), r.amplitudes(pitch), sequence)
    if errors:
        raise ProblemError("", errors)
    return DisturbanceModel(sensor_noise=sensor, force=force, flutter=flutter, windage=windage, rro=rro)


def problem_disturbances(problem: Problem) -> DisturbanceModel | SampledDataModel | None:
    """The disturbances a run of ``problem`` simulates: the drive's ``[disturbances]``
    (the NSS benchmark's when absent) with the ``[validation]`` section's sources, seed
    and scale factors; None for a problem without ``[validation]``. A ``[disturbances]``
    table the problem gives is checked even then.

    Raises
    ------
    ProblemError
        Every error found, keyed (path left for the caller to set).
    """
    given = problem.disturbances
    if given is None and problem.validation is None:
        return None
    sectors, dt, pitch = problem.timing.sectors, problem.timing.dt, track_pitch_nm(problem)
    if given is not None:
        drive = drive_disturbances(given, sectors=sectors, dt=dt, track_pitch_nm=pitch)
    else:
        default = nss_disturbances_spec()
        try:
            drive = drive_disturbances(default, sectors=sectors, dt=dt, track_pitch_nm=pitch)
        except ProblemError as exc:
            reasons = "; ".join(f"{k}: {r}" for k, r in exc.errors)
            raise ProblemError("", [("disturbances", f"no [disturbances] given, and the default, the NSS benchmark's "
                                     f"({NSS_DISTURBANCES.name}), does not fit this drive: {reasons}; give the "
                                     "drive's [disturbances]")]) from None
    if problem.validation is None:
        return None
    if isinstance(drive, SampledDataModel):
        return drive  # the protocol's own seeds and length (problem.py refuses [validation]'s)
    return disturbance_model(problem.validation, drive)

