"""Policies other than PPO models, with SB3's ``predict`` signature so evaluation treats all alike.

Reference policies are evaluated on the same seeds as every trained policy, every time, so
that a table never shows a trained driver without what trivial drivers score beside it
(always SLOWER never crashes: SR alone cannot tell it from a good driver).
"""

from __future__ import annotations

import numpy as np

from labels.caption.scene import Captioner, coarse_slots
from labels.teachers.rules import RulesTeacher
from labels.vocab import IDLE, N_ACTIONS, SLOWER


class ConstantPolicy:
    """Always the same action (always-SLOWER, always-IDLE)."""

    def __init__(self, action: int) -> None:
        self.action = np.int64(action)

    def predict(self, obs, deterministic: bool = True):
        return self.action, None


class RandomPolicy:
    """Uniformly random actions from its own generator, re-seeded with each episode's seed.

    highway-env rebuilds its action space on ``reset()``, so ``action_space.seed()`` would be
    lost; our own ``default_rng`` makes the episode repeatable in any process.
    """

    def __init__(self) -> None:
        self.rng = np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def predict(self, obs, deterministic: bool = True):
        return np.int64(self.rng.integers(N_ACTIONS)), None


class RulesPolicy:
    """The rules teacher on every state: caption the state, take the rules' action for it.

    The rules are a pure function of the caption, so on a state whose key has a stored
    ``expert_actions`` row this is that label (tests/trainer/test_policies.py checks it against
    the store); unlike ``LabelPolicy`` over those labels it never misses, so it is the rules
    teacher with labels on every state (``teacher:rules``), not what following its stored labels
    gives (``teacher:rules@labels``, pipeline/stages/evaluate.py).
    """

    def __init__(self, captioner: Captioner) -> None:
        self.captioner = captioner
        self.teacher = RulesTeacher()

    def predict(self, obs: np.ndarray, deterministic: bool = True):
        return np.int64(self.teacher.act(coarse_slots(self.captioner.features(obs)))), None


class LabelPolicy:
    """Any teacher followed through its stored expert labels; a key without one gets IDLE.

    For teachers that cannot run at evaluation time (an LLM server), and for the rules teacher
    via its labels. Misses are counted (``misses``, running); ``follows_labels`` tells
    trainer/eval/metrics.py to record each episode's count of them (``label_misses``).
    """

    follows_labels = True

    def __init__(self, captioner: Captioner, expert: dict[str, int], miss_action: int = IDLE) -> None:
        self.captioner, self.expert, self.miss_action = captioner, expert, miss_action
        self.hits = self.misses = 0

    def predict(self, obs: np.ndarray, deterministic: bool = True):
        action = self.expert.get(self.captioner.key(obs))
        self.hits += action is not None
        self.misses += action is None
        return np.int64(self.miss_action if action is None else action), None


REFERENCE_POLICIES = {
    "always-slower": lambda: ConstantPolicy(SLOWER),
    "always-idle": lambda: ConstantPolicy(IDLE),
    "random": RandomPolicy,
}
"""Name -> factory of the trivial drivers shown beside every evaluation."""
