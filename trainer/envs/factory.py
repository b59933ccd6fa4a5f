"""Env factory: the one place that builds highway-env environments and their config.

Every stage (rollout, retrain, evaluate) asks this module for its envs, so the paper's
protocol (episodes of at most 30 policy steps) holds everywhere.
"""

from __future__ import annotations

from typing import Callable

import gymnasium as gym
import highway_env  # noqa: F401  (registers the highway-* envs)
import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

from labels.caption.scene import Captioner, CaptionerConfig
from labels.vocab import (  # noqa: F401
    DEFAULT_ENV,
    DEFAULT_GRANULARITY,
    DEFAULT_POLICY_OBS,
    DEFAULT_SIM,
    ENVPOOL_SIM,
    EPISODE_STEPS,
    HIGHWAY,
    HIGHWAY_FAST,
    KINEMATICS_SHAPE,
    KINEMATICS_SIZE,
    LANES,
    POLICY_OBSERVATIONS,
    SIMS,
    SUPPORTED_ENVS,
    UNRECORDED_POLICY_OBS,
)

# Our registrations of the fast core (trainer/envs/fastsim/road.py): same env, same trajectories.
FAST_SIM_IDS = {env: f"llmppo/{env}-fastsim" for env in SUPPORTED_ENVS}
gym.register(FAST_SIM_IDS[HIGHWAY], entry_point="trainer.envs.fastsim.road:FastHighwayEnv")
gym.register(FAST_SIM_IDS[HIGHWAY_FAST], entry_point="trainer.envs.fastsim.road:FastHighwayEnvFast")
# EnvPool's port, one env on a pool of one (trainer/envs/envpool_vec.py EnvPoolEnv): training only, not identical.
ENVPOOL_SIM_IDS = {env: f"llmppo/{env}-envpool" for env in SUPPORTED_ENVS}
for _env in SUPPORTED_ENVS:
    gym.register(ENVPOOL_SIM_IDS[_env], entry_point="trainer.envs.envpool_vec:EnvPoolEnv", kwargs={"env_id": _env})


ACTION_TYPES = {"discrete": "DiscreteMetaAction", "continuous": "ContinuousAction"}
"""Our name -> highway-env's action type. DiscreteMetaAction is the env's default (PPO, DQN);
ContinuousAction is (acceleration, steering) in [-1, 1]^2 (SAC, labels/caption/action.py)."""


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
    return LANES[env_id]


def check_sim(sim: str) -> None:
    if sim not in SIMS:
        raise ValueError(f"unknown simulator {sim!r}; use one of {', '.join(SIMS)}")
    if sim == "fast":
        # here: the fast core is imported only where it is asked for, so `--sim stock` runs on any highway-env
        from trainer.envs.fastsim.road import check_highway_version

        check_highway_version()
    if sim == ENVPOOL_SIM:  # here too: EnvPool is optional
        from trainer.envs.envpool_vec import load_envpool

        load_envpool()


def check_envpool(env_id: str, max_steps: int = EPISODE_STEPS, actions: str = "discrete") -> None:
    """``EnvPoolUnsupported`` (a ValueError naming what) unless EnvPool serves this env, step limit and
    action type: installed, a port of the env, every key of our config. Builds a pool of one and drops it."""
    from trainer.envs.envpool_vec import check_pool, make_pool

    pool = make_pool(env_id, env_config(env_id, max_steps, actions), max_steps, 1, 0)
    check_pool(pool)
    pool.close()


def sim_identity(sim: str) -> dict:
    """A simulator's entry in a model's recorded identity: none for fast and stock (they train the same
    weights, so either reuses the other's model), else EnvPool and its version."""
    check_sim(sim)
    if sim != ENVPOOL_SIM:
        return {}
    from trainer.envs.envpool_vec import envpool_identity

    return envpool_identity()


class SceneObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """The ``scene`` policy observation: Kinematics flattened, then the captioner's slots of it.

    The captioner computes both the caption and these slots from the same features
    (labels/caption/scene.py ``Captioner.scene``), so the policy sees exactly what the teacher saw.
    It is the outermost wrapper: guidance wrappers inside it read the plain Kinematics observation.
    Its constructor arguments are recorded (``RecordConstructorArgs``), so ``env.spec`` can build
    the env again, as gymnasium's ``check_env`` does (tests/trainer/test_env.py).
    """

    def __init__(self, env: gym.Env, captioner: Captioner) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, captioner=captioner)
        gym.ObservationWrapper.__init__(self, env)
        self.captioner = captioner
        size = int(np.prod(env.observation_space.shape)) + scene_size(captioner)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (size,), np.float32)

    def observation(self, observation):
        return policy_observation(observation, "scene", self.captioner)


def policy_observation(kinematics: np.ndarray, policy_obs: str, captioner: Captioner) -> np.ndarray:
    """What a policy of ``policy_obs`` sees for one Kinematics observation (5 x 5 or flattened):
    the env's own 5 x 5 array, or the scene vector. Behaviour cloning builds its inputs with it too."""
    if policy_obs == "scene":
        return captioner.scene(kinematics)
    return np.asarray(kinematics, dtype=np.float32).reshape(KINEMATICS_SHAPE)


def scene_size(captioner: Captioner) -> int:
    """Floats ``scene_vector`` adds for this captioner's lanes and granularity."""
    return len(captioner.scene(np.zeros(KINEMATICS_SIZE, np.float32))) - KINEMATICS_SIZE


def check_policy_obs(policy_obs: str) -> None:
    if policy_obs not in POLICY_OBSERVATIONS:
        raise ValueError(f"unknown policy observation {policy_obs!r}; use one of {', '.join(POLICY_OBSERVATIONS)}")


def policy_captioner(env_id: str, granularity: str) -> Captioner:
    return Captioner(CaptionerConfig(lanes_count(env_id), granularity))


def policy_obs_identity(policy_obs: str, granularity: str) -> dict:
    """A policy observation's entry in a model's recorded identity: none for Kinematics (every model
    trained before the setting existed stays valid), else the observation and its caption granularity."""
    check_policy_obs(policy_obs)
    return {} if policy_obs == UNRECORDED_POLICY_OBS else {"policy_obs": policy_obs, "policy_granularity": granularity}


def policy_obs_of(training: dict) -> tuple[str, str]:
    """``policy_obs_identity``'s inverse: (policy observation, granularity) of a recorded training config."""
    return training.get("policy_obs", UNRECORDED_POLICY_OBS), training.get("policy_granularity", DEFAULT_GRANULARITY)


def make_env(
    env_id: str,
    max_steps: int = EPISODE_STEPS,
    wrap: Callable[[gym.Env], gym.Env] | None = None,
    sim: str = DEFAULT_SIM,
    actions: str = "discrete",
    policy_obs: str = "kinematics",
    granularity: str = DEFAULT_GRANULARITY,
) -> gym.Env:
    """One env with the config above, an explicit step limit and optional guidance wrappers.

    ``sim="fast"`` runs the exact fast core (trainer/envs/fastsim/road.py: the same trajectories as
    stock highway-env, verified by tests/trainer/test_fast_sim.py); ``"stock"`` runs
    highway-env's own code. ``max_episode_steps`` duplicates highway-env's own ``duration``
    check on purpose: it makes the limit hold in policy steps even if a config sets
    another policy frequency. ``actions="continuous"`` gives ContinuousAction (SAC); the
    fast core runs it too (same trajectories, tests/trainer/test_env.py). ``policy_obs="scene"``
    adds ``SceneObservation`` outside the guidance wrappers, captioned at ``granularity``; the default
    is the env's own observation (the stages pass the policy observation of their config).
    """
    config = env_config(env_id, max_steps, actions)  # also validates env_id
    check_sim(sim)
    check_policy_obs(policy_obs)
    registered = {"fast": FAST_SIM_IDS, ENVPOOL_SIM: ENVPOOL_SIM_IDS}.get(sim, {}).get(env_id, env_id)
    env = gym.make(registered, config=config, max_episode_steps=max_steps)
    return wrapped(env, env_id, wrap, policy_obs, granularity)


def wrapped(env: gym.Env, env_id: str, wrap: Callable[[gym.Env], gym.Env] | None, policy_obs: str,
            granularity: str) -> gym.Env:
    """``env`` inside the guidance wrappers (``wrap``), then ``SceneObservation`` under ``scene``: the stack
    every simulator's env gets (``make_env``; each env of an EnvPool batch in ``make_vec_env``)."""
    if wrap is not None:
        env = wrap(env)
    if policy_obs == "scene":
        env = SceneObservation(env, policy_captioner(env_id, granularity))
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
    policy_obs: str = "kinematics",
    granularity: str = DEFAULT_GRANULARITY,
) -> VecEnv:
    """A seeded VecEnv of ``n_envs`` monitored envs; SubprocVecEnv only when asked. Several envs
    on the fast simulator step as one batch (``BatchedVecEnv``: the same trajectories per env).
    ``sim="envpool"`` steps them as one EnvPool batch (trainer/envs/envpool_vec.py ``EnvPoolVecEnv``, any
    ``n_envs``, never in subprocesses), each env behind the same stack as here (``wrapped``, ``Monitor``).

    On this 2-core machine two envs in subprocesses gained almost nothing (CPU steal):
    running two trainings side by side is the better use of the cores.
    """

    def _init() -> gym.Env:
        return Monitor(make_env(env_id, max_steps, wrap, sim, actions, policy_obs, granularity),
                       info_keywords=("crashed",))

    check_sim(sim)  # fail here, not inside a subprocess
    check_policy_obs(policy_obs)
    if n_envs < 1:
        raise ValueError(f"n_envs must be at least 1, got {n_envs}")
    if sim == ENVPOOL_SIM:
        from trainer.envs.envpool_vec import EnvPoolVecEnv  # here, as the fast core above

        venv = EnvPoolVecEnv(env_id, env_config(env_id, max_steps, actions), max_steps, n_envs, seed,
                             lambda slot: Monitor(wrapped(slot, env_id, wrap, policy_obs, granularity),
                                                  info_keywords=("crashed",)))
        venv.seed(seed)
        return venv
    fns = [_init] * n_envs
    if subproc and n_envs > 1:
        venv = SubprocVecEnv(fns, start_method="spawn")
    elif sim == "fast" and n_envs > 1:
        from trainer.envs.batched import BatchedVecEnv  # here, as the fast core above

        venv = BatchedVecEnv(fns)
    else:
        venv = DummyVecEnv(fns)
    venv.seed(seed)
    return venv

