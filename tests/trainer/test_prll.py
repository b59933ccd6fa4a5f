import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO
from upstream import FAVOURED, FavourOne, assert_upstream_plus_marked_lines

from labels.caption.scene import Captioner
from labels.table import LabelTable
from labels.vocab import N_ACTIONS
from trainer.algos.hyperparams import PPOConfig
from trainer.algos.ppo import make_ppo
from trainer.algos.prll_ppo import PRLLPPO, PRLLRolloutBuffer, SimilarityLookup
from trainer.envs.factory import make_env, make_vec_env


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
            return np.ones((len(obs), N_ACTIONS), dtype=np.float32), np.zeros(len(obs), dtype=np.float32)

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


def test_train_is_upstream_ppo_train_plus_marked_prll_lines():
    """PRLLPPO.train is SB3's PPO.train verbatim; every added line is marked, nothing is changed.

    Fails when an SB3 upgrade changes PPO.train: re-copy it then (sb3-contrib's
    ppo_mask.py does the same by hand).
    """
    assert_upstream_plus_marked_lines(PPO.train, PRLLPPO.train, max_added=12)  # the regulariser and its log lines


def test_buffer_is_sized_from_the_action_space():
    venv = make_vec_env("highway-fast-v0", seed=0)
    model = make_ppo(venv, seed=0, config=PPOConfig(n_steps=8, batch_size=8, n_epochs=1), algo=PRLLPPO)
    assert model.rollout_buffer.similarity.shape == (8, 1, venv.action_space.n)


@pytest.mark.parametrize("n_envs,timesteps", [
    pytest.param(1, 384, id="1env-384"),
    pytest.param(2, 2048, id="2envs-2048", marks=pytest.mark.slow),
])
def test_alpha_zero_trains_the_same_weights_as_plain_ppo(n_envs, timesteps):
    """prll_alpha = 0 with a similarity row on every sample: bit-identical to SB3's PPO."""
    cfg = PPOConfig(n_steps=128, batch_size=64, n_epochs=4)

    def trained(algo, **extra):
        venv = make_vec_env("highway-fast-v0", n_envs=n_envs, seed=0, sim="fast")
        model = make_ppo(venv, seed=0, config=cfg, algo=algo, **extra)
        init = {k: v.clone() for k, v in model.policy.state_dict().items()}
        model.learn(timesteps)
        return model, init

    plain, init = trained(PPO)
    prll, prll_init = trained(PRLLPPO, prll_alpha=0.0, similarity_fn=FavourOne())
    assert prll.logger.name_to_value["train/prll_coverage"] == 1.0  # the term was computed on every sample
    weights, prll_weights = plain.policy.state_dict(), prll.policy.state_dict()
    assert weights.keys() == prll_weights.keys()
    assert all(th.equal(init[k], prll_init[k]) for k in init)  # same start ...
    assert not all(th.equal(init[k], weights[k]) for k in init)  # ... training moved the weights ...
    different = [k for k in weights if not th.equal(weights[k], prll_weights[k])]
    assert not different, f"alpha = 0 changed {different}"  # ... to exactly the same place


def test_a_model_whose_buffer_class_moved_still_loads(tmp_path):
    """A zip names its rollout buffer's class by module path; one saved before the class moved must still load
    to act (evaluate, rounds)."""
    import sys
    import types

    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.buffers import RolloutBuffer

    from trainer.algos.registry import load_model

    gone = types.ModuleType("llmppo_gone_buffers")

    class MovedBuffer(RolloutBuffer):
        pass

    MovedBuffer.__module__ = gone.__name__
    MovedBuffer.__qualname__ = "MovedBuffer"
    gone.MovedBuffer = MovedBuffer
    sys.modules[gone.__name__] = gone
    try:
        model = PPO("MlpPolicy", gym.make("CartPole-v1"), n_steps=32, batch_size=32, rollout_buffer_class=MovedBuffer)
        model.save(tmp_path / "old.zip")
    finally:
        del sys.modules[gone.__name__]
    with pytest.raises(ModuleNotFoundError):
        PPO.load(tmp_path / "old.zip")
    loaded = load_model("ppo", str(tmp_path / "old.zip"))
    obs = np.zeros(4, dtype=np.float32)
    assert loaded.predict(obs, deterministic=True)[0] == model.predict(obs, deterministic=True)[0]
