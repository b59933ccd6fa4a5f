"""One evaluation episode with what the paper measures (survival steps, crash); the
SS_min / SS_mean / SR% aggregation is SQL over ``evaluations`` (LabelStore.evaluation_summary)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class EpisodeResult:
    episode: int
    seed: int
    survival_steps: int
    crashed: bool
    mean_speed: float
    total_reward: float


def run_episode(env, policy, seed: int, episode: int = 0, deterministic: bool = True) -> EpisodeResult:
    """Run one episode with ``policy.predict`` and record what the paper measures."""
    obs, _ = env.reset(seed=seed)
    steps, crashed, speeds, total = 0, False, [], 0.0
    done = False
    while not done:
        action, _ = policy.predict(obs, deterministic=deterministic)
        obs, reward, terminated, truncated, info = env.step(int(action))
        steps += 1
        total += float(reward)
        speeds.append(float(info.get("speed", 0.0)))
        crashed = crashed or bool(info.get("crashed", False))
        done = terminated or truncated
    return EpisodeResult(episode, seed, steps, crashed, float(np.mean(speeds)), total)
