"""The ``[disturbances]`` table of a problem (or of the drive file it extends): every
disturbance source of a drive as data, in physical units.

Positions are given in nm or in track (``_nm`` or ``_track`` keys, one of the two; nm
are converted with the drive's track pitch), currents in A. Each noise source (sensor
noise, force, windage) is white of a given sigma plus any number of independent shaped
parts, each a transfer function driven by unit-variance white noise or a one-sided PSD
table; flutter is a list of modes; the RRO is harmonics and a sequence file of one
revolution. ``dualservo.drive_disturbances`` turns the table into a
:class:`~dualservo.validation.disturbances.DisturbanceModel`, reading the files and
checking what needs the sample time or the sectors.

This module imports nothing of :mod:`dualservo.problem` (which imports it).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = [
    "ALTERNATIVES",
    "DisturbancesSpec",
    "FlutterModeSpec",
    "ForceNoiseSpec",
    "ForceShapedSpec",
    "PositionNoiseSpec",
    "PositionShapedSpec",
    "RroSpec",
    "resolve_paths",
]


class _Strict(BaseModel):
    # as dualservo.problem._Strict (which cannot be imported here: problem imports this module)
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


PositiveFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
Coefficients = Annotated[list[float], Field(min_length=1, max_length=41)]
Table = Annotated[list[NonNegFloat], Field(min_length=2, max_length=100_000)]

# Keys that give one quantity in two units: a file giving one replaces the base's value
# in either (``dualservo.problem._merge``).
ALTERNATIVES = (
    frozenset({"sigma_nm", "sigma_track"}),
    frozenset({"peak_nm", "peak_track"}),
    frozenset({"amplitudes_nm", "amplitudes_track"}),
)


def _one_of(spec: BaseModel, keys: tuple[str, ...], *, required: bool) -> str | None:
    """The one of ``keys`` given; a ``ValueError`` if both are, or (``required``) neither."""
    given = [k for k in keys if getattr(spec, k) is not None]
    if len(given) > 1 or (required and not given):
        raise ValueError(f"give exactly one of {' or '.join(keys)}" + (f", not {len(given)}" if given else ""))
    return given[0] if given else None


class _ShapedSpec(_Strict):
    """One shaped part of a noise source (subclassed with the source's units)."""

    num: Coefficients | None = Field(
        None, description="transfer-function numerator, descending powers of s, or of z with dt_s; its output in "
        "`unit` (positions) or A (force) per unit white sample [unit of the output]"
    )
    den: Coefficients | None = Field(
        None, description="transfer-function denominator, descending powers of s or z; stable, deg den >= deg num [-]"
    )
    dt_s: PositiveFloat | None = Field(
        None, description="sample time of a discrete num/den [s], which must be the PES sample time (to 0.01 %); "
        "absent: num/den continuous in s, ZOH-discretised, its unit-variance white input held over the PES sample "
        "time (as the NSS benchmark drives its flutter modes)"
    )
    f_hz: Table | None = Field(
        None, description="PSD table frequencies [Hz]: strictly increasing, from >= 0 up to at most Nyquist; the PSD "
        "is linear in between and zero outside"
    )

    def _psd_keys(self) -> tuple[str, ...]:
        raise NotImplementedError

    def _unit_key(self) -> str | None:
        return None

    @property
    def form(self) -> Literal["tf", "psd"]:
        return "tf" if self.num is not None else "psd"

    def psd_key(self) -> str:
        """The name of the PSD array given (a PSD table)."""
        return _one_of(self, self._psd_keys(), required=True) or ""

    @model_validator(mode="after")
    def _one_form(self) -> _ShapedSpec:
        tf = [k for k in ("num", "den", "dt_s") if getattr(self, k) is not None]
        psd = [k for k in ("f_hz", *self._psd_keys()) if getattr(self, k) is not None]
        if tf and psd:
            raise ValueError(f"a transfer function (num, den) or a PSD table (f_hz, {'/'.join(self._psd_keys())}), "
                             f"not both: got {', '.join(tf + psd)}")
        if tf:
            if self.num is None or self.den is None:
                raise ValueError("a transfer function needs num and den")
            unit = self._unit_key()
            if unit is not None and getattr(self, unit) is None:
                raise ValueError(f"a transfer function needs {unit} (the unit of its output)")
        else:
            if self.f_hz is None:
                raise ValueError(f"give a transfer function (num, den) or a PSD table (f_hz and one of "
                                 f"{', '.join(self._psd_keys())})")
            self.psd_key()
            unit = self._unit_key()
            if unit is not None and getattr(self, unit) is not None:
                raise ValueError(f"{unit} belongs to a transfer function; a PSD table's unit is in its key")
        return self


class PositionShapedSpec(_ShapedSpec):
    """A shaped part at the head position or the PES: unit-variance white noise through
    ``num/den`` (output in ``unit``), or a one-sided PSD table ``f_hz`` with
    ``psd_nm2_per_hz`` or ``psd_track2_per_hz``."""

    unit: Literal["nm", "track"] | None = Field(None, description="unit of a transfer function's output")
    psd_nm2_per_hz: Table | None = Field(None, description="one-sided PSD at f_hz [nm^2/Hz]")
    psd_track2_per_hz: Table | None = Field(None, description="one-sided PSD at f_hz [track^2/Hz]")

    def _psd_keys(self) -> tuple[str, ...]:
        return ("psd_nm2_per_hz", "psd_track2_per_hz")

    def _unit_key(self) -> str | None:
        return "unit"


class ForceShapedSpec(_ShapedSpec):
    """A shaped part of the force disturbance [A]: unit-variance white noise through
    ``num/den`` (output in A, at the PES sample time), or a one-sided PSD table
    ``f_hz`` with ``psd_A2_per_hz``."""

    psd_A2_per_hz: Table | None = Field(None, description="one-sided PSD at f_hz [A^2/Hz]")

    def _psd_keys(self) -> tuple[str, ...]:
        return ("psd_A2_per_hz",)


class PositionNoiseSpec(_Strict):
    """A position noise (sensor noise at the PES, windage at the head position): white
    of sigma per PES sample, given in nm or track, plus independent shaped parts."""

    sigma_nm: NonNegFloat | None = Field(None, description="white part's sigma per PES sample [nm]; or sigma_track")
    sigma_track: NonNegFloat | None = Field(None, description="white part's sigma per PES sample [track]; or sigma_nm")
    shaped: list[PositionShapedSpec] = Field(
        default_factory=list, description="shaped parts, each driven by its own white sequence, added"
    )

    @model_validator(mode="after")
    def _sigma(self) -> PositionNoiseSpec:
        _one_of(self, ("sigma_nm", "sigma_track"), required=not self.shaped)
        return self

    def sigma(self, track_pitch_nm: float) -> float:
        """The white part's sigma [track]."""
        if self.sigma_track is not None:
            return self.sigma_track
        return 0.0 if self.sigma_nm is None else self.sigma_nm / track_pitch_nm


class ForceNoiseSpec(_Strict):
    """The force disturbance added to the VCM current: white of sigma at the input rate,
    plus independent shaped parts."""

    sigma_A: NonNegFloat | None = Field(None, description="white part's sigma at the input rate [A]")
    shaped: list[ForceShapedSpec] = Field(
        default_factory=list, description="shaped parts, each driven by its own white sequence, added"
    )

    @model_validator(mode="after")
    def _sigma(self) -> ForceNoiseSpec:
        _one_of(self, ("sigma_A",), required=not self.shaped)
        return self


class FlutterModeSpec(_Strict):
    """One flutter (suspension) mode at the head position:
    ``A 2 zeta w^2 / (s^2 + 2 zeta w s + w^2)``, gain ``A`` (the peak) at ``w``, driven by
    its own unit-variance white sequence held over the PES sample time."""

    freq_hz: PositiveFloat = Field(description="natural frequency w/2pi [Hz]")
    damping: PositiveFloat = Field(description="damping ratio zeta [-]")
    peak_nm: NonNegFloat | None = Field(None, description="peak gain A [nm]; or peak_track")
    peak_track: NonNegFloat | None = Field(None, description="peak gain A [track]; or peak_nm")

    @model_validator(mode="after")
    def _peak(self) -> FlutterModeSpec:
        _one_of(self, ("peak_nm", "peak_track"), required=True)
        return self


class RroSpec(_Strict):
    """Repeatable runout at the head position: ``sum a_k sin(2 pi h_k f_rot t + phi_k)``
    with uniform random phases, plus a sequence of one revolution repeated every revolution."""

    harmonics: list[Annotated[int, Field(ge=1)]] = Field(
        default_factory=list, description="rotation harmonics h_k, below half the sectors [-]"
    )
    amplitudes_nm: list[NonNegFloat] | None = Field(None, description="amplitudes a_k [nm]; or amplitudes_track")
    amplitudes_track: list[NonNegFloat] | None = Field(None, description="amplitudes a_k [track]; or amplitudes_nm")
    sequence_file: str | None = Field(
        None, description="one revolution of RRO, as many samples as timing.sectors: .txt (one value a line, # "
        "comments), .npy or .mat (one array); a path relative to the TOML file that names it"
    )
    sequence_unit: Literal["track", "nm"] | None = Field(None, description="unit of the sequence file's values")

    @model_validator(mode="after")
    def _consistent(self) -> RroSpec:
        key = _one_of(self, ("amplitudes_nm", "amplitudes_track"), required=bool(self.harmonics))
        amplitudes = [] if key is None else getattr(self, key)
        if len(amplitudes) != len(self.harmonics):
            raise ValueError(f"{len(self.harmonics)} harmonics but {len(amplitudes)} amplitudes; give one each")
        if (self.sequence_file is None) != (self.sequence_unit is None):
            raise ValueError("sequence_file and sequence_unit go together")
        return self

    def amplitudes(self, track_pitch_nm: float) -> tuple[float, ...]:
        """The amplitudes [track]."""
        if self.amplitudes_track is not None:
            return tuple(self.amplitudes_track)
        return tuple(a / track_pitch_nm for a in self.amplitudes_nm or ())


class DisturbancesSpec(_Strict):
    """A drive's disturbances, in physical units (``hdd_benchmark.md``, "Disturbances",
    for the NSS benchmark's: ``problems/drives/nss_disturbances.toml``). A source absent
    is none; ``[validation]`` chooses which are on, the seed and the scale factors."""

    sensor_noise: PositionNoiseSpec | None = Field(None, description="added to the measured PES")
    force: ForceNoiseSpec | None = Field(None, description="added to the VCM input current")
    flutter: list[FlutterModeSpec] = Field(default_factory=list, description="flutter modes at the head position")
    windage: PositionNoiseSpec | None = Field(
        None, description="windage and vibration: shaped noise at the head position, like flutter"
    )
    rro: RroSpec | None = Field(None, description="repeatable runout at the head position")


def resolve_paths(data: dict, base_dir: Path) -> None:
    """Make ``disturbances.rro.sequence_file`` of one file's parsed TOML absolute,
    relative to ``base_dir`` (the folder of the file that names it), in place; a value
    that is not a usable path string is left for the schema or the reader to refuse."""
    rro = data.get("disturbances", {})
    rro = rro.get("rro", {}) if isinstance(rro, dict) else {}
    name = rro.get("sequence_file") if isinstance(rro, dict) else None
    if not isinstance(name, str):
        return
    try:
        rro["sequence_file"] = str((base_dir / name).resolve())
    except (OSError, ValueError):
        pass
