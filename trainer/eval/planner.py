"""A look-ahead planner: the ceiling beside the reference drivers (``ref:planner``).

At each decision it deep-copies the env and tries each of the five actions followed by IDLE,
``HORIZON`` steps in all, scoring each branch by the discounted sum of the env's own rewards
(``DISCOUNT`` per step); a crash scores ``CRASH_SCORE`` in place of that step's reward and ends
the branch. It takes the best action, the lowest action index on a tie, so it is deterministic.
It reads the simulator, not only the observation: it declares ``needs_env`` and
trainer/eval/metrics.py hands it the env of its episode (``act_in``), also in a batch.

Measured before it was part of the project (design notes): SR 100%, env return 26.87, 26.8 m/s
on highway-v0 over 20 of the evaluation seeds 10000+i, at about 0.65 s a decision on the fast
core. 50 episodes take minutes, so evaluate runs it only on request
(``llmppo evaluate --policy ref:planner``, pipeline/stages/evaluate.py ``PLANNER_POLICY``).
"""

from __future__ import annotations

import copy

import numpy as np

from labels.vocab import IDLE, N_ACTIONS

PLANNER_VERSION = 1
"""Bump it when the planner's search or constants change: its evaluation run id comes from ``PLANNER_IDENTITY``."""
HORIZON = 4
"""Steps a branch looks ahead: its first action, then IDLE."""
DISCOUNT = 0.8
CRASH_SCORE = -5.0
PLANNER_IDENTITY = f"planner:{PLANNER_VERSION}"


class LookAheadPlanner:
    """Deep-copy the env, try each action then IDLE for ``horizon`` steps, take the best-scoring one."""

    needs_env = True
    """Tells trainer/eval/metrics.py to call ``act_in(env)`` with the episode's env instead of ``predict(obs)``."""

    def __init__(self, horizon: int = HORIZON, discount: float = DISCOUNT, crash_score: float = CRASH_SCORE,
                 actions: int = N_ACTIONS, then: int = IDLE) -> None:
        self.horizon, self.discount, self.crash_score = horizon, discount, crash_score
        self.actions, self.then = actions, then

    def score(self, env, action: int) -> float:
        """The discounted return of ``action`` then ``then`` for up to ``horizon`` steps, on a copy of ``env``."""
        branch = copy.deepcopy(env)
        total, weight = 0.0, 1.0
        for t in range(self.horizon):
            _, reward, terminated, truncated, info = branch.step(action if t == 0 else self.then)
            if info.get("crashed", False):
                total += weight * self.crash_score
                break
            total += weight * float(reward)
            if terminated or truncated:
                break
            weight *= self.discount
        branch.close()
        return total

    def scores(self, env) -> list[float]:
        return [self.score(env, a) for a in range(self.actions)]

    def act_in(self, env) -> np.int64:
        """The action to take in ``env`` now; ``env`` itself is not stepped."""
        scores = self.scores(env)
        return np.int64(scores.index(max(scores)))  # index() finds the first maximum: the lowest action on a tie

    def predict(self, obs, deterministic: bool = True):
        raise TypeError("the look-ahead planner needs the env, not only the observation: run it with "
                        "trainer/eval/metrics.py run_episode or run_episodes, which call act_in(env)")
