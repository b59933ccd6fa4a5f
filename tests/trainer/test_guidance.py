import numpy as np
import pytest

from labels.captioner import Captioner
from trainer.env import make_env
from trainer.guidance import CriticShaping, ImitationBonus, LabelTable, PreferenceReward, SimilarityReward, decay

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
    wrapped = PreferenceReward(make_env("highway-fast-v0"), LabelTable(cap, verdicts=verdicts), 10, sigma=0.5)
    wrapped.reset(seed=1)
    _, r0, *_ = env.step(1)
    _, r, _, _, info = wrapped.step(1)
    assert info["guidance"]["preference"] == 0.5 and r == pytest.approx(r0 + 0.5)
    with pytest.raises(ValueError):
        PreferenceReward(make_env("highway-fast-v0"), LabelTable(cap), 10, sigma=2.0)


def test_ellm_term_is_the_stored_similarity_on_a_hit_and_nothing_on_a_miss():
    """ELLM: r + T(s, a) on a hit, exactly the stored row's entry; a miss adds 0 and is counted."""
    keys = keys_along()
    rows = {k: np.array([0.1, 0.2, 0.3, 0.4, 0.5], dtype=np.float32) + i for i, k in enumerate(keys[::2])}
    env = SimilarityReward(make_env("highway-fast-v0"), LabelTable(Captioner(), similarity=rows), total_steps=100,
                           weight=1.0)
    env.reset(seed=3)
    base = plain_rewards()
    for i, (a, r0) in enumerate(zip(ACTIONS, base)):
        _, r, _, _, info = env.step(a)
        hit = keys[i] in rows
        expected = float(rows[keys[i]][a]) if hit else 0.0
        assert info["label_hit"]["ellm"] is hit and info["guidance"]["ellm"] == expected
        assert r == pytest.approx(r0 + expected)
    assert env.hits == len(rows) and env.misses == len(base) - len(rows)


def test_ellm_reads_a_continuous_action_as_its_captioned_meta_action():
    from labels.action_captioner import meta_action
    from labels.vocab import LANE_RIGHT, SLOWER

    env, cap = make_env("highway-fast-v0", actions="continuous"), Captioner()
    obs, _ = env.reset(seed=1)
    row = np.array([0.1, 0.2, 0.3, 0.4, 0.5], dtype=np.float32)
    wrapped = SimilarityReward(make_env("highway-fast-v0", actions="continuous"),
                               LabelTable(cap, similarity={cap.key(obs): row}), 10, weight=2.0)
    wrapped.reset(seed=1)
    brake = np.array([-0.6, 0.0], dtype=np.float32)
    assert meta_action(brake) == SLOWER and meta_action(np.array([0.5, 0.05])) == LANE_RIGHT
    _, r0, *_ = env.step(brake)
    _, r, _, _, info = wrapped.step(brake)
    assert info["guidance"]["ellm"] == pytest.approx(2.0 * row[SLOWER]) and r == pytest.approx(r0 + 2.0 * row[SLOWER])
