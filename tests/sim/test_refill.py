"""Batches that stay full: a slot whose run is over takes the next run, and every run keeps its own bytes."""

import numpy as np
import pytest

from velheal.models.logio import load_vehicle
from velheal.sim import maneuvers as M
from velheal.sim import simulator as S
from velheal.sim.simulator import Road, Run, StopConditions, simulate


@pytest.fixture(scope="module")
def queue():
    """Runs of one car that end at very different times: flicks that spin out early, flicks and lane changes
    that run to their end (3 to 8 s), an acceleration in turn, one absurd flick that diverges, and a lane change
    on a banked, graded road last in the queue."""
    v = load_vehicle("chevrolet_equinox")
    runs = [Run(v, M.flick(40 + 20 * (i % 4), 80 + 60 * (i % 5), 1.5, 0.8, 3.0 + i % 6), Road.uniform(0.4 + 0.1 * (i % 6)),
                StopConditions(), name=f"flick{i}") for i in range(9)]
    runs.insert(3, Run(v, M.flick(1e9, 90.0), Road.uniform(0.9), StopConditions(), name="diverging"))
    runs.insert(6, Run(v, M.lane_change(70, 50.0), Road.uniform(0.8), StopConditions(), name="lane_change"))
    runs.append(Run(v, M.acceleration_in_turn(60.0, 3.0, 10, 150), Road.uniform(0.6), StopConditions(),
                    name="ait"))
    runs.append(Run(v, M.lane_change(60, 50.0, double=False), Road.uniform(0.8).tilted(np.radians(3.0), 0.02),
                    StopConditions(), name="banked"))  # taken by a refilled slot: its gravity tilt must follow
    return runs


def _same(a: S.SimResult, b: S.SimResult) -> None:
    assert (a.status, a.stop_reason) == (b.status, b.stop_reason)
    assert np.array_equal(a.stop_time_s, b.stop_time_s, equal_nan=True)
    assert list(a.frame.columns) == list(b.frame.columns) and len(a.frame) == len(b.frame)
    for c in a.frame.columns:  # every column, bit for bit (NaN where NaN)
        x, y = a.frame[c].to_numpy(), b.frame[c].to_numpy()
        if x.dtype.kind == "f":
            assert np.array_equal(x.view(np.int64), y.view(np.int64)), c
        else:
            assert np.array_equal(x, y), c


def test_a_refilling_batch_gives_every_run_the_bytes_it_has_alone(queue):
    alone = [simulate(r) for r in queue]
    ends = {round(r.stop_time_s, 3) if r.stop_reason else round(r.run.maneuver.duration_s, 3) for r in alone}
    assert len(ends) >= 6  # the runs end at different times: slots are refilled mid-way
    assert {"ok", "stopped", "failed"} <= {r.status for r in alone}
    for slots in (3, 5):
        for a, b in zip(alone, simulate(queue, slots=slots)):
            assert a.run.name == b.run.name
            _same(a, b)


def test_the_queue_order_does_not_change_a_runs_bytes(queue):
    forward = simulate(queue, slots=4)
    backward = simulate(queue[::-1], slots=4)[::-1]
    for a, b in zip(forward, backward):
        _same(a, b)


def test_a_diverging_run_in_the_queue_is_a_recorded_failure_and_leaves_its_neighbours_alone(queue):
    res = {r.run.name: r for r in simulate(queue, slots=3)}
    bad = res["diverging"]
    assert bad.failed and bad.stop_reason == "non_finite"
    for name in ("flick2", "lane_change", "ait"):
        _same(res[name], simulate(next(r for r in queue if r.name == name)))
        assert np.isfinite(res[name].frame[["vx", "vy", "yaw_rate"]].to_numpy()).all()


def test_slots_keep_running_until_the_queue_is_empty(queue, monkeypatch):
    """The model is compiled once and refilled in place: one build for the whole queue, never one per run."""
    builds = []
    real = S.build
    monkeypatch.setattr(S, "build", lambda vehicles, dt: builds.append(len(vehicles)) or real(vehicles, dt))
    simulate(queue, slots=4)
    assert builds == [4]


def test_slots_must_be_positive(queue):
    with pytest.raises(ValueError, match="slots"):
        simulate(queue, slots=0)


def test_runs_in_a_model_that_mujoco_reset_are_rerun_alone_and_the_others_kept(queue, monkeypatch):
    """MuJoCo resets the whole model on an instability: the runs in it then are re-run alone (here the reset is
    reported at the third return of the loop), the runs harvested before are kept, and all keep their bytes."""
    calls = {"n": 0, "alone": 0}
    real_was_reset, real_queue = S._was_reset, S._run_queue

    def was_reset(data):
        calls["n"] += 1
        return real_was_reset(data) or calls["n"] == 4  # the first call clears the counters before the loop

    def run_queue(runs, dt, n_slots):
        calls["alone"] += len(runs) == 1
        return real_queue(runs, dt, n_slots)

    monkeypatch.setattr(S, "_was_reset", was_reset)
    monkeypatch.setattr(S, "_run_queue", run_queue)
    together = simulate(queue, slots=3)
    assert calls["alone"] == 3  # the three runs in the model at that moment
    monkeypatch.undo()
    for a, b in zip(together, (simulate(r) for r in queue)):
        _same(a, b)


def test_runs_of_several_cars_share_one_model_at_once_and_refill_per_car(queue, monkeypatch):
    other = load_vehicle("c_class_hatchback")
    mixed = [r if i % 3 else Run(other, r.maneuver, r.road, r.stops, name=f"{r.name}_c") for i, r in enumerate(queue)]
    alone = [simulate(r) for r in mixed]
    builds = []
    real = S.build
    monkeypatch.setattr(S, "build", lambda vehicles, dt: builds.append(len(set(vehicles))) or real(vehicles, dt))
    for slots, models in ((None, [2]), (3, [1, 1])):
        builds.clear()
        for a, b in zip(alone, simulate(mixed, slots=slots)):
            _same(a, b)
        assert builds == models


@pytest.mark.parametrize("slots", [None, 3], ids=["all_at_once", "refilling"])
def test_queues_advanced_in_threads_give_every_run_its_bytes_alone(queue, monkeypatch, slots):
    """The runs dealt into two queues (one model each, longest run first), advanced in two threads at once:
    the same bytes as alone, the diverging run still a recorded failure, one model built per queue."""
    alone = [simulate(r) for r in queue]
    builds, threads = [], set()
    real = S.build

    def build(vehicles, dt):
        import threading

        threads.add(threading.current_thread().name)
        builds.append(len(vehicles))
        return real(vehicles, dt)

    monkeypatch.setattr(S, "build", build)
    for a, b in zip(alone, simulate(queue, slots=slots, threads=2)):
        assert a.run.name == b.run.name
        _same(a, b)
    half = (len(queue) + 1) // 2
    assert sorted(builds) == ([len(queue) - half, half] if slots is None else [3, 3])
    assert len(threads) == 2 and all(t.startswith("velheal-sim") for t in threads)


def test_threads_must_be_a_positive_integer(queue):
    for bad in (0, 1.5):
        with pytest.raises(ValueError, match="threads"):
            simulate(queue, threads=bad)
