"""Record trajectories under either simulator and compare them, step by step.

Used by the equivalence tests (tests/trainer/test_fast_sim.py) and the long check and
speed benchmark (benchmarks/sim_speed.py), so "the same trajectory" means one thing.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from labels.vocab import N_ACTIONS
from trainer.envs.factory import EPISODE_STEPS, make_env


@dataclass
class Trajectory:
    """What an agent sees of a run: every observation, reward, end flag and crash flag."""

    observations: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    terminated: list[bool] = field(default_factory=list)
    truncated: list[bool] = field(default_factory=list)
    crashed: list[bool] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)
    episodes: int = 0
    seconds: float = 0.0  # time spent in reset() and step() only


def fixed_actions(seed: int, steps: int) -> list[int]:
    """A reproducible action sequence: random meta-actions, biased to FASTER to provoke crashes."""
    rng = np.random.default_rng(seed)
    return rng.choice(N_ACTIONS, size=steps, p=[0.15, 0.2, 0.15, 0.35, 0.15]).tolist()


def cautious_policy(obs: np.ndarray) -> int:
    """A closed-loop stand-in for a trained policy that survives most full episodes: SLOWER
    when a vehicle is close ahead in the ego's lane, IDLE otherwise (an observation-driven
    rule, so the action sequence depends on the simulated states)."""
    others = obs[1:]  # rows relative to the ego: presence, x, y, vx, vy
    ahead = (others[:, 0] > 0) & (others[:, 1] > 0) & (others[:, 1] < 0.15) & (np.abs(others[:, 2]) < 0.1)
    return 4 if ahead.any() else 1


def record_policy(env_id: str, sim: str, seed: int, policy, max_steps: int = EPISODE_STEPS) -> Trajectory:
    """One episode from ``reset(seed=seed)`` driven by ``policy(obs) -> action``, to its end."""
    env = make_env(env_id, max_steps, sim=sim)
    traj = Trajectory()
    started = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    traj.seconds += time.perf_counter() - started
    traj.observations.append(obs)
    done = False
    while not done:
        action = int(policy(obs))
        started = time.perf_counter()
        obs, reward, terminated, truncated, info = env.step(action)
        traj.seconds += time.perf_counter() - started
        traj.observations.append(obs)
        traj.actions.append(action)
        traj.rewards.append(float(reward))
        traj.terminated.append(bool(terminated))
        traj.truncated.append(bool(truncated))
        traj.crashed.append(bool(info["crashed"]))
        done = terminated or truncated
    traj.episodes = 1
    env.close()
    return traj


def sb3_policy(model):
    """``policy(obs)`` for an SB3 model: its deterministic action."""
    return lambda obs: int(model.predict(obs, deterministic=True)[0])


def record(
    env_id: str, sim: str, seed: int, actions: list[int], max_steps: int = EPISODE_STEPS, episodes: int | None = None
) -> Trajectory:
    """Play ``actions`` from ``reset(seed=seed)``; after an episode ends, reset with the next seed.

    With ``episodes``, stop once that many episodes have ended.
    """
    env = make_env(env_id, max_steps, sim=sim)
    traj = Trajectory()
    started = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    traj.seconds += time.perf_counter() - started
    traj.observations.append(obs)
    for action in actions:
        started = time.perf_counter()
        obs, reward, terminated, truncated, info = env.step(action)
        traj.seconds += time.perf_counter() - started
        traj.observations.append(obs)
        traj.rewards.append(float(reward))
        traj.terminated.append(bool(terminated))
        traj.truncated.append(bool(truncated))
        traj.crashed.append(bool(info["crashed"]))
        if terminated or truncated:
            traj.episodes += 1
            if episodes is not None and traj.episodes >= episodes:
                break
            started = time.perf_counter()
            obs, _ = env.reset(seed=seed + 1000 * traj.episodes)
            traj.seconds += time.perf_counter() - started
            traj.observations.append(obs)
    env.close()
    return traj


def first_difference(a: Trajectory, b: Trajectory) -> str | None:
    """None if the two trajectories are identical bit for bit, else where they first differ."""
    if len(a.observations) != len(b.observations):
        return f"{len(a.observations)} vs {len(b.observations)} observations (episodes ended at different steps)"
    for i, (x, y) in enumerate(zip(a.observations, b.observations)):
        if x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
            return f"observation {i} differs (max abs diff {np.max(np.abs(x.astype(float) - y.astype(float)))})"
    for name in ("actions", "rewards", "terminated", "truncated", "crashed"):
        xs, ys = getattr(a, name), getattr(b, name)
        for i, (x, y) in enumerate(zip(xs, ys)):
            if x != y or (isinstance(x, float) and np.float64(x).tobytes() != np.float64(y).tobytes()):
                return f"{name}[{i}] differs: {x!r} vs {y!r}"
    return None
