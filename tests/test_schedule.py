"""The local pool runs every step of every variant as soon as the steps it
needs are done (:func:`tiepoint.experiment.compare.run_on_pool`): the
order its queue gives, worked out by hand on a simulated clock, and a real
compare on two processes giving byte for byte what one process gives."""

from __future__ import annotations

import heapq
from pathlib import Path
from typing import Any

import pytest

from tiepoint.experiment import stages as S
from tiepoint.experiment.compare import COLLECT, Experiment, StepPace, StepQueue
from tiepoint.experiment.options import ExperimentOptions, VariantSpec
from tiepoint.runtime import cores
from tiepoint.sfm.ledger import StageRun


def _chain(*keys: str) -> list[S.Step]:
    """Steps each needing the one before (a variant's extract, match, map)."""
    return [S.Step(k, k, None, (keys[i - 1],) if i else ()) for i, k in enumerate(keys)]


def _simulate(queue: StepQueue, seconds: dict[str, float], slots: int,
              pace: StepPace | None = None) -> tuple[float, list[tuple[float, str]], list[tuple[float, str, Any]]]:
    """Runs the queue on ``slots`` simulated processes, each step taking
    ``seconds[stage]``: the time the last one ends, when each started, and
    with ``pace`` beside it the time left it says as each step finishes."""
    clock, running, started, said = 0.0, [], [], []
    while True:
        while len(running) < slots and (taken := queue.take()) is not None:
            spec, step, _ = taken
            queue.starting(spec)
            started.append((clock, f"{spec.name}/{step.key}"))
            heapq.heappush(running, (clock + seconds.get(step.stage, 0.0), len(started), clock, spec, step))
        if not running:
            return clock, started, said
        clock, _, _, spec, step = heapq.heappop(running)
        if step.key == COLLECT:
            queue.collected(spec, {"name": spec.name})
            continue
        run = StageRun(step.key, {"fingerprint": "x", "seconds": seconds[step.stage]}, 0.0)
        queue.finished(spec, step, run)
        if pace is not None:
            pace.add(step, run)
            said.append((clock, f"{spec.name}/{step.key}",
                         pace.left(queue, [(sp, st, t0) for _, _, t0, sp, st in running], clock)))


def _specs(*names: str) -> list[VariantSpec]:
    return [VariantSpec(n, "original", Path(".")) for n in names]


def test_three_variants_on_two_processes_share_both_to_the_end():
    """Three variants of extract 2 s, match 4 s, map 2 s (8 s each, 24 s in
    all) on two processes: one variant per process takes 16 s (the third
    alone for its 8 s); step by step, the variant with the most steps left
    first, 12 s, all the two can do. Worked by hand (steps left count the
    collection): at 0 a and b extract (4 left each, a first on the tie);
    at 2 c extracts (4 left against 3) and a matches; at 4 b matches; at 6
    c matches; at 8 a maps; at 10 b and c map (2 left against a's 1); at
    12 the three collections."""
    specs = _specs("a", "b", "c")
    plans = {s.name: _chain("extract", "match", "map") for s in specs}
    end, started, _ = _simulate(StepQueue(None, specs, plans), {"extract": 2, "match": 4, "map": 2}, 2)
    assert end == 12.0
    assert started == [(0.0, "a/extract"), (0.0, "b/extract"), (2.0, "c/extract"), (2.0, "a/match"),
                       (4.0, "b/match"), (6.0, "c/match"), (8.0, "a/map"), (10.0, "b/map"), (10.0, "c/map"),
                       (12.0, "a/collect"), (12.0, "b/collect"), (12.0, "c/collect")]


def test_one_variant_per_process_is_what_the_queue_replaces():
    """The same three variants each as one step of 8 s (what running each
    variant whole in one process amounts to) take 16 s on two processes,
    the third alone from 8 s: the baseline of the test above."""
    specs = _specs("a", "b", "c")
    end, started, _ = _simulate(StepQueue(None, specs, {s.name: _chain("variant") for s in specs}), {"variant": 8}, 2)
    assert end == 16.0 and started[2] == (8.0, "c/variant")


def test_a_variants_seeds_map_at_once_and_collect_waits_for_all():
    """One variant, two mapping seeds that need only the match, the first
    5 s and the second 7 s: both map at once on two processes from 3 s, and
    the collection starts when the longer ends, at 10 s, not at 8 s when a
    process is free."""
    specs = _specs("a")
    plans = {"a": [S.Step("match", "match", None, ()), S.Step("map-0", "map0", 0, ("match",)),
                   S.Step("map-1", "map1", 1, ("match",))]}
    end, started, _ = _simulate(StepQueue(None, specs, plans), {"match": 3, "map0": 5, "map1": 7}, 2)
    assert started == [(0.0, "a/match"), (3.0, "a/map-0"), (3.0, "a/map-1"), (10.0, "a/collect")]
    assert end == 10.0


def test_collect_gets_the_runs_in_the_plans_order():
    """The second seed's mapping finishing first does not change the order
    the collection gets the runs in (what ``results.json`` is built from)."""
    specs = _specs("a")
    q = StepQueue(None, specs, {"a": [S.Step("match", "match", None, ()), S.Step("map-0", "map", 0, ("match",)),
                                      S.Step("map-1", "map", 1, ("match",))]})
    a, match, _ = q.take()
    q.finished(a, match, "m")
    _, map0, _ = q.take()
    _, map1, _ = q.take()
    q.finished(a, map1, "1")
    q.finished(a, map0, "0")
    _, step, deps = q.take()
    assert step.key == COLLECT and list(deps.items()) == [("match", "m"), ("map-0", "0"), ("map-1", "1")]


def test_a_failed_step_stops_its_variant_only_and_is_raised_after_the_others():
    specs = _specs("a", "b")
    q = StepQueue(None, specs, {s.name: _chain("extract", "match") for s in specs})
    a, a_step, _ = q.take()
    b, b_step, _ = q.take()
    assert (a.name, b.name) == ("a", "b")
    q.failed(a, a_step, RuntimeError("a's extraction failed"))
    q.finished(b, b_step, "run")
    spec, step, deps = q.take()
    assert (spec.name, step.key, deps) == ("b", "match", {"extract": "run"})
    assert q.take() is None  # nothing of a is taken after its failure
    q.finished(b, step, "run")
    spec, step, deps = q.take()
    assert (spec.name, step.key, deps) == ("b", COLLECT, {"extract": "run", "match": "run"})
    q.collected(b, {"name": "b"})
    with pytest.raises(RuntimeError, match="a's extraction failed"):
        q.results()


def test_the_failure_said_is_the_first_in_the_variants_order_then_the_plans():
    """b fails before a in time, and a's second seed before its first: the
    error raised is a's first seed's, what one process running a then b in
    order would have met first."""
    specs = _specs("a", "b")
    plan = [S.Step("map-0", "map", 0, ()), S.Step("map-1", "map", 1, ())]
    q = StepQueue(None, specs, {"a": plan, "b": _chain("extract")})
    taken = [q.take() for _ in range(3)]
    assert [(t[0].name, t[1].key) for t in taken] == [("a", "map-0"), ("a", "map-1"), ("b", "extract")]
    q.failed(taken[2][0], taken[2][1], RuntimeError("b failed"))
    q.failed(taken[1][0], taken[1][1], RuntimeError("a seed 1 failed"))
    q.failed(taken[0][0], taken[0][1], RuntimeError("a seed 0 failed"))
    assert q.take() is None
    with pytest.raises(RuntimeError, match="a seed 0 failed"):
        q.results()


def _time_left(specs, plans, seconds, slots):
    """(time, step, the time left said as it finished) for every step."""
    return _simulate(StepQueue(None, specs, plans), seconds, slots, StepPace(slots))[2]


def test_the_time_left_is_never_less_than_the_longest_chain():
    """One variant, extract 100 s, match 100 s, three mapping seeds of
    300 s on two processes: two seeds map from 200 to 500 s, the third
    from 500 to 800 s. When the first seed ends at 500, 300 s of work over
    two processes would say 150 s; the third seed alone takes 300."""
    specs = _specs("a")
    plans = {"a": _chain("extract", "match") + [S.Step(f"map-{i}", "map", i, ("match",)) for i in range(3)]}
    said = _time_left(specs, plans, {"extract": 100.0, "match": 100.0, "map": 300.0}, 2)
    assert [x for x in said if x[2] is not None] == [(500.0, "a/map-0", 300.0), (500.0, "a/map-1", 300.0),
                                                    (800.0, "a/map-2", 0.0)]


def test_the_time_left_by_the_pace_of_each_stage():
    """Three variants of extract 2 s, match 4 s, map 2 s on two processes
    (the first test's schedule): no estimate while a stage still to run has
    no finished step (before 10 s no map has finished); at 10 s, a's map
    done, b's and c's maps about to start, 2 s each at the maps' pace: 4 s of
    work over 2 processes, 2 s left, and the run ends at 12 s."""
    specs = _specs("a", "b", "c")
    said = _time_left(specs, {s.name: _chain("extract", "match", "map") for s in specs},
                      {"extract": 2.0, "match": 4.0, "map": 2.0}, 2)
    assert [x for x in said if x[2] is not None] == [(10.0, "a/map", 2.0), (12.0, "b/map", 0.0),
                                                    (12.0, "c/map", 0.0)]


@pytest.mark.slow
def test_two_processes_step_by_step_give_what_one_process_gives(survey, tmp_path):
    """A real compare of the built-in survey, three variants and two
    mapping seeds each: on two processes, step by step, every model is byte
    for byte the one a single process makes, variant by variant."""
    if cores() < 2:
        pytest.skip("one core: a pool of two processes is not started")
    opts = dict(methods=["clahe"], thresholds=[0.002], repeats=2)
    one = Experiment(survey.dark, tmp_path / "one", ExperimentOptions(jobs=1, **opts)).run()
    two = Experiment(survey.dark, tmp_path / "two", ExperimentOptions(jobs=2, **opts)).run()
    assert two["timing"]["jobs"] == 2
    names = [v["name"] for v in one["variants"]]
    assert names == [v["name"] for v in two["variants"]] == ["original", "clahe", "sift-0.002"]
    for v in names:
        for seed in (0, 1):
            model = Path("variants", v, "sparse", str(seed), "0")
            files = sorted(f.name for f in (tmp_path / "one" / model).iterdir())
            assert files == sorted(f.name for f in (tmp_path / "two" / model).iterdir())
            assert {"cameras.bin", "images.bin", "points3D.bin"} <= set(files)
            for f in files:
                assert (tmp_path / "one" / model / f).read_bytes() == (tmp_path / "two" / model / f).read_bytes(), \
                    (v, seed, f)
    for a, b in zip(one["variants"], two["variants"]):
        assert (a["registered"], a["points3D"], a["observations"]) == (b["registered"], b["points3D"],
                                                                        b["observations"])
