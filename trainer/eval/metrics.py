"""One evaluation episode with what the paper measures (survival steps, crash) and what a
braking policy cannot game (env return, speed, distance, action mix); the aggregation is
SQL over ``evaluations`` (LabelStore.evaluation_summary)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labels.caption.action import meta_action
from labels.vocab import N_ACTIONS


@dataclass(frozen=True)
class EpisodeResult:
    episode: int
    seed: int
    survival_steps: int
    crashed: bool
    mean_speed: float
    total_reward: float
    """The env's own return: highway-env's reward, no guidance term (evaluation envs are unwrapped)."""
    distance: float
    """Metres the ego travelled along the road (x); always-SLOWER survives but covers little ground."""
    action_counts: tuple[int, ...]
    """How often each of the five actions was taken (labels/vocab.py order); a continuous
    action counts as the meta-action its caption reads as (labels/caption/action.py)."""

    def row(self) -> dict:
        """The ``evaluations`` columns this episode fills."""
        from labels.store import ACTION_COUNT_COLUMNS

        return {"episode": self.episode, "seed": self.seed, "survival_steps": self.survival_steps,
                "crashed": self.crashed, "mean_speed": self.mean_speed, "total_reward": self.total_reward,
                "distance": self.distance, **dict(zip(ACTION_COUNT_COLUMNS, self.action_counts))}


def run_episode(env, policy, seed: int, episode: int = 0, deterministic: bool = True) -> EpisodeResult:
    """Run one episode with ``policy.predict`` and record what the paper measures and more."""
    obs, _ = env.reset(seed=seed)
    if hasattr(policy, "reset"):
        policy.reset(seed)  # reference policies with their own random numbers start afresh
    start_x = float(env.unwrapped.vehicle.position[0])
    steps, crashed, speeds, total = 0, False, [], 0.0
    counts = [0] * N_ACTIONS
    done = False
    while not done:
        action, _ = policy.predict(obs, deterministic=deterministic)
        if np.size(action) > 1:  # ContinuousAction (SAC): step with the array itself
            counts[meta_action(action)] += 1
        else:
            action = int(action)
            counts[action] += 1
        obs, reward, terminated, truncated, info = env.step(action)
        steps += 1
        total += float(reward)
        speeds.append(float(info.get("speed", 0.0)))
        crashed = crashed or bool(info.get("crashed", False))
        done = terminated or truncated
    distance = float(env.unwrapped.vehicle.position[0]) - start_x
    return EpisodeResult(episode, seed, steps, crashed, float(np.mean(speeds)), total, distance, tuple(counts))
