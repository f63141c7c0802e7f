"""The automatic first design (design.first_design): from a drive's model and plant
set alone, stable with |GM| >= 4 dB and |PM| >= 30 deg at every crossing of every loop
on every case of each bundled drive (problems/drives/*.toml) and of test_any_drive's
12-mode drive; the margins checked again by the one-loop margin code on the thinnest
cases, the stability by each closed loop's eigenvalues."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dualservo.build import build
from dualservo.design.errors import DesignError
from dualservo.design.first_design import FirstDesignError, FirstDesignSpec, aliased_hz, first_design
from dualservo.design.margin_set import MarginRequirement
from dualservo.design.plants import discretize
from dualservo.problem import load_problem, parse_problem

from .conftest import ROOT
from .test_any_drive import written_drive_doc

# (drive, problem whose plant set is the drive's, VCM crossover, PZT crossover or None)
DRIVES = [
    ("seed_report", "seed_cases.toml", 700.0, 2000.0),
    ("nss_v1", "nss_v1_cases.toml", 700.0, None),
    ("nss_v2", "nss_v2_cases.toml", 700.0, None),
    ("test_drive_12", None, 300.0, 1500.0),
    # the multirate, 15-mode drive: at 700 / 2000 Hz its PZT's cheap-control Riccati
    # equation is refused (DARE residual 4e-3 relative)
    ("ieej2022", "ieej2022_example.toml", 500.0, 1500.0),
]


def _built(problem: str | None, directory: Path | None = None):
    if problem is None:
        assert directory is not None
        return build(parse_problem(written_drive_doc(directory)))
    return build(load_problem(ROOT / "problems" / problem))


@pytest.mark.parametrize(("drive", "problem", "fv", "fm"), DRIVES, ids=[d[0] for d in DRIVES])
def test_first_design_is_stable_with_margins_on_every_case(drive, problem, fv, fm, tmp_path):
    b = _built(problem, tmp_path)
    assert b.problem.drive.name == drive
    pzt = b.pzt_plant if fm is not None else None
    r = first_design(b.vcm_plant, pzt, b.cases, b.dt, FirstDesignSpec(fv, fm))
    req = MarginRequirement(4.0, 30.0, ("vcm", "pzt", "pes") if fm is not None else ("vcm", "pes"))
    assert not r.margins.violations(req), [str(v) for v in r.margins.violations(req)][:5]
    assert len(r.margins.cases) == len(b.cases)
    assert r.stable and len(r.spectral_radius) == len(b.cases), max(r.spectral_radius)
    # the thinnest case of each loop, read again by DualStageDesign.margins (python-control responses)
    thin = {r.margins.worst(loop).gain_margin_case for loop in r.margins.loops}
    thin |= {r.margins.worst(loop).phase_margin_case for loop in r.margins.loops}
    for label in thin:
        case = next(c for c in b.cases if c.label == label)
        pm = discretize(case.pzt, b.dt) if fm is not None else None
        mv, mm = r.design.margins(discretize(case.vcm, b.dt), pm)
        for m in (mv, mm) if mm is not None else (mv,):
            assert all(abs(c.margin) >= 4.0 - 1e-6 for c in m.phase_crossings), (label, m.phase_crossings)
            assert all(abs(c.margin) >= 30.0 - 1e-6 for c in m.gain_crossings), (label, m.gain_crossings)
    # the crossover asked, or below it when the rules had to lower it (never above)
    assert 0 < r.vcm_crossover_hz <= fv * (1 + 1e-12)
    if fm is not None:
        assert r.design.pzt is not None and 0 < r.pzt_crossover_hz <= fm * (1 + 1e-12)
    assert r.design.vcm_dob is None and r.design.pzt_dob is None


def test_aliasing_of_mode_frequencies():
    dt = 1 / 26400.0
    assert aliased_hz(16400.0, dt) == pytest.approx(10000.0)
    assert aliased_hz(4100.0, dt) == pytest.approx(4100.0)
    assert aliased_hz(30000.0, dt) == pytest.approx(3600.0)


def test_an_impossible_requirement_names_what_is_short():
    b = _built("seed_cases.toml")
    spec = FirstDesignSpec(700.0, 2000.0, MarginRequirement(40.0, 89.0), max_rounds=2)
    with pytest.raises(FirstDesignError, match="short: model") as exc:
        first_design(b.vcm_plant, b.pzt_plant, b.cases[:3], b.dt, spec)
    assert exc.value.violations and len(exc.value.log) == 2
    with pytest.raises(DesignError, match="crossovers"):
        FirstDesignSpec(-1.0)
    with pytest.raises(DesignError, match="plant set"):
        first_design(b.vcm_plant, None, [], b.dt, FirstDesignSpec(700.0))
    assert np.isfinite(b.dt)
