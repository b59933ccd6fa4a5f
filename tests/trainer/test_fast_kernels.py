"""The whole-frame kernels (trainer/envs/fastsim/kernels.py, frame.py and idm.py) against highway-env's own code."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from highway_env import utils
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle

from trainer.envs.factory import make_env
from trainer.envs.fastsim import idm, kernels
from trainer.envs.fastsim.equivalence import cautious_policy, first_difference, fixed_actions, record, record_policy
from trainer.envs.fastsim.frame import BatchFrame, Frame


def _fast_scene(seed: int, steps: int = 4):
    env = make_env("highway-v0").unwrapped
    obs, _ = env.reset(seed=seed)
    for a in fixed_actions(seed, steps):
        env.step(a)
    return env


def test_batched_kernels_pass_their_start_up_check_here():
    assert kernels.batch_problem() is None
    assert _fast_scene(0, 1).road._frame_batchable()


def test_start_up_check_catches_a_kernel_that_rounds_differently(monkeypatch):
    kernels.batch_problem.cache_clear()
    # NaN to +eps instead of -eps: a difference only the edge cases show
    monkeypatch.setattr(kernels, "not_zero", lambda x: np.where(np.abs(x) > 1e-2, x, np.where(x < 0, -1e-2, 1e-2)))
    try:
        assert kernels.batch_problem() == "batched not_zero"
        assert not _fast_scene(0, 1).road._frame_batchable()
    finally:
        kernels.batch_problem.cache_clear()


def test_failed_check_falls_back_to_the_per_vehicle_path_and_stays_exact(monkeypatch):
    monkeypatch.setattr(kernels, "batch_problem", lambda: "pretend")
    actions = fixed_actions(3, 8)
    stock, fast = record("highway-v0", "stock", 3, actions), record("highway-v0", "fast", 3, actions)
    assert first_difference(stock, fast) is None


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_batched_fronts_match_stock_neighbours_including_ties(seed):
    env = _fast_scene(seed)
    road = env.road
    vehicles = road.vehicles
    vehicles[5].position[0] = vehicles[7].position[0]  # ties: equal longitudinal positions
    vehicles[9].position[0] = vehicles[7].position[0]
    vehicles[11].position[:] = vehicles[12].position  # and a pair at the very same place
    frame = Frame(road=road)
    rows = np.arange(len(vehicles))
    for column, (lane_index, *_) in enumerate(frame.lanes):
        fronts = frame.fronts(column, rows)
        for v, front in zip(vehicles, fronts.tolist()):
            want, _ = Road.neighbour_vehicles(road, v, lane_index)
            assert (vehicles[front] if front >= 0 else None) is want, (seed, lane_index)


def test_one_lane_index_of_several_roads_gives_each_vehicle_its_stock_neighbours_including_ties():
    roads = []
    for seed in (0, 1, 2):
        road = _fast_scene(seed).road
        vehicles = road.vehicles
        vehicles[5].position[0] = vehicles[7].position[0]  # ties: equal longitudinal positions
        vehicles[9].position[0] = vehicles[7].position[0]
        vehicles[11].position[:] = vehicles[12].position  # a pair at the very same place
        vehicles[3].position[0] = 0.0 if seed else -0.0  # and a signed zero
        roads.append(road)
    batch = BatchFrame([road._batch_state() for road in roads])
    rows = np.arange(len(batch.road_of))
    for column, (lane_index, *_) in enumerate(batch.lanes):
        fronts, rears = batch.neighbours(np.full(len(rows), column), rows)
        for row, front, rear in zip(rows.tolist(), fronts.tolist(), rears.tolist()):
            v = batch.vehicle(row)
            want = Road.neighbour_vehicles(v.road, v, lane_index)
            got = tuple(batch.vehicle(r) if r >= 0 else None for r in (front, rear))
            assert got[0] is want[0] and got[1] is want[1], (row, lane_index)
    # a frame with a NaN coordinate asks the lane tables one at a time: the same answers
    columns = np.repeat(np.arange(len(batch.lanes)), len(rows))
    everyone = np.tile(rows, len(batch.lanes))
    index = batch._index
    for got, want in zip(index._one_lane_at_a_time(columns, everyone), index.neighbours(columns, everyone)):
        assert np.array_equal(got, want)


def test_batched_mobil_matches_stock_mobil():
    answers = []
    for seed in (0, 1, 4):
        env = _fast_scene(seed, steps=6)
        road = env.road
        for v in road.vehicles[1:]:
            v.timer = 2.0  # every vehicle due to decide this frame
        decisions = idm.mobil_decisions(BatchFrame([road._batch_state()]))
        assert len(decisions) > 20
        for v in road.vehicles[1:]:
            for lane_index in road.network.side_lanes(v.lane_index):
                if (id(v), lane_index) in decisions:
                    assert decisions[(id(v), lane_index)] == IDMVehicle.mobil(v, lane_index), (seed, lane_index)
        answers += decisions.values()
    assert True in answers and False in answers


def test_batched_act_gives_the_stock_actions():
    for seed in range(3):
        env = _fast_scene(seed, steps=5)
        road = env.road
        twin = copy.deepcopy(road)
        road.act()
        for v in twin.vehicles:  # the stock loop, stock methods
            type(v).__mro__[1].act(v) if type(v).__name__ == "FastIDMVehicle" else v.act()
        for a, b in zip(road.vehicles, twin.vehicles):
            for key in ("steering", "acceleration"):
                assert np.float64(a.action[key]).tobytes() == np.float64(b.action[key]).tobytes(), (seed, key)
            assert a.target_lane_index == b.target_lane_index


def test_rectangles_apart_only_where_the_stock_test_is_certain():
    """Random pairs around contact: wherever the bound says apart, SAT finds neither an
    intersection nor a coming one."""
    from highway_env.vehicle.kinematics import Vehicle

    env = _fast_scene(0, 1)
    rng = np.random.default_rng(0)
    pairs = []
    for _ in range(3000):
        a, b = Vehicle(env.road, [0.0, 0.0]), Vehicle(env.road, [0.0, 0.0])
        a.position = np.array([rng.uniform(0, 1000), rng.uniform(0, 12)])
        b.position = a.position + rng.uniform(-8, 8, 2)
        a.heading, b.heading = rng.normal(0, 0.3, 2)
        a.speed, b.speed = rng.uniform(-5, 40, 2)
        pairs.append((a, b))
    dt = 1 / 15

    def columns(vs):
        return tuple(np.array(x, dtype=float) for x in zip(*[(*v.position, v.heading, v.speed, v.LENGTH / 2,
                                                                v.WIDTH / 2) for v in vs]))

    said = kernels.rectangles_apart_arrays(columns([a for a, _ in pairs]), columns([b for _, b in pairs]), dt, 1e-3)
    apart = 0
    for (a, b), is_apart in zip(pairs, said.tolist()):
        if is_apart:
            apart += 1
            intersecting, will_intersect, _ = utils.are_polygons_intersecting(
                a.polygon(), b.polygon(), a.velocity * dt, b.velocity * dt)
            assert not intersecting and not will_intersect
    assert 500 < apart < 2900  # it decides many pairs, not all


def test_policy_driven_full_episode_is_identical_on_highway_v0():
    """One full 30-step episode driven by an observation-based policy (the default suite's
    closed-loop check; the slow suite runs more, and a trained PPO)."""
    stock = record_policy("highway-v0", "stock", 10_000, cautious_policy)
    fast = record_policy("highway-v0", "fast", 10_000, cautious_policy)
    assert len(stock.actions) == 30 and not any(stock.crashed)
    assert {1, 4} <= set(stock.actions)
    assert first_difference(stock, fast) is None
