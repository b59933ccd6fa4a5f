import numpy as np
import pytest

from labels.caption.scene import Captioner
from labels.table import LabelTable
from trainer.envs.factory import make_env
from trainer.guidance.wrappers import CriticShaping, ImitationBonus, PreferenceReward, SimilarityReward, decay

ACTIONS = [3, 1, 0, 4, 2, 1, 1, 3, 2, 0]
IMITATION = {"beta": 0.3, "alpha": 0.2, "schedule": "linear", "final": 0.5}


def plain_rewards(seed=3):
    env = make_env("highway-fast-v0")
    env.reset(seed=seed)
    out = []
    for a in ACTIONS:
        _, r, term, trunc, _ = env.step(a)
        out.append(r)
        if term or trunc:
            break
    return out


def keys_along(seed=3):
    env, cap = make_env("highway-fast-v0"), Captioner()
    obs, _ = env.reset(seed=seed)
    keys = []
    for a in ACTIONS:
        keys.append(cap.key(obs))
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            break
    return keys


def test_shaping_arithmetic():
    keys = keys_along()
    scores = {k: np.array([-1.0, -0.5, 0.0, 0.5, 1.0], dtype=np.float32) for k in keys[::2]}  # every other key known
    env = CriticShaping(make_env("highway-fast-v0"), LabelTable(Captioner(), critic=scores), total_steps=100, gamma=0.3)
    env.reset(seed=3)
    base = plain_rewards()
    for i, (a, r0) in enumerate(zip(ACTIONS, base)):
        _, r, _, _, info = env.step(a)
        hit = keys[i] in scores
        expected = 0.3 * scores[keys[i]][a] if hit else 0.0
        assert info["state_key"] == keys[i]
        assert info["label_hit"]["shaping"] is hit
        assert info["guidance"]["shaping"] == pytest.approx(expected)
        assert r == pytest.approx(r0 + expected)
    assert env.hits == len([k for k in keys if k in scores]) and env.hits + env.misses == len(base)


def test_imitation_bonus_and_linear_decay():
    keys = keys_along()
    expert = {k: 1 for k in keys}  # the expert always says IDLE
    env = ImitationBonus(make_env("highway-fast-v0"), LabelTable(Captioner(), expert=expert), total_steps=10,
                         beta=0.3, alpha=0.2, schedule="linear", final=0.0)
    env.reset(seed=3)
    for i, a in enumerate(ACTIONS[: len(keys)]):
        beta_t = 0.3 * (1 - i / 10)
        _, _, _, _, info = env.step(a)
        assert info["guidance"]["imitation"] == pytest.approx(beta_t if a == 1 else -beta_t * 0.2)


def test_a_miss_adds_nothing_and_is_counted():
    env = ImitationBonus(make_env("highway-fast-v0"), LabelTable(Captioner()), total_steps=10, **IMITATION)
    env.reset(seed=3)
    base = plain_rewards()
    for a, r0 in zip(ACTIONS, base):
        _, r, _, _, info = env.step(a)
        assert r == r0 and info["guidance"]["imitation"] == 0.0 and info["label_hit"]["imitation"] is False
    assert env.misses == len(base) and env.hits == 0


@pytest.mark.parametrize("schedule,p,final,expected", [
    ("constant", 0.7, 0.5, 1.0), ("linear", 0.25, 0.0, 0.75), ("linear", 2.0, 0.0, 0.0), ("linear", 1.0, 0.5, 0.5),
    ("linear", 0.5, 0.5, 0.75), ("exponential", 0.0, 0.5, 1.0), ("exponential", 1.0, 0.5, 0.5),
    ("exponential", 0.5, 0.25, 0.5)], ids=lambda v: str(v))
def test_decay(schedule, p, final, expected):
    assert decay(schedule, p, final) == pytest.approx(expected)


def test_unknown_schedule_fails_at_construction():
    with pytest.raises(ValueError, match="schedule"):
        ImitationBonus(make_env("highway-fast-v0"), LabelTable(Captioner()), 10, **(IMITATION | {"schedule": "cosine"}))


def test_preference_reward_arithmetic():
    env, cap = make_env("highway-fast-v0"), Captioner()
    obs, _ = env.reset(seed=1)
    verdicts = {cap.key(obs): np.array([False, True, False, False, True])}
    wrapped = PreferenceReward(make_env("highway-fast-v0"), LabelTable(cap, preferences=verdicts), 10, sigma=0.5)
    wrapped.reset(seed=1)
    _, r0, *_ = env.step(1)
    _, r, _, _, info = wrapped.step(1)
    assert info["guidance"]["preference"] == 0.5 and r == pytest.approx(r0 + 0.5)
    with pytest.raises(ValueError):
        PreferenceReward(make_env("highway-fast-v0"), LabelTable(cap), 10, sigma=2.0)


def ellm_row(cos_by_goal: dict[str, float]) -> tuple[tuple[str, ...], np.ndarray]:
    """Suggestions whose cosine is the same for every action (the test reads one action at a time)."""
    texts = tuple(cos_by_goal)
    return texts, np.array([[cos_by_goal[t]] * 5 for t in texts], dtype=np.float32)


def test_ellm_pays_the_closest_new_suggestion_above_the_threshold_once_per_episode():
    """Du et al.'s reward: max cosine over the suggestions above the threshold not achieved yet this
    episode; the closest one is then achieved; a reset forgets. Nothing on a miss (counted)."""
    keys = keys_along()
    assert len(set(keys)) >= 3
    both = ellm_row({"keep lane": 0.9, "slow down": 0.7, "turn left": 0.3})
    table = LabelTable(Captioner(), suggestions={k: both for k in keys[:-1]})
    env = SimilarityReward(make_env("highway-fast-v0"), table, total_steps=100, weight=2.0, threshold=0.5)
    env.reset(seed=3)
    base = plain_rewards()
    # 0.9 (keep lane), then 0.7 (slow down), then nothing: 0.3 is under the threshold
    expected = [2.0 * 0.9, 2.0 * 0.7] + [0.0] * (len(keys) - 3) + [0.0]
    for i, (a, r0) in enumerate(zip(ACTIONS, base)):
        _, r, _, _, info = env.step(a)
        assert info["guidance"]["ellm"] == pytest.approx(expected[i]), i
        assert r == pytest.approx(r0 + expected[i])
        assert info["label_hit"]["ellm"] is (i < len(keys) - 1)
    assert env.achieved == {"keep lane", "slow down"}
    assert env.hits == len(keys) - 1 and env.misses == 1 and env.gated == 0
    env.reset(seed=3)
    _, _, _, _, info = env.step(ACTIONS[0])
    assert info["guidance"]["ellm"] == pytest.approx(1.8)  # a new episode pays again


def test_ellm_reads_the_column_of_the_action_taken():
    keys = keys_along()
    texts = ("keep lane", "slow down")
    cos = np.array([[0.1, 0.6, 0.2, 0.3, 0.4], [0.2, 0.3, 0.4, 0.5, 0.95]], dtype=np.float32)
    env = SimilarityReward(make_env("highway-fast-v0"), LabelTable(Captioner(), suggestions={keys[0]: (texts, cos)}),
                           total_steps=100, weight=1.0, threshold=0.5)
    env.reset(seed=3)
    _, _, _, _, info = env.step(ACTIONS[0])  # action 3: 0.3 and 0.5 are not above 0.5
    assert info["guidance"]["ellm"] == 0.0 and env.achieved == set()


def test_ellm_reads_a_continuous_action_as_its_captioned_meta_action():
    from labels.caption.action import meta_action
    from labels.vocab import LANE_RIGHT, SLOWER

    env, cap = make_env("highway-fast-v0", actions="continuous"), Captioner()
    obs, _ = env.reset(seed=1)
    row = np.array([0.1, 0.2, 0.3, 0.4, 0.6], dtype=np.float32)
    wrapped = SimilarityReward(make_env("highway-fast-v0", actions="continuous"),
                               LabelTable(cap, suggestions={cap.key(obs): (("brake",), row[None, :])}), 10,
                               weight=2.0, threshold=0.5)
    wrapped.reset(seed=1)
    brake = np.array([-0.6, 0.0], dtype=np.float32)
    assert meta_action(brake) == SLOWER and meta_action(np.array([0.5, 0.05])) == LANE_RIGHT
    _, r0, *_ = env.step(brake)
    _, r, _, _, info = wrapped.step(brake)
    assert info["guidance"]["ellm"] == pytest.approx(2.0 * row[SLOWER]) and r == pytest.approx(r0 + 2.0 * row[SLOWER])
