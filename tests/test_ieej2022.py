"""The IEEJ 2022 benchmark's example controller, case 1, by the benchmark's protocol
(benchmarks/ieej2022_example.py; docs/ieej2022.md): the published figures, and the
public Python port's own run."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from dualservo.validation.sampled_data import sampled_data_figures

_SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "ieej2022_example.py"
_spec = importlib.util.spec_from_file_location("ieej2022_example", _SCRIPT)
assert _spec is not None and _spec.loader is not None
ex = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("ieej2022_example", ex)  # its dataclasses look their module up
_spec.loader.exec_module(ex)

# The public port (liuzd1997/PyHDDBenchmark 8c508f5) run on case 1 in a throwaway venv
# with its pins (numpy 1.23.4, control 0.9.4, scipy 1.11.3): 3 std(y_c) = 13.510779 %TP,
# max |y_cp| = 14.330951 nm; its controller matrices are printed to 4 digits.
PORT_CASE1_3SIGMA_PCT = 13.510779
PORT_CASE1_PZT_PEAK_NM = 14.330951


@pytest.fixture(scope="module")
def case1():
    drive = ex.build_ieej2022()
    return drive, ex.run_case(drive, 0)


def test_case1_within_3_percent_of_the_published_figures(case1):
    drive, run = case1
    pct = run.figures.y_c_3sigma_m / drive.track_pitch_m * 100
    nm = run.figures.pzt_peak_m * 1e9
    assert not run.diverged
    assert abs(pct / ex.PUBLISHED_3SIGMA_PCT[0] - 1) < 0.03, f"3 sigma {pct:.3f} %TP vs published 13.51"
    assert abs(nm / ex.PUBLISHED_PZT_PEAK_NM[0] - 1) < 0.03, f"PZT peak {nm:.3f} nm vs published 14.33"
    # the loop at T_s and the replay between samples see the same head position at the PES instants
    assert run.pes_consistency < 1e-6, f"superposition check off by {run.pes_consistency:.3g} track"
    assert run.figures.samples == 20 * 420 * 120


def test_case1_with_the_ports_rounding_matches_the_ports_run():
    """With the matrices rounded as the port prints them, the figures are the port's to 1e-3."""
    drive = ex.build_ieej2022(port_rounding=True)
    run = ex.run_case(drive, 0)
    pct = run.figures.y_c_3sigma_m / drive.track_pitch_m * 100
    nm = run.figures.pzt_peak_m * 1e9
    assert abs(pct / PORT_CASE1_3SIGMA_PCT - 1) < 1e-3, f"3 sigma {pct:.5f} %TP vs the port's 13.510779"
    assert abs(nm / PORT_CASE1_PZT_PEAK_NM - 1) < 1e-3, f"PZT peak {nm:.5f} nm vs the port's 14.330951"


def test_window_must_start_at_a_pes_instant():
    y = np.zeros(100)
    with pytest.raises(ValueError, match="PES instant"):
        sampled_data_figures(y, y, 20, 3, 40)
    with pytest.raises(ValueError, match="runs past"):
        sampled_data_figures(y, y, 20, 80, 40)


def test_subsampled_sources_bad_input_keyed():
    """The new [disturbances] kind: an improper filter and duplicate names are schema
    errors; a PES-rate run refuses the kind with a keyed line (not a traceback)."""
    import pydantic

    from dualservo.disturbance_spec import DisturbancesSpec
    from dualservo.drive_disturbances import drive_disturbances
    from dualservo.problem import ProblemError

    src = {"name": "a", "at": "head_position_m", "seed": 1, "gain": 1.0, "denominator": [{"freq_hz": 100.0}]}
    improper = dict(src, numerator=[{"freq_hz": 10.0, "damping": 0.1}])
    table = {"steps_per_sample": 20, "duration_s": 1.0, "transient_s": 0.1, "window_revolutions": 10}
    with pytest.raises(pydantic.ValidationError, match="not proper"):
        DisturbancesSpec.model_validate({"subsampled": dict(table, sources=[improper])})
    with pytest.raises(pydantic.ValidationError, match="unique"):
        DisturbancesSpec.model_validate({"subsampled": dict(table, sources=[src, src])})
    spec = DisturbancesSpec.model_validate({"subsampled": dict(table, sources=[src])})
    with pytest.raises(ProblemError) as exc:
        drive_disturbances(spec, sectors=420, dt=1 / 50400, track_pitch_nm=52.697)
    assert [k for k, _ in exc.value.errors] == ["disturbances.subsampled"]
