"""The run cache: shared results are copies, and a key changes with what it names."""

import copy

from dualservo.export import filters_document
from dualservo.validation.cache import RunCache
from dualservo.validation.quantisation import quantisation_key


def test_values_are_copied_in_and_out():
    cache = RunCache()
    value = {"margins": [1.0, 2.0]}
    cache.put("k", value)
    value["margins"].append(3.0)
    got = cache.get("k")
    assert got == {"margins": [1.0, 2.0]}
    got["margins"].clear()
    assert cache.get("k") == {"margins": [1.0, 2.0]} and cache.hits == 2
    assert cache.get("missing") is None
    calls = []
    assert cache.get_or_compute("new", lambda: calls.append(1) or 5) == 5
    assert cache.get_or_compute("new", lambda: calls.append(1) or 6) == 5 and calls == [1]


def test_quantisation_key_follows_the_filters(built):
    def key_of(doc, **options):
        return quantisation_key(
            built.candidates,
            doc,
            vcm_plant=built.vcm_plant,
            pzt_plant=built.pzt_plant,
            cases=built.cases,
            dt=built.dt,
            period=built.problem.timing.sectors,
            baseline=built.baseline_name,
            **options,
        )

    doc = filters_document(built)
    key = key_of(doc)
    assert key == key_of(copy.deepcopy(doc))
    other = copy.deepcopy(doc)
    blocks = next(iter(other["candidates"].values()))
    block = next(iter(blocks.values()))
    block["note"] = str(block.get("note", "")) + " changed"
    assert key_of(other) != key
    assert key_of(doc, with_margins=False) != key
    assert key_of(doc, peak_sensitivity_limit_db=6.0) != key


def test_a_folder_shares_results_between_caches(tmp_path):
    """Two caches on one folder (the processes of one run) see each other's results,
    as copies, and leave no partial file."""
    import numpy as np

    first, second = RunCache(tmp_path), RunCache(tmp_path)
    key = ("stability", "abc", (1.0, 2.0), 1 / 39600)
    first.put(key, {"radius": np.array([0.99, 0.98])})
    got = second.get(key)
    np.testing.assert_array_equal(got["radius"], [0.99, 0.98])
    got["radius"][0] = 5.0
    assert second.get(key)["radius"][0] == 0.99 and second.hits == 2
    assert second.get(("stability", "other")) is None
    assert [p.suffix for p in tmp_path.iterdir()] == [".pkl"]


def test_problems_reuse_a_shared_candidates_evaluation_and_checks():
    """A candidate another problem of the run judged on the same cases and disturbance
    realisation is reused under its new name, equal to computing it afresh; another
    realisation, or other cases, computes it again. The worst margins and H2 limits
    likewise (they depend on no realisation)."""
    import dataclasses

    import numpy as np

    from dualservo.build import build
    from dualservo.problem import load_problem
    from dualservo.validation.disturbances import generate
    from dualservo.validation.margin_checks import plant_set_checks
    from dualservo.validation.study import evaluate_candidate

    from .conftest import ROOT

    b = build(load_problem(ROOT / "problems" / "seed_cases.toml"))
    design, cases = b.candidates["dual_stage_rdob"], tuple(b.cases[:2])
    dist = generate(b.disturbances, b.dt, 6 * 220, period=220)
    kw = dict(period=220, stroke_limit_track=0.197, saturate=True)

    def run(name, cache, cases=cases, dist=dist):
        return evaluate_candidate(name, design, cases, dist, cache=cache, **kw)

    alone = run("first", None)
    cache = RunCache()
    first = run("first", cache)
    hits = cache.hits
    again = run("again", cache)
    assert cache.hits == hits + 1 and again.name == "again" and again.sim_seconds == 0.0
    for ev in (first, again):
        assert ev.metrics == alone.metrics and ev.stability == alone.stability
        np.testing.assert_array_equal(ev.recorded["pes"], alone.recorded["pes"])
    other = generate(dataclasses.replace(b.disturbances, seed=b.disturbances.seed + 1), b.dt, 6 * 220, period=220)
    hits = cache.hits
    assert run("other", cache, dist=other).metrics != alone.metrics
    run("fewer", cache, cases=cases[:1])
    assert cache.hits == hits + 3  # their cases' eigenvalues (2 + 1) only: no evaluation reused

    simulated = {"dual_stage_rdob": {k: m.nrpe_3sigma_pct for k, m in alone.metrics.items()}}
    want = plant_set_checks({"dual_stage_rdob": design}, cases, b.dt, b.disturbances, 220, simulated)
    cache = RunCache()
    for _ in range(2):
        assert plant_set_checks({"dual_stage_rdob": design}, cases, b.dt, b.disturbances, 220, simulated,
                                cache=cache) == want
    assert cache.hits == 2  # the worst margins and the H2 limits, the second time


def _claim_then(folder, key, value, started):
    """A second process of a run: claims ``key``, says so, and after a while puts
    ``value`` (or, None, ends without it)."""
    import time

    cache = RunCache(folder)
    assert cache.claim(key)
    started.set()
    time.sleep(0.5)
    if value is not None:
        cache.put(key, value)


def test_a_claimed_result_is_waited_for_not_computed_twice(tmp_path):
    """While another process computes a key it claimed, this one waits for its value;
    when that process ends without it, this one computes it."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    for key, value in ((("stability", "waited"), {"radius": 0.99}), (("stability", "abandoned"), None)):
        started = ctx.Event()
        child = ctx.Process(target=_claim_then, args=(str(tmp_path), key, value, started))
        child.start()
        assert started.wait(60)
        cache = RunCache(tmp_path)
        assert not cache.claim(key)
        calls: list[int] = []
        got = cache.get_or_compute(key, lambda calls=calls: calls.append(1) or {"radius": 0.5})
        child.join(60)
        if value is None:
            assert calls == [1] and got == {"radius": 0.5}
        else:
            assert calls == [] and got == value
