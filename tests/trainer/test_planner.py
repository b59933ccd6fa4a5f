"""The look-ahead planner (trainer/eval/planner.py): its scoring, its ties, and the env it is handed."""

import numpy as np
import pytest

from labels.vocab import FASTER, IDLE, LANE_LEFT, N_ACTIONS
from trainer.envs.factory import make_env
from trainer.eval.metrics import run_episode, run_episodes
from trainer.eval.planner import CRASH_SCORE, DISCOUNT, HORIZON, LookAheadPlanner


class _Scripted:
    """A deep-copyable env whose reward is ``rewards[first action][step]``; ``crash`` ends a branch at a step."""

    def __init__(self, rewards: dict[int, list[float]], crash: dict[int, int] | None = None):
        self.rewards, self.crash, self.first, self.t, self.stepped = rewards, crash or {}, None, 0, 0

    def step(self, action):
        if self.first is None:
            self.first = int(action)
        else:
            assert action == IDLE  # every branch goes on with IDLE
        crashed = self.crash.get(self.first) == self.t
        reward = self.rewards[self.first][self.t]
        self.t += 1
        self.stepped += 1
        return None, reward, crashed, False, {"crashed": crashed}

    def close(self):
        pass


def test_scores_are_discounted_returns_and_a_crash_ends_a_branch_at_minus_five():
    rewards = {a: [1.0] * HORIZON for a in range(N_ACTIONS)}
    rewards[FASTER] = [2.0, 0.0, 0.0, 0.0]
    env = _Scripted(rewards, crash={LANE_LEFT: 1})
    scores = LookAheadPlanner().scores(env)
    full = sum(DISCOUNT ** t for t in range(HORIZON))
    assert scores[IDLE] == pytest.approx(full) and scores[FASTER] == pytest.approx(2.0)
    assert scores[LANE_LEFT] == pytest.approx(1.0 + DISCOUNT * CRASH_SCORE)
    assert env.stepped == 0  # only the copies were stepped
    assert LookAheadPlanner().act_in(env) == IDLE  # 2.0 < 2.952


def test_ties_go_to_the_lowest_action_index():
    env = _Scripted({a: [1.0] * HORIZON for a in range(N_ACTIONS)})
    assert LookAheadPlanner().act_in(env) == 0
    with pytest.raises(TypeError, match="needs the env"):
        LookAheadPlanner().predict(np.zeros((5, 5)))


class _Replay:
    def __init__(self, actions):
        self.actions, self.i = list(actions), 0

    def predict(self, obs, deterministic=True):
        self.i += 1
        return np.int64(self.actions[self.i - 1]), None


def test_planner_episodes_in_a_batch_are_the_episodes_alone_and_planning_leaves_the_env_alone():
    """Two episodes of 3 steps on the fast env: batched or alone the same; replaying its actions gives the same episode."""
    seeds = [10_000, 10_001]
    alone = make_env("highway-fast-v0", 3)
    one_by_one = [run_episode(alone, LookAheadPlanner(), seed, i) for i, seed in enumerate(seeds)]
    batched = run_episodes([make_env("highway-fast-v0", 3) for _ in seeds], LookAheadPlanner(), seeds)
    assert batched == one_by_one
    assert all(r.label_misses is None for r in one_by_one)
    first = one_by_one[0]
    actions = [a for a, n in enumerate(first.action_counts) for _ in range(n)]
    assert len(actions) == first.survival_steps
    # which action came when is not kept; plan again and record the sequence
    planner, env, taken = LookAheadPlanner(), make_env("highway-fast-v0", 3), []
    env.reset(seed=seeds[0])
    done = False
    while not done:
        taken.append(int(planner.act_in(env)))
        _, _, term, trunc, _ = env.step(taken[-1])
        done = term or trunc
    assert run_episode(make_env("highway-fast-v0", 3), _Replay(taken), seeds[0]) == first
