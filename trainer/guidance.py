"""Guidance wrappers: labels looked up by state key, added to the reward as named terms.

No teacher is ever constructed here. A ``LabelTable`` is loaded from the store once; each
step the wrapper captions the observation the action was taken in, looks its key up, and
adds one term. A miss adds nothing and is counted. Each wrapper writes its term under
``info["guidance"][name]`` and its hit under ``info["label_hit"][name]``, so the terms are
visible in tests and in the logger (``guidance/imitation``, ``guidance/shaping``).

Example::

    env = ImitationBonus(make_env("highway-fast-v0"), table, total_steps=5000)
    obs, _ = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(1)
    info["guidance"]["imitation"]  # +beta_t if 1 was the expert action, -beta_t*alpha if not
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from labels import action_captioner
from labels.captioner import Captioner

SCHEDULES = ("constant", "linear", "exponential")


def decay(schedule: str, progress: float, final: float = 0.5) -> float:
    """Weight multiplier at training progress p in [0, 1], going from 1 to ``final``.

    constant: 1 throughout; linear: 1 - (1 - final) * p; exponential: final ** p (geometric).
    Decaying to 0 undid most of the imitation at our small budgets (SR 40% against 62%
    with a constant beta at 6000 steps, see the README), hence the default floor of 0.5.
    """
    p = min(max(progress, 0.0), 1.0)
    if not 0.0 <= final <= 1.0:
        raise ValueError(f"the final decay ratio must be in [0, 1], got {final}")
    if schedule == "constant":
        return 1.0
    if schedule == "linear":
        return 1.0 - (1.0 - final) * p
    if schedule == "exponential":
        return final**p if final > 0 else (1.0 if p == 0 else 0.0)
    raise ValueError(f"unknown schedule {schedule!r}; use one of {SCHEDULES}")


@dataclass
class LabelTable:
    """The labels of one teacher, in memory: expert action and critic scores per state key."""

    captioner: Captioner
    expert: dict[str, int] = field(default_factory=dict)
    critic: dict[str, np.ndarray] = field(default_factory=dict)
    similarity: dict[str, np.ndarray] = field(default_factory=dict)
    """PRLL: T(s, .) per key, the max cosine of each action's sentence to the suggestions."""
    verdicts: dict[str, np.ndarray] = field(default_factory=dict)
    """PRLL: yes/no per action under one preference."""
    digest: str = ""


class LabelGuidance(gym.Wrapper):
    """Base wrapper: remembers the key of the current observation, adds ``term(key, action)``.

    Subclasses set ``name`` and implement ``term``; it returns None on a label miss. The
    labels are per meta-action; under ``ContinuousAction`` (SAC) the action is first read as
    the meta-action its caption paraphrases (labels/action_captioner.py), so every reward
    term works on either action space.
    """

    name = "guidance"

    def __init__(self, env: gym.Env, table: LabelTable, total_steps: int) -> None:
        super().__init__(env)
        self.table = table
        self.total_steps = max(int(total_steps), 1)
        self.steps = 0
        self.hits = 0
        self.misses = 0
        self._key: str | None = None
        self._continuous = isinstance(env.action_space, gym.spaces.Box)

    def term(self, key: str, action: int) -> float | None:
        raise NotImplementedError

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._key = self.table.captioner.key(obs)
        return obs, info

    def step(self, action):
        key = self._key
        obs, reward, terminated, truncated, info = self.env.step(action)
        value = self.term(key, action_captioner.meta_action(action) if self._continuous else int(action))
        hit = value is not None
        self.hits += hit
        self.misses += not hit
        self.steps += 1
        info.setdefault("guidance", {})[self.name] = value if hit else 0.0
        info.setdefault("label_hit", {})[self.name] = hit
        info["state_key"] = key
        self._key = self.table.captioner.key(obs)
        return obs, reward + (value if hit else 0.0), terminated, truncated, info


class ImitationBonus(LabelGuidance):
    """LLM-PPO Driver eq. 1: ``r + beta_t * 1[a = a*] - beta_t * alpha * 1[a != a*]``."""

    name = "imitation"

    def __init__(self, env, table, total_steps, beta: float = 0.3, alpha: float = 0.2, schedule: str = "linear",
                 final: float = 0.5):
        super().__init__(env, table, total_steps)
        decay(schedule, 0.0, final)  # fail now on a bad schedule, not at the first step
        self.beta, self.alpha, self.schedule, self.final = beta, alpha, schedule, final

    def beta_t(self) -> float:
        return self.beta * decay(self.schedule, self.steps / self.total_steps, self.final)

    def term(self, key, action):
        expert = self.table.expert.get(key)
        if expert is None:
            return None
        beta = self.beta_t()
        return beta if action == expert else -beta * self.alpha


class CriticShaping(LabelGuidance):
    """LLM-PPO Driver eq. 2: ``r + gamma * score(s, a)`` with the teacher's score in [-1, 1]."""

    name = "shaping"

    def __init__(self, env, table, total_steps, gamma: float = 0.3):
        super().__init__(env, table, total_steps)
        self.gamma = gamma

    def term(self, key, action):
        scores = self.table.critic.get(key)
        if scores is None:
            return None
        return self.gamma * float(scores[action])


class PreferenceReward(LabelGuidance):
    """PRLL eq. 8-10: ``r + sigma * 1[verdict(s, a) = yes]`` for the chosen preference."""

    name = "preference"

    def __init__(self, env, table: LabelTable, total_steps: int, sigma: float = 0.5) -> None:
        super().__init__(env, table, total_steps)
        if not 0.0 <= sigma <= 1.0:
            raise ValueError("sigma must be in [0, 1]")
        self.sigma = sigma

    def term(self, key, action):
        verdicts = self.table.verdicts.get(key)
        if verdicts is None:
            return None
        return self.sigma * float(verdicts[action])


class SimilarityReward(LabelGuidance):
    """ELLM (Du et al. 2023), PRLL's baseline: ``r + weight * T(s, a)`` at every labelled step.

    ELLM rewards the agent for doing what the LLM suggested, by the similarity of the caption
    of what it did to the closest suggestion. Here that is exactly the stored
    ``action_similarity`` row (max cosine of the action's sentence to the k suggestions), so
    ELLM reads the same labels as PRLL's regulariser and asks nothing new. ELLM's own
    similarity threshold is left out: T enters as it is stored, like PRLL's T.
    """

    name = "ellm"

    def __init__(self, env, table: LabelTable, total_steps: int, weight: float = 1.0) -> None:
        super().__init__(env, table, total_steps)
        self.weight = weight

    def term(self, key, action):
        row = self.table.similarity.get(key)
        if row is None:
            return None
        return self.weight * float(row[action])
