"""The local pool runs every step of every variant as soon as the steps it
needs are done (:func:`tiepoint.experiment.compare.run_on_pool`): the
order its queue gives, worked out by hand on a simulated clock, and a real
compare on two processes giving byte for byte what one process gives."""

from __future__ import annotations

import heapq
from pathlib import Path

import pytest

from tiepoint.experiment import stages as S
from tiepoint.experiment.compare import COLLECT, Experiment, StepQueue
from tiepoint.experiment.options import ExperimentOptions, VariantSpec


def _chain(*keys: str) -> list[S.Step]:
    """Steps each needing the one before (a variant's extract, match, map)."""
    return [S.Step(k, k, None, (keys[i - 1],) if i else ()) for i, k in enumerate(keys)]


def _simulate(queue: StepQueue, seconds: dict[str, float], slots: int) -> tuple[float, list[tuple[float, str]]]:
    """Runs the queue on ``slots`` simulated processes, each step taking
    ``seconds[stage]``: the time the last one ends and when each started."""
    clock, running, started = 0.0, [], []
    while True:
        while len(running) < slots and (taken := queue.take()) is not None:
            spec, step, _ = taken
            queue.starting(spec)
            started.append((clock, f"{spec.name}/{step.key}"))
            heapq.heappush(running, (clock + seconds.get(step.stage, 0.0), len(started), spec, step))
        if not running:
            return clock, started
        clock, _, spec, step = heapq.heappop(running)
        if step.key == COLLECT:
            queue.collected(spec, {"name": spec.name})
        else:
            queue.finished(spec, step, step.key)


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
    end, started = _simulate(StepQueue(None, specs, plans), {"extract": 2, "match": 4, "map": 2}, 2)
    assert end == 12.0
    assert started == [(0.0, "a/extract"), (0.0, "b/extract"), (2.0, "c/extract"), (2.0, "a/match"),
                       (4.0, "b/match"), (6.0, "c/match"), (8.0, "a/map"), (10.0, "b/map"), (10.0, "c/map"),
                       (12.0, "a/collect"), (12.0, "b/collect"), (12.0, "c/collect")]


def test_one_variant_per_process_is_what_the_queue_replaces():
    """The same three variants with each run whole (a queue of one step per
    variant, 8 s each) take 16 s on two processes: the baseline the test
    above halves the tail of."""
    specs = _specs("a", "b", "c")
    end, started = _simulate(StepQueue(None, specs, {s.name: _chain("variant") for s in specs}), {"variant": 8}, 2)
    assert end == 16.0 and started[2] == (8.0, "c/variant")


def test_a_variants_seeds_map_at_once_and_collect_waits_for_all():
    """One variant, two mapping seeds that need only the match: both map at
    once on two processes, and the collection starts after both."""
    specs = _specs("a")
    plans = {"a": [S.Step("match", "match", None, ()), S.Step("map-0", "map", 0, ("match",)),
                   S.Step("map-1", "map", 1, ("match",))]}
    end, started = _simulate(StepQueue(None, specs, plans), {"match": 3, "map": 5}, 2)
    assert started == [(0.0, "a/match"), (3.0, "a/map-0"), (3.0, "a/map-1"), (8.0, "a/collect")]
    assert end == 8.0


def test_a_failed_step_stops_its_variant_only_and_is_raised_after_the_others():
    specs = _specs("a", "b")
    q = StepQueue(None, specs, {s.name: _chain("extract", "match") for s in specs})
    a, a_step, _ = q.take()
    b, b_step, _ = q.take()
    assert (a.name, b.name) == ("a", "b")
    q.failed(a, RuntimeError("a's extraction failed"))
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


@pytest.mark.slow
def test_two_processes_step_by_step_give_what_one_process_gives(survey, tmp_path):
    """A real compare of the built-in survey, three variants and two
    mapping seeds each: on two processes, step by step, every model is byte
    for byte the one a single process makes, variant by variant."""
    opts = dict(methods=["clahe"], thresholds=[0.002], repeats=2)
    one = Experiment(survey.dark, tmp_path / "one", ExperimentOptions(jobs=1, **opts)).run()
    two = Experiment(survey.dark, tmp_path / "two", ExperimentOptions(jobs=2, **opts)).run()
    assert two["timing"]["jobs"] == 2
    names = [v["name"] for v in one["variants"]]
    assert names == [v["name"] for v in two["variants"]] == ["original", "clahe", "sift-0.002"]
    for v in names:
        for seed in (0, 1):
            model = Path("variants", v, "sparse", str(seed), "0", "points3D.bin")
            assert (tmp_path / "one" / model).read_bytes() == (tmp_path / "two" / model).read_bytes(), (v, seed)
    for a, b in zip(one["variants"], two["variants"]):
        assert (a["registered"], a["points3D"], a["observations"]) == (b["registered"], b["points3D"],
                                                                        b["observations"])
