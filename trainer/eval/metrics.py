"""One evaluation episode with what the paper measures (survival steps, crash) and what a
braking policy cannot game (env return, speed, distance, action mix); the aggregation is
SQL over the pipeline's ``evaluations`` table."""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from labels.caption.action import meta_action
from labels.vocab import N_ACTIONS
from trainer.envs.batched import step_envs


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
    label_misses: int | None = None
    """Steps at which a policy that follows labels (``follows_labels``) found none for the state and
    took its miss action; None for a policy that follows no labels."""

    def row(self) -> dict:
        """The ``evaluations`` columns this episode fills, but for its action counts (``action_counts``)."""

        return {"episode": self.episode, "seed": self.seed, "survival_steps": self.survival_steps,
                "crashed": self.crashed, "mean_speed": self.mean_speed, "total_reward": self.total_reward,
                "distance": self.distance, "label_misses": self.label_misses}


class _Episode:
    """What one episode accumulates, step by step.

    Two kinds of policy declare more than ``predict``: one with ``needs_env`` (the look-ahead
    planner, trainer/eval/planner.py) is given the env of this episode, ``act_in(env)``, in place
    of the observation; one with ``follows_labels`` keeps a running ``misses`` count, and what it
    grows by during this episode's own decisions is this episode's ``label_misses``, also when
    one policy object drives several episodes in a batch (its decisions are made one at a time).
    """

    def __init__(self, env, policy, seed: int, episode: int):
        self.env, self.seed, self.episode = env, seed, episode
        self.obs, _ = env.reset(seed=seed)
        self.policy = policy
        if hasattr(policy, "reset"):  # a reference policy with random numbers of its own: each episode
            self.policy = copy.deepcopy(policy)  # draws from its own copy, started afresh, so episodes
            self.policy.reset(seed)  # that run side by side draw what they draw alone
        self.start_x = float(env.unwrapped.vehicle.position[0])
        self.steps, self.crashed, self.speeds, self.total = 0, False, [], 0.0
        self.counts = [0] * N_ACTIONS
        self.needs_env = bool(getattr(self.policy, "needs_env", False))
        self.misses = 0 if getattr(self.policy, "follows_labels", False) else None

    def act(self, deterministic: bool):
        before = self.policy.misses if self.misses is not None else 0
        if self.needs_env:
            action = self.policy.act_in(self.env)
        else:
            action, _ = self.policy.predict(self.obs, deterministic=deterministic)
        if self.misses is not None:
            self.misses += self.policy.misses - before
        if np.size(action) > 1:  # ContinuousAction (SAC): step with the array itself
            self.counts[meta_action(action)] += 1
        else:
            action = int(action)
            self.counts[action] += 1
        return action

    def record(self, step: tuple) -> bool:
        """Take one step's result; True once the episode has ended."""
        self.obs, reward, terminated, truncated, info = step
        self.steps += 1
        self.total += float(reward)
        self.speeds.append(float(info.get("speed", 0.0)))
        self.crashed = self.crashed or bool(info.get("crashed", False))
        return terminated or truncated

    def result(self) -> EpisodeResult:
        distance = float(self.env.unwrapped.vehicle.position[0]) - self.start_x
        return EpisodeResult(self.episode, self.seed, self.steps, self.crashed, float(np.mean(self.speeds)), self.total,
                             distance, tuple(self.counts), self.misses)


def run_episode(env, policy, seed: int, episode: int = 0, deterministic: bool = True) -> EpisodeResult:
    """Run one episode with ``policy.predict`` (``policy.act_in(env)`` for a policy that ``needs_env``)
    and record what the paper measures and more."""
    run = _Episode(env, policy, seed, episode)
    while not run.record(env.step(run.act(deterministic))):
        pass
    return run.result()


EVAL_BATCH = 50
"""Evaluation episodes run at once (their frames one batch on the fast simulator): a whole
50-episode evaluation, or a learning-curve point."""


def batch_size(episodes: int) -> int:
    """How many envs ``run_episodes`` uses for ``episodes`` episodes: up to ``EVAL_BATCH``."""
    return max(1, min(episodes, EVAL_BATCH))


def run_episodes(envs: list, policy, seeds: list[int], deterministic: bool = True) -> list[EpisodeResult]:
    """``run_episode`` for every seed (episode i has seeds[i]), on as many envs at once as
    ``envs`` holds: their frames step as one batch (trainer/envs/batched.py ``step_envs``),
    the policy still sees one observation at a time (or, if it ``needs_env``, its episode's env,
    between the batch's steps), so every episode is the one it is alone."""
    if len(envs) == 1:
        return [run_episode(envs[0], policy, seed, i, deterministic) for i, seed in enumerate(seeds)]

    queue = list(enumerate(seeds))
    running = [_Episode(env, policy, seed, i) for env, (i, seed) in zip(envs, queue)]
    queue = queue[len(running):]
    results = []
    while running:
        actions = [run.act(deterministic) for run in running]
        steps = step_envs([run.env for run in running], actions)
        still = []
        for run, step in zip(running, steps):
            if not run.record(step):
                still.append(run)
                continue
            results.append(run.result())
            if queue:
                i, seed = queue.pop(0)
                still.append(_Episode(run.env, policy, seed, i))
        running = still
    return sorted(results, key=lambda r: r.episode)
