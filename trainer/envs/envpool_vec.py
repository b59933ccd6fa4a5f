"""EnvPool's C++ port of highway-env as a training simulator (``--sim envpool``).

EnvPool (``envpool==1.2.5``, pinned in pyproject.toml) steps highway-v0 about 8x faster than our exact
core, but with its own generator: its trajectories are close in distribution to stock highway-env's,
not identical (docs/simulator.md "EnvPool"). So it only trains: evaluation always runs on an exact
simulator (labels/vocab.py ``EXACT_SIMS``), and a model trained on it has its own identity
(trainer/envs/factory.py ``sim_identity``).

Downstream nothing changes. ``EnvPoolVecEnv`` steps all N envs as one EnvPool batch and feeds each
result to a per-env ``EnvPoolSlot`` (a ``gym.Env`` facade); each slot is wrapped as any env of
``trainer/envs/factory.py`` ``make_env`` is (the guidance wrappers, ``SceneObservation``, ``Monitor``),
and those stacks step as in SB3's ``DummyVecEnv`` (the idea of trainer/envs/batched.py
``BatchedVecEnv``). EnvPool resets a finished env only on the *next* step, which SB3 does not expect;
here finished envs are reset at once (``pool.reset(ids)``) and ``DummyVecEnv`` puts the terminal
observation in ``info["terminal_observation"]`` and ``TimeLimit.truncated`` where truncated.

``EnvPoolEnv`` is one env on a pool of one, registered as ``llmppo/<env>-envpool`` so ``make_env``
builds it (gymnasium's env checker, a single-env run); its ``reset(seed=s)`` restarts the pool
from ``s``, and env i of a pool seeded ``S`` is the pool of one seeded ``S + i`` (tested).

EnvPool is imported lazily (``load_envpool``): the rest of the project runs without it.
"""

from __future__ import annotations

import importlib.metadata
from typing import Callable

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv

from labels.vocab import ENVPOOL_SIM, HIGHWAY, HIGHWAY_FAST, KINEMATICS_SHAPE, N_ACTIONS
from trainer.envs.batched import transforms_actions

ENVPOOL_VERSION = "1.2.5"
"""The EnvPool release the port was checked against (pyproject.toml pins it); recorded in the identity."""
INSTALL = f".venv/bin/pip install envpool=={ENVPOOL_VERSION}"
ENVPOOL_IDS = {HIGHWAY: "Highway-v0", HIGHWAY_FAST: "HighwayFast-v0"}
"""Our env -> its EnvPool port (``envpool.list_all_envs()``)."""
NUM_THREADS = 1
"""EnvPool worker threads: one, so training is reproducible and leaves the other core to a second training."""

CONFIG_KEYS = {
    "lanes_count": "lanes_count", "vehicles_count": "vehicles_count", "controlled_vehicles": "controlled_vehicles",
    "initial_lane_id": "initial_lane_id", "duration": "duration", "ego_spacing": "ego_spacing",
    "vehicles_density": "vehicles_density", "collision_reward": "collision_reward",
    "right_lane_reward": "right_lane_reward", "high_speed_reward": "high_speed_reward",
    "lane_change_reward": "lane_change_reward", "normalize_reward": "normalize_reward",
    "offroad_terminal": "offroad_terminal", "simulation_frequency": "simulation_frequency",
    "policy_frequency": "policy_frequency", "screen_width": "screen_width", "screen_height": "screen_height",
    "scaling": "scaling",
}
"""highway-env config keys EnvPool's port takes under the same name. ``reward_speed_range``,
``centering_position``, ``initial_lane_id``, ``observation`` and ``action`` are translated by
``envpool_kwargs``; every other highway-env key has no port (docs/simulator.md lists them)."""
SUPPORTED_OBSERVATION = {"type": "Kinematics"}
SUPPORTED_ACTION = {"type": "DiscreteMetaAction"}


class EnvPoolUnsupported(ValueError):
    """EnvPool cannot serve this: not installed, no port of the env, or a config its port lacks."""


def load_envpool():
    """The ``envpool`` module, or ``EnvPoolUnsupported`` saying how to install it."""
    try:
        import envpool
    except ImportError:
        raise EnvPoolUnsupported(f"--sim envpool needs EnvPool, which is not importable here: {INSTALL}") from None
    return envpool


def envpool_version() -> str:
    return importlib.metadata.version("envpool")


def envpool_identity() -> dict:
    """EnvPool's entry in a model's identity (trainer/envs/factory.py ``sim_identity``): the simulator and
    the installed EnvPool's version, so a model trained on another release is not taken for this one's."""
    return {"sim": ENVPOOL_SIM, "envpool": envpool_version()}


def port_of(env_id: str) -> str:
    """EnvPool's port of ``env_id``, checked against the installed EnvPool's registry."""
    envpool = load_envpool()
    if env_id not in ENVPOOL_IDS:
        raise EnvPoolUnsupported(f"--sim envpool: EnvPool has no port of {env_id} that we serve "
                                 f"(ported: {', '.join(ENVPOOL_IDS)})")
    port = ENVPOOL_IDS[env_id]
    if port not in envpool.list_all_envs():
        raise EnvPoolUnsupported(f"--sim envpool: EnvPool {envpool_version()} has no {port} (the port of {env_id}); "
                                 f"{INSTALL}")
    return port


def envpool_kwargs(config: dict) -> dict:
    """``envpool.make``'s keywords for a highway-env config (trainer/envs/factory.py ``env_config``);
    ``EnvPoolUnsupported`` naming the first key, or value, its port cannot serve. Never drops a key."""
    out = {}
    for key, value in config.items():
        if key in CONFIG_KEYS:
            out[CONFIG_KEYS[key]] = -1 if key == "initial_lane_id" and value is None else value
        elif key == "reward_speed_range":
            out["reward_speed_low"], out["reward_speed_high"] = map(float, value)
        elif key == "centering_position":
            out["centering_position_x"], out["centering_position_y"] = map(float, value)
        elif key == "observation":
            _check_type("observation", value, SUPPORTED_OBSERVATION, "a policy observation")
        elif key == "action":
            _check_type("action", value, SUPPORTED_ACTION,
                        "--algo sac (ContinuousAction); train SAC on --sim fast")
        else:
            raise EnvPoolUnsupported(f"--sim envpool: EnvPool's highway port has no config key {key!r}")
    return out


def _check_type(key: str, value: dict, supported: dict, what: str) -> None:
    if dict(value) != supported:
        raise EnvPoolUnsupported(f"--sim envpool: EnvPool's highway port serves only {key} {supported['type']} "
                                 f"(not {dict(value)}), so not {what}")


def make_pool(env_id: str, config: dict, max_steps: int, n_envs: int, seed: int):
    """``n_envs`` envs of ``env_id``'s port in one synchronous batch, env i seeded ``seed + i``."""
    envpool = load_envpool()
    return envpool.make(port_of(env_id), env_type="gymnasium", num_envs=n_envs, batch_size=n_envs,
                        num_threads=NUM_THREADS, seed=int(seed), max_episode_steps=max_steps, **envpool_kwargs(config))


def check_pool(pool) -> None:
    """The port must give what the wrappers and the captioner read: Kinematics (5, 5), five meta-actions."""
    if pool.observation_space.shape != KINEMATICS_SHAPE or pool.action_space != gym.spaces.Discrete(N_ACTIONS):
        raise EnvPoolUnsupported(f"--sim envpool: the port gives {pool.observation_space} and {pool.action_space}, "
                                 f"not Kinematics {KINEMATICS_SHAPE} and Discrete({N_ACTIONS})")


def slot_info(info: dict, k: int) -> dict:
    """Row ``k`` of EnvPool's batched info as one env's info: the speed and crash flag every stage reads
    (highway-env's own info also has ``action`` and ``rewards``, which nothing of ours reads)."""
    return {"speed": float(info["speed"][k]), "crashed": bool(info["crashed"][k])}


def terminated_as_stock(terminated: bool, info: dict, k: int) -> bool:
    """highway-env's ``terminated`` for row ``k``: EnvPool reports a crash on the last step of the time limit as
    truncated only; stock highway-env (``_is_terminated``: crashed, or off road under ``offroad_terminal``,
    which our config never sets) calls it terminated too, so the learner does not bootstrap past a crash."""
    return bool(terminated) or bool(info["crashed"][k])


def slot_result(obs: np.ndarray, rewards, terminated, truncated, info: dict, k: int) -> tuple:
    """Row ``k`` of a batched EnvPool step as one env's ``step`` result, with stock highway-env's ``terminated``."""
    return (obs[k].copy(), float(rewards[k]), terminated_as_stock(terminated[k], info, k), bool(truncated[k]),
            slot_info(info, k))


class EnvPoolSlot(gym.Env):
    """Env i of an ``EnvPoolVecEnv``: its ``reset`` and ``step`` return what the pool's batched reset and step
    gave this env (fed by the VecEnv just before), so a wrapper stack over it steps as over one env."""

    metadata = {"render_modes": []}

    def __init__(self, index: int, observation_space: gym.Space, action_space: gym.Space) -> None:
        self.index = index
        self.observation_space = observation_space
        self.action_space = action_space
        self._reset = None
        self._step = None

    def feed_reset(self, obs: np.ndarray, info: dict) -> None:
        self._reset = (obs, info)

    def feed_step(self, action: int, result: tuple) -> None:
        self._step = (action, result)

    def reset(self, *, seed=None, options=None):
        if self._reset is None:
            raise RuntimeError(f"EnvPool env {self.index} has no reset pending: reset it through its EnvPoolVecEnv")
        out, self._reset = self._reset, None
        return out

    def step(self, action):
        if self._step is None:
            raise RuntimeError(f"EnvPool env {self.index} has no step pending: step it through its EnvPoolVecEnv")
        (fed, result), self._step = self._step, None
        if int(action) != fed:
            raise RuntimeError(f"EnvPool env {self.index} simulated action {fed}, its wrappers passed {action}: "
                               "a wrapper that changes actions cannot run on EnvPool")
        return result


class EnvPoolVecEnv(DummyVecEnv):
    """N envs of one EnvPool batch, each behind its own wrapper stack (``wrap_slot``).

    ``seed(s)`` takes effect at the next ``reset()``, which restarts the pool from ``s`` (EnvPool seeds
    only at construction): two resets after one seed give byte-identical trajectories.
    """

    def __init__(self, env_id: str, config: dict, max_steps: int, n_envs: int, seed: int,
                 wrap_slot: Callable[[gym.Env], gym.Env]) -> None:
        self._make = lambda s: make_pool(env_id, config, max_steps, n_envs, s)
        self.pool = self._make(seed)
        check_pool(self.pool)
        self._next_seed: int | None = None
        obs_space, act_space = self.pool.observation_space, self.pool.action_space
        self.slots = [EnvPoolSlot(i, obs_space, act_space) for i in range(n_envs)]
        super().__init__([lambda slot=slot: wrap_slot(slot) for slot in self.slots])
        for env in self.envs:
            if transforms_actions(env):
                raise EnvPoolUnsupported(f"--sim envpool: {env} changes actions on their way to EnvPool")
        self._ids = np.arange(n_envs, dtype=np.int32)

    def seed(self, seed: int | None = None):
        self._next_seed = seed
        return super().seed(seed)

    def reset(self):
        if self._next_seed is not None:
            self.pool.close()
            self.pool, self._next_seed = self._make(self._next_seed), None
        obs, info = self.pool.reset(self._ids)
        self._feed_resets(obs, info)
        return super().reset()

    def step_wait(self):
        actions = np.asarray(self.actions).reshape(self.num_envs).astype(np.int32)
        obs, rewards, terminated, truncated, info = self.pool.step(actions, self._ids)
        done = []
        for k, i in enumerate(info["env_id"]):
            result = slot_result(obs, rewards, terminated, truncated, info, k)
            self.slots[i].feed_step(int(actions[i]), result)
            if result[2] or result[3]:  # terminated or truncated
                done.append(i)
        if done:  # reset now, not on EnvPool's next step: SB3 expects the next episode's first observation
            self._feed_resets(*self.pool.reset(np.asarray(done, dtype=np.int32)))
        return super().step_wait()

    def _feed_resets(self, obs: np.ndarray, info: dict) -> None:
        for k, i in enumerate(info["env_id"]):
            self.slots[i].feed_reset(obs[k].copy(), slot_info(info, k))

    def close(self) -> None:
        super().close()
        self.pool.close()


class EnvPoolEnv(gym.Env):
    """One env on a pool of one (``make_env(sim="envpool")``): ``reset(seed=s)`` restarts the pool from ``s``,
    ``reset()`` starts its next episode. Trains and checks; no stage records what it sees (rollout and
    evaluation run on the exact simulators)."""

    metadata = {"render_modes": []}

    def __init__(self, env_id: str, config: dict | None = None, max_steps: int | None = None) -> None:
        from trainer.envs.factory import env_config  # the one config; here, as factory imports this module lazily

        self.env_id = env_id
        self.config = env_config(env_id) if config is None else dict(config)
        self.max_steps = int(max_steps or self.config["duration"])
        self.pool = make_pool(env_id, self.config, self.max_steps, 1, 0)
        check_pool(self.pool)
        self.observation_space, self.action_space = self.pool.observation_space, self.pool.action_space
        self._ids = np.zeros(1, dtype=np.int32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.pool.close()
            self.pool = make_pool(self.env_id, self.config, self.max_steps, 1, seed)
        obs, info = self.pool.reset(self._ids)
        return obs[0].copy(), slot_info(info, 0)

    def step(self, action):
        return slot_result(*self.pool.step(np.asarray([action], dtype=np.int32), self._ids), 0)

    def close(self) -> None:
        self.pool.close()
