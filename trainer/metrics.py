"""The paper's metrics: survival steps (SS_min, SS_mean) and success rate (SR%)."""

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


def summarize(results: list[EpisodeResult]) -> dict:
    """SS_min, SS_mean, SR% (episodes without a crash), mean speed."""
    steps = np.array([r.survival_steps for r in results])
    return {
        "episodes": len(results),
        "ss_min": int(steps.min()),
        "ss_mean": float(steps.mean()),
        "sr": 100.0 * float(np.mean([not r.crashed for r in results])),
        "mean_speed": float(np.mean([r.mean_speed for r in results])),
    }
