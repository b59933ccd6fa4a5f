"""Guidance wrappers: labels looked up by state key, added to the reward as named terms.

No teacher is ever constructed here. A ``LabelTable`` is loaded from the store once; each
step the wrapper captions the observation the action was taken in, looks its key up, and
adds one term. A miss adds nothing and is counted, unless the table's miss policy is
``nearest`` (``labels/table.py``): then the closest labelled state's label is used and
counted as a *nearest hit*, apart from exact hits. Each wrapper writes its term under
``info["guidance"][name]``, its exact hit under ``info["label_hit"][name]`` and a nearest
hit under ``info["label_nearest"][name]``, so the terms are visible in tests and in the
logger (``guidance/imitation``, ``guidance/shaping``). PRLL's terms apply only inside its
critical-step gate; a lookup outside it is ``info["label_gated"][name]``, neither a
hit nor a miss (``LabelTable.lookup``), even where the store has a label for another method.
``gated_term`` marks them.

The weights have no defaults here: a method's settings are defined once, in
``pipeline/defaults.py``, and ``pipeline/methods.py`` passes them. Example::

    env = ImitationBonus(make_env("highway-fast-v0"), table, total_steps=5000, beta=0.3, alpha=0.2,
                         schedule="linear", final=0.5)
    obs, _ = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(1)
    info["guidance"]["imitation"]  # +beta_t if 1 was the expert action, -beta_t*alpha if not
"""

from __future__ import annotations

from typing import NamedTuple

import gymnasium as gym
import numpy as np

from labels.caption import action as action_captioner
from labels.table import LabelTable


class MissedStep(NamedTuple):
    """The first step of a state key that had no label: what the label stage needs to ask about it later."""

    obs: np.ndarray
    action: int
    reward: float
    terminated: bool
    truncated: bool
    crashed: bool
    speed: float
    episode: int
    step: int


SCHEDULES = ("constant", "linear", "exponential")


def decay(schedule: str, progress: float, final: float) -> float:
    """Weight multiplier at training progress p in [0, 1], going from 1 to ``final``.

    constant: 1 throughout; linear: 1 - (1 - final) * p; exponential: final ** p (geometric).
    ``final`` is the caller's (imitation's default: pipeline/defaults.py ``BETA_FINAL``, chosen on the
    validation seeds). ``progress`` is a wrapper's own env steps over its share of the budget.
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


def _record_args(wrapper: gym.Wrapper, **kwargs) -> None:
    """``RecordConstructorArgs.__init__`` without its deep copy: a table can be large, and every
    training env would copy it. Only the first call per wrapper records (gymnasium's rule)."""
    gym.utils.RecordConstructorArgs.__init__(wrapper, _disable_deepcopy=True, **kwargs)


class LabelGuidance(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Base wrapper: remembers the key of the current observation, adds ``term(key, action)``.

    Subclasses set ``name`` and ``task`` (the LabelTable field they read) and implement
    ``value(row, action)``; ``term`` returns None on a label miss. The labels are per
    meta-action; under ``ContinuousAction`` (SAC) the action is first read as the meta-action
    its caption paraphrases (labels/caption/action.py), so every reward term works on
    either action space.

    Each wrapper records its constructor arguments (``RecordConstructorArgs``, first thing in
    ``__init__``), so ``env.spec`` can build a guided env again (gymnasium's ``check_env``,
    tests/trainer/test_env.py). The table is recorded by reference: no training env copies it.
    """

    name = "guidance"
    task = "expert"
    gated_term = False
    """True for PRLL's terms: they apply only inside the critical-step gate (pipeline/methods.py Term.gated)."""

    def __init__(self, env: gym.Env, table: LabelTable, total_steps: int) -> None:
        _record_args(self, table=table, total_steps=total_steps)  # a no-op after a subclass's
        gym.Wrapper.__init__(self, env)
        self.table = table
        self.total_steps = max(int(total_steps), 1)
        self.steps = 0
        self.hits = 0
        self.nearest = 0
        self.misses = 0
        self.gated = 0
        """Lookups of a gated task outside its gate (LabelTable.lookup): neither hits nor misses."""
        self._key: str | None = None
        self._continuous = isinstance(env.action_space, gym.spaces.Box)
        self._obs = None
        self.missed: dict[str, tuple] = {}
        """State key -> its first step without its own label (a miss or a nearest hit): (obs, action,
        reward, terminated, truncated, crashed, speed, episode, step). The learner's own unlabelled
        states, which labelling rounds label next."""
        self._episode = -1
        self._t = 0

    def value(self, row, action: int) -> float:
        raise NotImplementedError

    def term(self, key: str, action: int, obs=None) -> tuple[float | None, str]:
        """(the term for ``action`` in the state of ``key``, "hit" | "nearest" | "miss" | "gated"); None on a
        miss or outside the gate (see LabelTable.lookup)."""
        row, source = self.table.lookup(self.task, key, obs, self.gated_term)
        return (None if row is None else self.value(row, action)), source

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._key, self._obs = self.table.captioner.key(obs), obs
        self._episode, self._t = self._episode + 1, 0
        return obs, info

    def step(self, action):
        key = self._key
        meta = action_captioner.meta_action(action) if self._continuous else int(action)
        value, source = self.term(key, meta, self._obs)
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.hits += source == "hit"
        self.nearest += source == "nearest"
        self.misses += source == "miss"
        self.gated += source == "gated"
        if source in ("miss", "nearest") and key not in self.missed:  # a nearest hit is still a state without a label
            self.missed[key] = MissedStep(self._obs, meta, float(reward), terminated, truncated,
                                          bool(info.get("crashed", False)), float(info.get("speed", 0.0)),
                                          self._episode, self._t)
        self.steps += 1
        self._t += 1
        info.setdefault("guidance", {})[self.name] = 0.0 if value is None else value
        info.setdefault("label_hit", {})[self.name] = source == "hit"
        info.setdefault("label_nearest", {})[self.name] = source == "nearest"
        info.setdefault("label_gated", {})[self.name] = source == "gated"
        info["state_key"] = key
        self._key, self._obs = self.table.captioner.key(obs), obs
        return obs, reward + (0.0 if value is None else value), terminated, truncated, info


class ImitationBonus(LabelGuidance):
    """LLM-PPO Driver eq. 1: ``r + beta_t * 1[a = a*] - beta_t * alpha * 1[a != a*]``."""

    name = "imitation"
    task = "expert"

    def __init__(self, env, table, total_steps, beta: float, alpha: float, schedule: str, final: float):
        _record_args(self, table=table, total_steps=total_steps, beta=beta, alpha=alpha, schedule=schedule, final=final)
        super().__init__(env, table, total_steps)
        decay(schedule, 0.0, final)  # fail now on a bad schedule, not at the first step
        self.beta, self.alpha, self.schedule, self.final = beta, alpha, schedule, final

    def beta_t(self) -> float:
        return self.beta * decay(self.schedule, self.steps / self.total_steps, self.final)

    def value(self, expert, action):
        beta = self.beta_t()
        return beta if action == expert else -beta * self.alpha


class CriticShaping(LabelGuidance):
    """LLM-PPO Driver eq. 2: ``r + gamma * score(s, a)`` with the teacher's score in [-1, 1]."""

    name = "shaping"
    task = "critic"

    def __init__(self, env, table, total_steps, gamma: float):
        _record_args(self, table=table, total_steps=total_steps, gamma=gamma)
        super().__init__(env, table, total_steps)
        self.gamma = gamma

    def value(self, scores, action):
        return self.gamma * float(scores[action])


class PreferenceReward(LabelGuidance):
    """PRLL eq. 8-10: ``r + sigma * 1[verdict(s, a) = yes]`` for the chosen preference."""

    name = "preference"
    task = "preferences"
    gated_term = True

    def __init__(self, env, table: LabelTable, total_steps: int, sigma: float) -> None:
        _record_args(self, table=table, total_steps=total_steps, sigma=sigma)
        super().__init__(env, table, total_steps)
        if not 0.0 <= sigma <= 1.0:
            raise ValueError("sigma must be in [0, 1]")
        self.sigma = sigma

    def value(self, verdicts, action):
        return self.sigma * float(verdicts[action])


class SimilarityReward(LabelGuidance):
    """ELLM (Du et al. 2023), PRLL's baseline: reward for doing what the LLM suggested, as published.

    The step's reward is ``weight * max cos(action sentence, g)`` over the state's suggestions g whose
    cosine exceeds ``threshold`` and that were not achieved earlier in the episode; the closest such g
    then counts as achieved until the episode ends (the authors' ``novelty_bonus``), and a step with no
    such g pays 0. As in the authors' default, the "caption of what the agent did" is the action's own
    sentence, and suggestions are asked at every state (``llmppo label --for ellm``); unlike them, the
    term adds to the env reward instead of replacing it (their pretraining has no task reward).
    """

    name = "ellm"
    task = "suggestions"

    def __init__(self, env, table: LabelTable, total_steps: int, weight: float, threshold: float) -> None:
        _record_args(self, table=table, total_steps=total_steps, weight=weight, threshold=threshold)
        super().__init__(env, table, total_steps)
        self.weight, self.threshold = weight, threshold
        self.achieved: set[str] = set()
        """The suggestions achieved in this episode: each pays once."""

    def reset(self, **kwargs):
        self.achieved = set()
        return super().reset(**kwargs)

    def value(self, row, action):
        texts, cosines = row
        best, goal = 0.0, None
        for text, cos in zip(texts, cosines[:, action]):
            if cos > self.threshold and cos > best and text not in self.achieved:
                best, goal = float(cos), text
        if goal is not None:
            self.achieved.add(goal)
        return self.weight * best
