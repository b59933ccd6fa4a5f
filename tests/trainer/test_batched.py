"""BatchedVecEnv (trainer/envs/batched.py): N fast envs stepped as one batch of frames give each
env the trajectory it has alone, through resets, crashes and the wrappers."""

from __future__ import annotations

import numpy as np
import pytest
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from trainer.envs.batched import BatchedVecEnv
from trainer.envs.factory import make_env, make_vec_env
from trainer.envs.fastsim.equivalence import fixed_actions


def _fns(env_id: str, n: int, sim: str = "fast", policy_obs: str = "kinematics"):
    return [lambda: Monitor(make_env(env_id, 30, sim=sim, policy_obs=policy_obs), info_keywords=("crashed",))] * n


def _same_steps(a, b, actions) -> int:
    """Step both VecEnvs through ``actions``; assert identical results; return episodes ended."""
    assert a.reset().tobytes() == b.reset().tobytes()
    ended = 0
    for step in actions:
        ra, rb = a.step(step), b.step(step)
        for x, y in zip(ra[:3], rb[:3]):
            assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
        for ia, ib in zip(ra[3], rb[3]):
            assert ia.keys() == ib.keys() and ia["crashed"] == ib["crashed"]
            if "terminal_observation" in ia:
                assert ia["terminal_observation"].tobytes() == ib["terminal_observation"].tobytes()
            if "episode" in ia:
                assert (ia["episode"]["r"], ia["episode"]["l"]) == (ib["episode"]["r"], ib["episode"]["l"])
        ended += int(ra[2].sum())
    return ended


def test_each_env_of_a_batch_follows_its_unbatched_trajectory_through_crashes_and_resets():
    n, steps = 4, 40
    actions = np.array([fixed_actions(100 + i, steps) for i in range(n)]).T  # biased to FASTER: crashes
    plain, batched = DummyVecEnv(_fns("highway-fast-v0", n)), BatchedVecEnv(_fns("highway-fast-v0", n))
    plain.seed(7), batched.seed(7)
    ended = _same_steps(plain, batched, actions)
    assert ended >= 2 * n  # every env crashed and reset at least twice, at different steps


def test_a_batch_on_highway_v0_with_the_scene_observation_matches_stock_highway_env():
    n, steps = 3, 6
    actions = np.array([fixed_actions(200 + i, steps) for i in range(n)]).T
    stock = DummyVecEnv(_fns("highway-v0", n, sim="stock", policy_obs="scene"))
    batched = BatchedVecEnv(_fns("highway-v0", n, policy_obs="scene"))
    stock.seed(3), batched.seed(3)
    _same_steps(stock, batched, actions)


def test_make_vec_env_batches_several_fast_envs_only():
    assert isinstance(make_vec_env("highway-fast-v0", n_envs=2), BatchedVecEnv)
    assert type(make_vec_env("highway-fast-v0", n_envs=1)) is DummyVecEnv
    assert type(make_vec_env("highway-fast-v0", n_envs=2, sim="stock")) is DummyVecEnv
    with pytest.raises(ValueError, match="at least 1"):
        make_vec_env("highway-fast-v0", n_envs=0)


def test_a_batch_refuses_mixed_env_ids_and_stock_envs():
    mixed = [lambda: make_env("highway-v0", 30), lambda: make_env("highway-fast-v0", 30)]
    with pytest.raises(ValueError, match="one fast env"):
        BatchedVecEnv(mixed)
    with pytest.raises(ValueError, match="one fast env"):
        BatchedVecEnv(_fns("highway-fast-v0", 2, sim="stock"))


def test_a_step_whose_frames_the_batch_did_not_simulate_is_refused():
    venv = BatchedVecEnv(_fns("highway-fast-v0", 2))
    venv.reset()
    base = venv.bases[0]
    base._presimulated = (base.steps, 3)  # frames for FASTER
    with pytest.raises(RuntimeError, match="another step or action"):
        venv.envs[0].step(1)


class _ObservationHash:
    """A deterministic policy whose action is a function of the whole observation: varied,
    closed-loop and crash-prone (every action, lane changes included)."""

    def predict(self, obs, deterministic: bool = True):
        return int(abs(float(np.asarray(obs, dtype=np.float64).sum())) * 1e4) % 5, None


@pytest.mark.parametrize("env_id,episodes,random", [("highway-fast-v0", 12, False), ("highway-v0", 4, False),
                                                     ("highway-fast-v0", 12, True)])
def test_episodes_run_as_one_batch_are_the_episodes_run_one_by_one(env_id, episodes, random):
    """Also for a policy with random numbers of its own per episode (the uniform random reference)."""
    from trainer.eval.metrics import batch_size, run_episode, run_episodes
    from trainer.eval.policies import RandomPolicy

    policy = RandomPolicy() if random else _ObservationHash()
    seeds = [10_000 + i for i in range(episodes)]
    alone = make_env(env_id, 30, policy_obs="scene")
    one_by_one = [run_episode(alone, policy, seed, i) for i, seed in enumerate(seeds)]
    envs = [make_env(env_id, 30, policy_obs="scene") for _ in range(batch_size(episodes) // 2)]
    assert len(envs) == episodes // 2  # so episodes also start on envs freed by ended ones
    assert run_episodes(envs, policy, seeds) == one_by_one
    assert len({r.survival_steps for r in one_by_one}) > 1
    assert sum(sum(r.action_counts[k] for r in one_by_one) > 0 for k in range(5)) >= 4
