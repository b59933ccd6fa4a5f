import numpy as np
import pytest
import torch as th

from labels.captioner import Captioner
from trainer.env import make_env, make_vec_env
from trainer.guidance import LabelTable
from trainer.ppo import PPOConfig, make_ppo
from trainer.prll import PreferenceReward, PRLLPPO, PRLLRolloutBuffer, SimilarityLookup

FAVOURED = 2  # LANE_RIGHT


class FavourOne:
    """Every state gets a similarity row that favours one action."""

    def __call__(self, obs):
        sims = np.full((len(obs), 5), 0.2, dtype=np.float32)
        sims[:, FAVOURED] = 1.0
        return sims, np.ones(len(obs), dtype=np.float32)


def collect(model, n):
    """One rollout of n steps, as learn() would gather it."""
    _, callback = model._setup_learn(n, None)
    model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=n)


def prob_of(model, obs, action):
    with th.no_grad():
        dist = model.policy.get_distribution(model.policy.obs_to_tensor(obs)[0])
        return float(dist.distribution.probs[0, action])


def one_update(alpha):
    """Probability of the favoured action on the first state before and after one train()."""
    cfg = PPOConfig(n_steps=64, batch_size=64, n_epochs=1)
    venv = make_vec_env("highway-fast-v0", seed=0)
    model = make_ppo(venv, seed=0, config=cfg, algo=PRLLPPO, prll_alpha=alpha, similarity_fn=FavourOne())
    obs = venv.reset()
    collect(model, 64)
    assert isinstance(model.rollout_buffer, PRLLRolloutBuffer)
    assert model.rollout_buffer.has_similarity.sum() == 64
    before = prob_of(model, obs, FAVOURED)
    model.train()
    return before, prob_of(model, obs, FAVOURED), model.logger.name_to_value["train/prll_reg"]


def test_one_update_raises_the_favoured_action():
    before0, after0, reg0 = one_update(0.0)
    before, after, reg = one_update(5.0)
    assert before == pytest.approx(before0)  # same seed, same start
    assert reg0 == 0.0 and reg < 0
    assert after > before  # the regulariser raised the favoured action's probability ...
    assert after - before > (after0 - before0) + 0.005  # ... beyond what the PPO loss alone did


def test_unlabelled_samples_contribute_nothing():
    class Nothing:
        def __call__(self, obs):
            return np.ones((len(obs), 5), dtype=np.float32), np.zeros(len(obs), dtype=np.float32)

    venv = make_vec_env("highway-fast-v0", seed=0)
    model = make_ppo(venv, seed=0, config=PPOConfig(n_steps=32, batch_size=32, n_epochs=1), algo=PRLLPPO,
                     prll_alpha=5.0, similarity_fn=Nothing())
    collect(model, 32)
    model.train()
    assert model.logger.name_to_value["train/prll_reg"] == 0.0
    assert model.logger.name_to_value["train/prll_coverage"] == 0.0


def test_similarity_lookup_counts_hits_and_misses():
    env, cap = make_env("highway-fast-v0"), Captioner()
    obs, _ = env.reset(seed=1)
    table = LabelTable(cap, similarity={cap.key(obs): np.arange(5, dtype=np.float32)})
    lookup = SimilarityLookup(table)
    sims, has = lookup(np.stack([obs, np.zeros_like(obs)]))
    assert list(has) == [1.0, 0.0] and list(sims[0]) == [0, 1, 2, 3, 4] and list(sims[1]) == [0] * 5
    assert (lookup.hits, lookup.misses) == (1, 1)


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
