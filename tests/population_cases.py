"""The random population of the seed drive that tests/test_population.py and
tests/test_executor.py simulate, its short disturbance realisation, and a bit-for-bit
comparison of two simulations."""

from __future__ import annotations

from dataclasses import replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from dualservo.build import Built, build
from dualservo.design.plants import PlantCase
from dualservo.design.plantsets import RandomSpread, random_population
from dualservo.problem import load_problem
from dualservo.validation.disturbances import Disturbances, generate
from dualservo.validation.engine import SimulationResult, skip_samples

ROOT = Path(__file__).resolve().parents[1]
PERIOD = 220
STROKE_LIMIT_TRACK = 0.197  # problems/seed_cases.toml [validation]
REVOLUTIONS = 3  # whole revolutions kept after the 10 ms discarded: the fewest that
# leave NRPE a variance of two degrees of freedom per sector, and cheap enough for 1000 cases
SPREAD = RandomSpread(freq_pct=3.0, damping_pct=20.0, gain_pct=10.0)


@lru_cache(maxsize=1)
def built_seed_drive() -> Built:
    """The seed drive with its robust design (problems/seed_cases.toml), built once."""
    return build(load_problem(ROOT / "problems" / "seed_cases.toml"))


def population(built: Built, count: int, seed: int = 7) -> list[PlantCase]:
    """``count`` random cases of the seed drive: 3 % frequency, 20 % damping, 10 % gain
    (one sigma, every mode of both actuators), loop gain 5 %; the nominal first."""
    return random_population(built.vcm_plant, built.pzt_plant, count=count, seed=seed, vcm_spread=SPREAD,
                             pzt_spread=SPREAD, loop_gain_pct=5.0)


def short_disturbances(dt: float, seed: int = 3) -> Disturbances:
    """Every benchmark source (the seed drive's, problems/drives/nss_disturbances.toml)
    over the 10 ms discarded and ``REVOLUTIONS`` revolutions."""
    model = replace(built_seed_drive().disturbances, seed=seed)
    return generate(model, dt, skip_samples(dt) + REVOLUTIONS * PERIOD, period=PERIOD)


def assert_same_bits(got: SimulationResult, want: SimulationResult, where: str) -> None:
    """Every accumulator equal to the last bit (NaN where either diverged to NaN)."""
    assert got.labels == want.labels, f"{where}: cases out of order"
    assert got.u_limit_V == want.u_limit_V, f"{where}: voltage limit {got.u_limit_V!r} V, one call {want.u_limit_V!r} V"
    for name in ("sector_sum", "sector_sq", "stats"):
        x, y = getattr(got, name), getattr(want, name)
        assert x.shape == y.shape, f"{where}: {name} has shape {x.shape}, one call {y.shape}"
        differ = ~((x == y) | (np.isnan(x) & np.isnan(y)))
        if differ.any():
            row, col = np.argwhere(differ)[0]
            pytest.fail(f"{where}: {name}[{row}] of case {want.labels[col]} is {x[row, col]!r}, "
                        f"{y[row, col]!r} in one call ({int(differ.sum())} entries differ)")
