"""Kickstarted PPO: SB3's train() plus marked lines, bit-identical to PPO at weight 0, and each phase doing its part."""

import numpy as np
import torch as th
from stable_baselines3 import PPO
from upstream import FAVOURED, assert_upstream_plus_marked_lines

from labels.vocab import N_ACTIONS
from trainer.algos.hyperparams import PPOConfig
from trainer.algos.kickstart import KickstartPPO
from trainer.algos.ppo import make_ppo, weights_sha256
from trainer.envs.factory import make_vec_env

CFG = PPOConfig(n_steps=64, batch_size=32, n_epochs=2)


class ExpertIsFavoured:
    """Every state's expert action is FAVOURED (a one-hot row), or no state has one."""

    def __init__(self, labelled: bool = True) -> None:
        self.labelled = labelled

    def __call__(self, obs):
        rows = np.zeros((len(obs), N_ACTIONS), dtype=np.float32)
        rows[:, FAVOURED] = 1.0
        return rows, np.full(len(obs), float(self.labelled), dtype=np.float32)


def model(algo=PPO, **extra):
    return make_ppo(make_vec_env("highway-fast-v0", seed=0), seed=0, config=CFG, algo=algo, **extra)


def favoured_prob(m, obs) -> float:
    with th.no_grad():
        return float(m.policy.get_distribution(m.policy.obs_to_tensor(obs)[0]).distribution.probs[0, FAVOURED])


def test_train_is_upstream_plus_marked_lines():
    assert_upstream_plus_marked_lines(PPO.train, KickstartPPO.train, max_added=16, mark="# KICKSTART")


def test_weight_0_and_no_warmup_trains_exactly_plain_ppo():
    plain = model()
    plain.learn(192)
    ours = model(KickstartPPO, kick_lambda=0.0, warmup_steps=0, total_steps=192, expert_fn=ExpertIsFavoured())
    ours.learn(192)
    assert weights_sha256(ours) == weights_sha256(plain)
    assert ours.logger.name_to_value["train/kick_coverage"] == 1.0


def test_the_cross_entropy_pulls_towards_the_expert_and_decays_to_zero():
    obs = make_vec_env("highway-fast-v0", seed=0).reset()
    plain, kicked = model(), model(KickstartPPO, kick_lambda=5.0, total_steps=100_000, expert_fn=ExpertIsFavoured())
    start = favoured_prob(plain, obs)
    assert favoured_prob(kicked, obs) == start
    plain.learn(64)
    kicked.learn(64)
    assert favoured_prob(kicked, obs) > favoured_prob(plain, obs) + 0.03  # 4 clipped minibatch steps: ~0.25 vs ~0.20
    assert kicked.logger.name_to_value["train/kick_loss"] > 0
    kicked.total_steps, kicked.num_timesteps = 128, 128
    assert kicked.kick_decay() == 0.0
    kicked.num_timesteps = 96
    assert kicked.kick_decay() == 0.25
    kicked.kick_final = 0.4  # a floor: 1 -> 0.4 linearly, then held
    assert kicked.kick_decay() == 0.25 * 0.6 + 0.4
    kicked.num_timesteps = 10_000
    assert kicked.kick_decay() == 0.4


def test_warmup_updates_the_value_net_only():
    m = model(KickstartPPO, kick_lambda=5.0, warmup_steps=64, total_steps=256, expert_fn=ExpertIsFavoured())
    actor = {k: v.clone() for k, v in m.policy.state_dict().items() if "value" not in k}
    critic = {k: v.clone() for k, v in m.policy.state_dict().items() if "value" in k}
    m.learn(64)
    after = m.policy.state_dict()
    assert all(th.equal(after[k], v) for k, v in actor.items())
    assert any(not th.equal(after[k], v) for k, v in critic.items())
    assert m.logger.name_to_value["train/value_warmup"] == 1.0
