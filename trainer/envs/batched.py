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
        problem = batch_problem(self.envs)
        if problem:
            raise ValueError(problem)
        self.bases = [env.unwrapped for env in self.envs]

    def step_wait(self):
        actions = [self.actions[i] for i in range(self.num_envs)]
        presimulate(self.bases, actions)
        try:
            return super().step_wait()
        finally:
            for base in self.bases:
                base._presimulated = None


def presimulate(bases: list, actions: list) -> None:
    """Run this policy step's frames of every base env as one batch; each env's own ``step``
    then finds them done (and checks that they are the ones it asks for)."""
    batch.simulate(bases, actions)
    for base, action in zip(bases, actions):
        base._presimulated = (base.steps, action)


def step_envs(envs: list, actions: list) -> list[tuple]:
    """``env.step(action)`` for each env, the frames of the fast ones of one kind simulated as
    one batch first; each result is the one the env gives alone."""
    bases = [env.unwrapped for env in envs]
    if len(envs) > 1 and batch_problem(envs) is None and isinstance(bases[0].road, FastRoad):
        presimulate(bases, actions)
    try:
        return [env.step(action) for env, action in zip(envs, actions)]
    finally:
        for base in bases:
            base._presimulated = None


def batch_problem(envs: list) -> str | None:
    """Why these envs cannot simulate as one batch, or None: they must be copies of one fast
    env with one frame rate, and no wrapper may change actions on their way to it."""
    bases = [env.unwrapped for env in envs]
    kinds = {type(base) for base in bases}
    if len(kinds) != 1 or not issubclass(kinds.pop(), _FastSimulation):
        names = sorted({base.spec.id if base.spec else type(base).__name__ for base in bases})
        return f"a batch steps copies of one fast env, got {', '.join(names)}"
    if any(_frames(base.config) != _frames(bases[0].config) for base in bases):
        return "a batch's envs must share simulation and policy frequencies"
    for env in envs:
        if transforms_actions(env):
            return f"{env} changes actions on their way to the simulator; it cannot be batched"
    return None


def _frames(config: dict) -> tuple:
    return config["simulation_frequency"], config["policy_frequency"]


def transforms_actions(env: gym.Env) -> bool:
    """Whether a wrapper between the VecEnv and the simulator may change the action."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.ActionWrapper):
            return True
        env = env.env
    return False
