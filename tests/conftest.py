"""Shared fixtures: the seed's sample time and models, the built seed design and the NSS
benchmark's disturbances."""

from pathlib import Path

import numpy as np
import pytest

from dualservo.design.plants import ModalPlant, Mode

ROOT = Path(__file__).resolve().parents[1]

# Section 2 of the seed report.
DT = 3.7879e-5
KV, KY = 951.2, 3.937e6
TABLE1_VCM = (
    (4100.0, 0.03, -1.0), (5000.0, 0.01, 0.3), (7000.0, 0.01, -1.0), (12300.0, 0.005, 1.0), (16400.0, 0.005, -1.0),
)


@pytest.fixture
def dt() -> float:
    return DT


@pytest.fixture
def vcm_full() -> ModalPlant:
    return ModalPlant("double_integrator", KV * KY, tuple(Mode(*m) for m in TABLE1_VCM), "k_g")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)


@pytest.fixture(scope="session")
def built():
    """The reconstructed seed design (problems/seed_reproduction.toml), built once."""
    from dualservo.build import build
    from dualservo.problem import load_problem

    return build(load_problem(ROOT / "problems" / "seed_reproduction.toml"))


@pytest.fixture(scope="session")
def nss():
    """The NSS benchmark's disturbances (problems/drives/nss_disturbances.toml) at its 220
    sectors and sample time, every source on, seed 1."""
    from dualservo.drive_disturbances import drive_disturbances, nss_disturbances_spec

    return drive_disturbances(nss_disturbances_spec(), sectors=220, dt=60 / 7200 / 220, track_pitch_nm=254.0)


class ReducedRuns:
    """Every bundled problem run at most once per session in the reduced configuration
    of ``tests/regression_config.py``, the fixed-point analysis included: the constraint
    regression (``test_regression.py``) and the firmware tests (``test_firmware_cmsis.py``)
    read the same outputs, so the redesigns are not solved twice."""

    def __init__(self, root: Path) -> None:
        from dualservo.validation.cache import RunCache

        self.root, self.cache, self._done = root, RunCache(), {}

    def __call__(self, path: Path):
        """``(outcome, folder)``: the run's Outcome and the folder holding its files."""
        from dualservo.pipeline import run_problem
        from tests.regression_config import reduced_problem

        if path.stem not in self._done:
            work = self.root / path.stem
            work.mkdir(parents=True, exist_ok=True)
            outcome = run_problem(reduced_problem(path, work), work / "out", jobs=2, cache=self.cache)
            self._done[path.stem] = (outcome, work / "out" / path.stem)
        return self._done[path.stem]


@pytest.fixture(scope="session")
def reduced_runs(tmp_path_factory) -> ReducedRuns:
    return ReducedRuns(tmp_path_factory.mktemp("reduced_runs"))
