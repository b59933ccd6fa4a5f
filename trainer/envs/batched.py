"""``BatchedVecEnv``: N fast highway envs in one process, their frames stepped as one batch.

SB3's ``DummyVecEnv`` steps each env in turn, and each env runs its 15 frames alone. Here
the frames of all N envs run in lockstep (trainer/envs/fastsim/batch.py), so each frame's
kernels are called once for all N envs' vehicles; then every env's wrapper stack steps as
in ``DummyVecEnv`` (Monitor, guidance rewards, the scene observation, resets), its base env
finding its frames already simulated. Every env's trajectory is the one it has alone.
"""

from __future__ import annotations

import gymnasium as gym
from stable_baselines3.common.vec_env import DummyVecEnv

from trainer.envs.fastsim import batch
from trainer.envs.fastsim.road import FastRoad, _FastSimulation


class BatchedVecEnv(DummyVecEnv):
    """A ``DummyVecEnv`` whose envs (one fast env id, one config) simulate as one batch."""

    def __init__(self, env_fns: list) -> None:
        super().__init__(env_fns)
        bases = [env.unwrapped for env in self.envs]
        kinds = {type(base) for base in bases}
        if len(kinds) != 1 or not issubclass(kinds.pop(), _FastSimulation):
            names = sorted({base.spec.id if base.spec else type(base).__name__ for base in bases})
            raise ValueError(f"a batch steps copies of one fast env, got {', '.join(names)}")
        if any(_frames(base.config) != _frames(bases[0].config) for base in bases):
            raise ValueError("a batch's envs must share simulation and policy frequencies")
        for env in self.envs:
            if _transforms_actions(env):
                raise ValueError(f"{env} changes actions on their way to the simulator; it cannot be batched")
        self.bases = bases

    def step_wait(self):
        actions = [self.actions[i] for i in range(self.num_envs)]
        batch.simulate(self.bases, actions)
        for base, action in zip(self.bases, actions):
            base._presimulated = (base.steps, action)
        try:
            return super().step_wait()
        finally:
            for base in self.bases:
                base._presimulated = None


def _frames(config: dict) -> tuple:
    return config["simulation_frequency"], config["policy_frequency"]


def _transforms_actions(env: gym.Env) -> bool:
    """Whether a wrapper between the VecEnv and the simulator may change the action."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.ActionWrapper):
            return True
        env = env.env
    return False
