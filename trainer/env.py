"""Env factory: the one place that builds highway-env environments and their config.

Every stage (rollout, retrain, evaluate) asks this module for its envs, so the paper's
protocol (episodes of at most 30 policy steps) holds everywhere.
"""

from __future__ import annotations

from typing import Callable

import gymnasium as gym
import highway_env  # noqa: F401  (registers the highway-* envs)
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

from labels.vocab import DEFAULT_ENV, DEFAULT_SIM, EPISODE_STEPS, SIMS, SUPPORTED_ENVS  # noqa: F401 (re-exported)

# Our registrations of the fast core (trainer/fast_sim.py): same env, same trajectories.
FAST_SIM_IDS = {"highway-v0": "llmppo/highway-v0-fastsim", "highway-fast-v0": "llmppo/highway-fast-v0-fastsim"}
gym.register(FAST_SIM_IDS["highway-v0"], entry_point="trainer.fast_sim:FastHighwayEnv")
gym.register(FAST_SIM_IDS["highway-fast-v0"], entry_point="trainer.fast_sim:FastHighwayEnvFast")


ACTION_TYPES = {"discrete": "DiscreteMetaAction", "continuous": "ContinuousAction"}
"""Our name -> highway-env's action type. DiscreteMetaAction is the env's default (PPO, DQN);
ContinuousAction is (acceleration, steering) in [-1, 1]^2 (SAC, labels/action_captioner.py)."""


POLICY_FREQUENCY = 1
"""Policy steps per simulated second (highway-env's default): a step is 1 s, an episode of 30 steps 30 s."""

def env_config(env_id: str, max_steps: int = EPISODE_STEPS, actions: str = "discrete") -> dict:
    """The highway-env config we run with, on top of the env's own defaults.

    Only the episode length (and, for SAC, the action type) is changed; everything else
    (lanes, traffic, reward weights) is the stock env so results stay comparable with the papers.
    """
    if env_id not in SUPPORTED_ENVS:
        raise ValueError(f"unknown env {env_id!r}; use one of {', '.join(SUPPORTED_ENVS)}")
    if actions not in ACTION_TYPES:
        raise ValueError(f"unknown action type {actions!r}; use one of {', '.join(ACTION_TYPES)}")
    config = {
        "duration": max_steps,  # [s]; policy_frequency is 1 Hz, so also [policy steps]
        "policy_frequency": POLICY_FREQUENCY,  # [Hz]
    }
    if actions != "discrete":  # the discrete config stays the stock one, key for key
        config["action"] = {"type": ACTION_TYPES[actions]}  # ranges: acceleration +-5 m/s^2, steering +-pi/4 rad
    return config


def lanes_count(env_id: str) -> int:
    """Lanes of the env's road (the captioner needs it to read the observation)."""
    return {"highway-fast-v0": 3, "highway-v0": 4}[env_id]


def check_sim(sim: str) -> None:
    if sim not in SIMS:
        raise ValueError(f"unknown simulator {sim!r}; use one of {', '.join(SIMS)}")
    if sim == "fast":
        from trainer.fast_sim import check_highway_version

        check_highway_version()


def make_env(
    env_id: str,
    max_steps: int = EPISODE_STEPS,
    wrap: Callable[[gym.Env], gym.Env] | None = None,
    sim: str = DEFAULT_SIM,
    actions: str = "discrete",
) -> gym.Env:
    """One env with the config above, an explicit step limit and optional guidance wrappers.

    ``sim="fast"`` runs the exact fast core (trainer/fast_sim.py: the same trajectories as
    stock highway-env, verified by tests/trainer/test_fast_sim.py); ``"stock"`` runs
    highway-env's own code. ``max_episode_steps`` duplicates highway-env's own ``duration``
    check on purpose: it makes the limit hold in policy steps even if a config sets
    another policy frequency. ``actions="continuous"`` gives ContinuousAction (SAC); the
    fast core runs it too (same trajectories, tests/trainer/test_env.py).
    """
    config = env_config(env_id, max_steps, actions)  # also validates env_id
    check_sim(sim)
    registered = FAST_SIM_IDS[env_id] if sim == "fast" else env_id
    env = gym.make(registered, config=config, max_episode_steps=max_steps)
    if wrap is not None:
        env = wrap(env)
    return env


def make_vec_env(
    env_id: str,
    n_envs: int = 1,
    seed: int = 0,
    max_steps: int = EPISODE_STEPS,
    wrap: Callable[[gym.Env], gym.Env] | None = None,
    subproc: bool = False,
    sim: str = DEFAULT_SIM,
    actions: str = "discrete",
) -> VecEnv:
    """A seeded VecEnv of ``n_envs`` monitored envs; SubprocVecEnv only when asked.

    On this 2-core machine two envs in subprocesses gained almost nothing (CPU steal):
    running two trainings side by side is the better use of the cores.
    """

    def _init() -> gym.Env:
        return Monitor(make_env(env_id, max_steps, wrap, sim, actions), info_keywords=("crashed",))

    check_sim(sim)  # fail here, not inside a subprocess
    fns = [_init] * n_envs
    venv = SubprocVecEnv(fns, start_method="spawn") if subproc and n_envs > 1 else DummyVecEnv(fns)
    venv.seed(seed)
    return venv

