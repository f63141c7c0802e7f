"""A random population of plant cases simulated in shards gives, case for case and bit
for bit, what one compiled call over all of them gives: a case's result does not depend
on the other cases of its call, and the shards share one disturbance realisation and
one PZT voltage limit. (On a Dask cluster: tests/test_executor.py.)"""

from __future__ import annotations

import numpy as np
import pytest

from dualservo.validation.cache import RunCache
from dualservo.validation.engine import simulate
from dualservo.validation.metrics import case_metrics
from dualservo.validation.study import evaluate_candidate, simulate_in_shards
from tests.population_cases import (
    PERIOD,
    REVOLUTIONS,
    STROKE_LIMIT_TRACK,
    assert_same_bits,
    built_seed_drive,
    population,
    short_disturbances,
)


@pytest.fixture(scope="module")
def seed_drive():
    return built_seed_drive()


def test_a_case_alone_equals_it_among_others(seed_drive):
    """Each case of a population simulated on its own (one lane padded to four, one
    thread) equals it among 23 others on two threads; the voltage limit of the set's
    nominal case passed down (:func:`validation.engine.pzt_voltage_limit`)."""
    d = seed_drive.candidates["dual_stage_rdob"]
    cases = population(seed_drive, 24)
    dist = short_disturbances(seed_drive.dt)
    together = simulate(d, cases, dist, period=PERIOD, stroke_limit_track=STROKE_LIMIT_TRACK, record=0, chunks=2)
    saturated = together.stats[8] > 0
    # the limit matters here: some cases saturate, and their PZT gains differ from the nominal's
    assert saturated.any() and not saturated.all(), f"{int(saturated.sum())} of 24 cases saturate"
    for i, case in enumerate(cases):
        alone = simulate(d, [case], dist, period=PERIOD, stroke_limit_track=STROKE_LIMIT_TRACK, record=0, chunks=1,
                         limit_case=cases[0])
        assert alone.labels == (case.label,)
        for name in ("sector_sum", "sector_sq", "stats"):
            x, y = getattr(alone, name)[:, 0], getattr(together, name)[:, i]
            assert np.array_equal(x, y, equal_nan=True), (
                f"case {case.label}: {name} alone differs from it among others at rows "
                f"{np.flatnonzero(x != y)[:5].tolist()}, by up to {np.nanmax(np.abs(x - y)):.3e}")


@pytest.mark.parametrize("jobs", [1, 2])
def test_shards_merge_to_the_one_call_result(seed_drive, jobs):
    """Shards of 7 cases (the last one short), in turn here or in two joblib processes:
    the one-call accumulators, metrics and nominal traces, bit for bit."""
    d = seed_drive.candidates["dual_stage_rdob"]
    cases = population(seed_drive, 24, seed=2026)
    dist = short_disturbances(seed_drive.dt)
    one = simulate(d, cases, dist, period=PERIOD, stroke_limit_track=STROKE_LIMIT_TRACK, record=1, chunks=2)
    sharded = simulate_in_shards(d, cases, dist, period=PERIOD, stroke_limit_track=STROKE_LIMIT_TRACK, record=1,
                                 shard_cases=7, jobs=jobs)
    assert_same_bits(sharded, one, f"shards of 7, jobs={jobs}")
    assert sharded.revolutions == one.revolutions == REVOLUTIONS
    ok = ~one.diverged
    assert [m for m, k in zip(case_metrics(sharded), ok) if k] == [m for m, k in zip(case_metrics(one), ok) if k]
    assert sharded.recorded.keys() == one.recorded.keys()
    for name, trace in one.recorded.items():
        assert np.array_equal(sharded.recorded[name], trace), f"recorded {name} of the nominal case differs"


def test_evaluate_candidate_in_shards_equals_one_call(seed_drive):
    """evaluate_candidate with a shard a case (one of them unstable, left out) and with
    the default (one call): the same metrics, worst case, spectra and traces."""
    d = seed_drive.candidates["dual_stage_rdob"]
    cases = tuple(population(seed_drive, 64))
    sim = simulate(d, list(cases), short_disturbances(seed_drive.dt), period=PERIOD, record=0)
    pick = [0, *np.flatnonzero(sim.diverged)[:1].tolist(), 1, 2]  # an unstable case among stable ones
    assert len(pick) == 4, "the population has no case that diverges"
    cases = tuple(cases[i] for i in pick)
    dist = short_disturbances(seed_drive.dt, seed=11)
    cache = RunCache()  # the eigenvalues once for both calls
    kw = dict(period=PERIOD, stroke_limit_track=STROKE_LIMIT_TRACK, saturate=True, cache=cache)
    one = evaluate_candidate("rdob", d, cases, dist, **kw)
    sharded = evaluate_candidate("rdob", d, cases, dist, shard_cases=1, **kw)
    assert one.unstable_cases == sharded.unstable_cases == [cases[1].label]
    assert list(sharded.metrics) == list(one.metrics) == [cases[i].label for i in (0, 2, 3)]
    assert sharded.metrics == one.metrics
    assert sharded.nominal == one.nominal and sharded.worst == one.worst
    assert one.spectra is not None and sharded.spectra is not None
    assert np.array_equal(sharded.spectra.pes, one.spectra.pes)
    for name, trace in one.recorded.items():
        assert np.array_equal(sharded.recorded[name], trace), f"recorded {name} differs"
    assert sharded.samples == one.samples


def test_shard_size_must_be_positive(seed_drive):
    d = seed_drive.candidates["dual_stage_rdob"]
    with pytest.raises(ValueError, match="shard_cases"):
        simulate_in_shards(d, population(seed_drive, 2), short_disturbances(seed_drive.dt), period=PERIOD,
                           shard_cases=0)
