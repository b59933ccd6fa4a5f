"""The fast simulation core gives stock highway-env's trajectories, bit for bit."""

from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor

import highway_env
import numpy as np
import pytest
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle

from labels.vocab import LANES, SUPPORTED_ENVS
from trainer.envs.factory import FAST_SIM_IDS, make_env
from trainer.envs.fastsim import road
from trainer.envs.fastsim.equivalence import first_difference, fixed_actions, record
from trainer.envs.fastsim.observation import FastKinematicObservation
from trainer.envs.fastsim.road import FastRoad, FastRoadNetwork, HighwayVersionError, check_highway_version, scalar_clip
from trainer.envs.fastsim.vehicle import FastIDMVehicle

SEEDS = [0, 1, 2, 3, 4]


def _pair(args):
    env_id, seed, steps = args
    actions = fixed_actions(seed, steps)
    return record(env_id, "stock", seed, actions), record(env_id, "fast", seed, actions)


def _check_equivalence(env_id: str, steps: int, seeds: list[int] = SEEDS, crashes: int = 3) -> None:
    with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as pool:  # both cores
        pairs = list(pool.map(_pair, [(env_id, s, steps) for s in seeds]))
    for seed, (stock, fast) in zip(seeds, pairs):
        assert first_difference(stock, fast) is None, (env_id, seed, first_difference(stock, fast))
        assert len(stock.rewards) == steps
    # the sequences must exercise what could diverge: crashes, time limits and resets
    assert sum(any(p[0].crashed) for p in pairs) >= crashes
    assert sum(p[0].episodes for p in pairs) >= len(seeds)


@pytest.mark.slow  # make test: tests/test_benchmarks.py's sim_speed smoke and test_batched.py compare highway-fast-v0 too
def test_fast_equals_stock_highway_fast_v0_short():
    """The default suite's highway-fast-v0 check: 3 seeds x 100 steps, each with crashes and resets."""
    _check_equivalence("highway-fast-v0", 100, seeds=SEEDS[:3], crashes=3)


@pytest.mark.slow
def test_fast_equals_stock_highway_fast_v0():
    _check_equivalence("highway-fast-v0", 300)


@pytest.mark.slow  # make test: test_fast_kernels.py's full policy-driven episode and test_batched.py's scene batch
def test_fast_equals_stock_highway_v0_short():
    """The default suite's highway-v0 check: 2 seeds x 30 steps, both with a crash (stock runs ~3-5 steps/s;
    the full-length policy-driven episode of test_fast_kernels.py and the slow test's 5 seeds cover the rest)."""
    _check_equivalence("highway-v0", 30, seeds=SEEDS[:2], crashes=2)


@pytest.mark.slow
def test_fast_equals_stock_highway_v0():
    """The full check on the paper's env: 5 seeds x 300 steps (about 3 minutes on 2 cores)."""
    _check_equivalence("highway-v0", 300)


def test_fast_env_is_in_use_and_stock_on_request():
    fast = make_env("highway-v0").unwrapped
    fast.reset(seed=0)
    assert isinstance(fast.road, FastRoad) and isinstance(fast.road.network, FastRoadNetwork)
    assert all(type(v) is FastIDMVehicle for v in fast.road.vehicles[1:])
    assert type(fast.observation_type) is FastKinematicObservation
    stock = make_env("highway-v0", sim="stock").unwrapped
    stock.reset(seed=0)
    assert type(stock.road) is Road and type(stock.road.vehicles[1]) is IDMVehicle
    with pytest.raises(ValueError, match="unknown simulator"):
        make_env("highway-v0", sim="turbo")


def test_other_highway_env_version_is_refused(monkeypatch):
    check_highway_version()  # the pinned one passes
    with pytest.raises(HighwayVersionError, match="verified against highway-env 1.12.1.*--sim stock"):
        check_highway_version("1.13.0")
    monkeypatch.setattr(highway_env, "__version__", "1.12.2")
    with pytest.raises(HighwayVersionError):
        make_env("highway-fast-v0")
    make_env("highway-fast-v0", sim="stock")  # stock needs no check


def test_scalar_clip_is_np_clip():
    values = [-2.0, -1.0, -0.5, -0.0, 0.0, 0.5, 1.0, 2.0, np.inf, -np.inf, np.nan, 1e-300]
    for x in values:
        for low, high in [(-1, 1), (0, 30.0), (-np.pi / 4, np.pi / 4), (0.0, 0.0)]:
            want, got = np.clip(x, low, high), scalar_clip(x, low, high)
            assert np.float64(want).tobytes() == np.float64(got).tobytes(), (x, low, high)


def _scene(seed: int, env_id: str = "highway-v0"):
    env = make_env(env_id, sim="stock").unwrapped
    env.reset(seed=seed)
    for a in fixed_actions(seed, 3):
        env.step(a)
    return env.road


def test_neighbours_match_stock_on_every_lane_including_ties():
    for seed in range(3):
        stock = _scene(seed)
        # ties: put two vehicles at the same longitudinal position as a third one
        stock.vehicles[5].position[0] = stock.vehicles[7].position[0]
        stock.vehicles[9].position[0] = stock.vehicles[7].position[0]
        fast = FastRoad(network=stock.network, vehicles=stock.vehicles, np_random=stock.np_random)
        lanes = stock.network.lanes_dict().keys()
        for v in stock.vehicles:
            for lane_index in [None, *lanes]:
                assert fast.neighbour_vehicles(v, lane_index) == Road.neighbour_vehicles(stock, v, lane_index)


def test_closest_lane_matches_stock_on_boundaries():
    network = _scene(0).network
    fast = FastRoadNetwork.from_network(network)
    rng = np.random.default_rng(0)
    ys = [-6.0, -2.0, 0.0, 1.999999, 2.0, 2.000001, 6.0, 10.0, 14.0, 20.0] + rng.uniform(-8, 20, 200).tolist()
    for y in ys:
        for x in (-10.0, 0.0, 500.0, 10004.0, 10010.0):
            for heading in (None, 0.0, 0.3, -3.0):
                p = np.array([x, y])
                assert fast.get_closest_lane_index(p, heading) == network.get_closest_lane_index(p, heading), (x, y, heading)


def test_collision_broad_phase_matches_stock():
    """Pairs around the pre-check radius, closing in: the broad phase must keep every one."""
    import copy

    for seed in range(2):
        stock_road = _scene(seed)
        ego = stock_road.vehicles[0]
        for k, gap in enumerate(np.linspace(4.5, 7.5, 13)):  # radius ~5.4 m + speed * dt
            rear, front = stock_road.vehicles[1 + 2 * k], stock_road.vehicles[2 + 2 * k]
            rear.position[:] = ego.position + np.array([60.0 * (k + 1), 0.0])
            front.position[:] = rear.position + np.array([gap, 0.3 * (k % 2)])
            rear.speed, front.speed = 32.0, 18.0
        fast_road = copy.deepcopy(stock_road)
        fast_road.__class__ = FastRoad  # same state, fast methods
        fast_road._lane_cache, fast_road._cache_token, fast_road._positions = {}, None, None
        fast_road._frame = fast_road._mobil = None
        crashed_per_step = []
        for _ in range(3):
            Road.step(stock_road, 1 / 15)
            fast_road.step(1 / 15)
            for a, b in zip(stock_road.vehicles, fast_road.vehicles):
                assert a.crashed == b.crashed
                assert a.position.tobytes() == b.position.tobytes()
                assert np.asarray(a.impact, dtype=float).tobytes() == np.asarray(b.impact, dtype=float).tobytes()
            crashed_per_step.append(sum(v.crashed for v in fast_road.vehicles))
        assert 2 <= crashed_per_step[0] < 26 <= crashed_per_step[-1]  # the gaps close one by one


@pytest.mark.parametrize("env_id", SUPPORTED_ENVS)
def test_each_simulator_builds_its_own_core_with_the_lanes_the_captioner_reads(env_id):
    """``--sim stock`` is highway-env's own class, ``fast`` ours, never the other way round; and both roads have
    the lanes labels/vocab.py gives the captioner (a drift would shift every lane in every caption)."""
    stock, fast = make_env(env_id, sim="stock").unwrapped, make_env(env_id, sim="fast").unwrapped
    assert type(stock).__module__.startswith("highway_env.") and type(fast).__module__ == "trainer.envs.fastsim.road"
    assert not set(FAST_SIM_IDS.values()) & set(SUPPORTED_ENVS)
    assert stock.config["lanes_count"] == fast.config["lanes_count"] == LANES[env_id]


def test_axis_aligned_lane_projects_like_stock_bit_for_bit():
    from highway_env.road.lane import StraightLane

    from trainer.envs.fastsim.road import AxisAlignedLane

    rng = np.random.default_rng(1)
    special = [0.0, -0.0, 4.0, -4.0, 1e-300, -1e-300, 1e300, np.inf, -np.inf, np.nan]
    points = [(x, y) for x in special for y in special] + rng.normal(0, 500, (300, 2)).tolist()
    for y0 in (0.0, 4.0, 12.0):
        stock = StraightLane([0, y0], [10000, y0])
        fast = AxisAlignedLane.from_lane(stock)
        assert AxisAlignedLane.applies_to(stock)
        for p in points:
            with np.errstate(invalid="ignore"):
                want = stock.local_coordinates(np.array(p))
            got = fast.local_coordinates(np.array(p))
            for w, g in zip(want, got):  # bits equal; a NaN is a NaN in both (its sign bit may differ)
                assert (np.isnan(w) and np.isnan(g)) or np.float64(w).tobytes() == np.float64(g).tobytes(), (p, want, got)
    assert not AxisAlignedLane.applies_to(StraightLane([0, 0], [100, 1]))  # not along +x: stock code


def test_ppo_trains_the_same_model_on_either_simulator():
    """Why --sim is not part of a run's identity: same trajectories, so the same weights."""
    import torch

    from trainer.algos.hyperparams import PPOConfig
    from trainer.algos.ppo import make_ppo
    from trainer.envs.factory import make_vec_env

    weights = []
    for sim in ("stock", "fast"):
        venv = make_vec_env("highway-fast-v0", seed=7, sim=sim)
        model = make_ppo(venv, seed=7, config=PPOConfig(n_steps=64, batch_size=32, n_epochs=2))
        model.learn(128)
        venv.close()
        weights.append(list(model.policy.state_dict().values()))
    assert all(torch.equal(a, b) for a, b in zip(*weights))


def test_fast_core_refuses_a_numpy_that_rounds_differently(monkeypatch):
    road._primitives_problem.cache_clear()
    monkeypatch.setattr(road, "scalar_clip", lambda x, low, high: float(np.clip(x, low, high)) + 0.0)  # -0.0 -> 0.0
    try:
        with pytest.raises(HighwayVersionError, match="differs from numpy.*--sim stock"):
            check_highway_version()
    finally:
        road._primitives_problem.cache_clear()


def _policy_pair(args):
    seed, policy = args
    from trainer.envs.fastsim.equivalence import record_policy

    return record_policy("highway-v0", "stock", seed, policy), record_policy("highway-v0", "fast", seed, policy)


@pytest.mark.slow
def test_fast_equals_stock_on_full_policy_driven_highway_v0_episodes():
    """Full-length closed-loop episodes (issue #17): 6 seeds under an observation-driven rule,
    then 3 under a PPO trained 1024 steps on the fast core (about 2 minutes on 2 cores)."""
    from trainer.algos.hyperparams import PPOConfig
    from trainer.algos.ppo import make_ppo
    from trainer.envs.factory import make_vec_env
    from trainer.envs.fastsim.equivalence import cautious_policy, record_policy, sb3_policy

    seeds = [10_000 + k for k in range(6)]
    with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as pool:
        pairs = list(pool.map(_policy_pair, [(s, cautious_policy) for s in seeds]))
    for seed, (stock, fast) in zip(seeds, pairs):
        assert first_difference(stock, fast) is None, (seed, first_difference(stock, fast))
    assert sum(len(p[0].actions) == 30 for p in pairs) >= 4  # mostly full length

    venv = make_vec_env("highway-v0", seed=3, sim="fast")
    model = make_ppo(venv, seed=3, config=PPOConfig(n_steps=256, n_epochs=4))
    model.learn(1024)
    policy = sb3_policy(model)
    lengths = []
    for seed in seeds[:3]:
        stock, fast = record_policy("highway-v0", "stock", seed, policy), record_policy("highway-v0", "fast", seed, policy)
        assert first_difference(stock, fast) is None, (seed, first_difference(stock, fast))
        lengths.append(len(stock.actions))
    assert sum(lengths) >= 45 and max(lengths) == 30  # here [15, 30, 8]
