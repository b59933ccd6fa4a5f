"""PRLL on DQN: upstream code verbatim plus marked lines, alpha = 0 is plain DQN, the term's direction."""

import copy

import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import ReplayBuffer
from upstream import FAVOURED, FavourOne, assert_upstream_plus_marked_lines, marked_diff

from trainer.algos.buffers import PRLLReplayBuffer
from trainer.algos.hyperparams import DQNConfig
from trainer.algos.prll_dqn import PRLLDQN, expected_similarity, make_dqn
from trainer.envs.factory import make_vec_env

SMALL = DQNConfig(learning_starts=32, batch_size=32, target_update_interval=32)




def test_train_is_upstream_dqn_train_plus_marked_prll_lines():
    """Fails when an SB3 upgrade changes DQN.train: re-copy it then."""
    assert_upstream_plus_marked_lines(DQN.train, PRLLDQN.train, max_added=10)


def test_replay_samples_are_upstream_plus_marked_lines():
    """Only the return line is replaced: the same samples, with the T rows of the same cells."""
    replaced, added = marked_diff(ReplayBuffer._get_samples, PRLLReplayBuffer._get_samples)
    assert [line.strip() for line in replaced] == ["return ReplayBufferSamples(*tuple(map(self.to_torch, data)))"]
    assert all("# PRLL" in line for line in added) and len(added) <= 4


def collected(steps=48):
    """A PRLLDQN whose buffer holds ``steps`` transitions and that has not trained yet."""
    venv = make_vec_env("highway-fast-v0", seed=0)
    model = make_dqn(venv, seed=0, config=DQNConfig(learning_starts=steps), algo=PRLLDQN, similarity_fn=FavourOne())
    model.learn(steps)
    assert model._n_updates == 0 and model.replay_buffer.has_similarity[:steps].all()
    return model, venv.reset()


def favoured_prob(model, obs):
    with th.no_grad():
        q = model.q_net(model.policy.obs_to_tensor(obs)[0])
    return float(th.softmax(q, dim=1)[0, FAVOURED])


def test_the_regulariser_raises_the_favoured_actions_q_value():
    """The same batches with and without the term: only with it does the favoured action gain."""
    gains = {}
    model, obs = collected()
    start = copy.deepcopy((model.policy.state_dict(), model.policy.optimizer.state_dict()))
    before = favoured_prob(model, obs)
    for alpha in (0.0, 5.0):
        model.policy.load_state_dict(start[0])
        model.policy.optimizer.load_state_dict(start[1])
        model.prll_alpha = alpha
        np.random.seed(0)  # the replay buffer samples with numpy's global generator
        model.train(gradient_steps=5, batch_size=32)
        gains[alpha] = favoured_prob(model, obs) - before
        reg = model.logger.name_to_value["train/prll_reg"]
        assert (reg < 0) if alpha else (reg == 0.0)
    assert gains[5.0] > gains[0.0] + 0.01


def test_regulariser_gradient_is_policy_weighted_advantage_of_similarity():
    """d/dQ_a of sum_b softmax(Q)_b T_b is pi_a (T_a - E_pi T): up for above-average T, down for the rest."""
    q = th.tensor([[0.5, 1.0, -0.2, 0.3, 0.0]], requires_grad=True)
    t = th.tensor([[0.2, 0.4, 1.0, 0.1, 0.3]])
    expected_similarity(q, t).sum().backward()
    pi = th.softmax(q.detach(), dim=1)
    assert th.allclose(q.grad, pi * (t - (pi * t).sum()), atol=1e-6)
    assert q.grad[0, 2] > 0 and q.grad[0, 3] < 0


@pytest.mark.parametrize("timesteps", [pytest.param(128, id="128"), pytest.param(2048, id="2048", marks=pytest.mark.slow)])
def test_alpha_zero_trains_the_same_weights_as_plain_dqn(timesteps):
    """prll_alpha = 0 with a similarity row on every sample: bit-identical to SB3's DQN."""

    def trained(algo, **extra):
        venv = make_vec_env("highway-fast-v0", seed=0)
        model = make_dqn(venv, seed=0, config=SMALL, algo=algo, **extra)
        init = {k: v.clone() for k, v in model.policy.state_dict().items()}
        model.learn(timesteps)
        return model, init

    plain, init = trained(DQN)
    prll, prll_init = trained(PRLLDQN, prll_alpha=0.0, similarity_fn=FavourOne())
    assert prll.logger.name_to_value["train/prll_coverage"] == 1.0  # the term was computed on every sample
    weights, prll_weights = plain.policy.state_dict(), prll.policy.state_dict()
    assert all(th.equal(init[k], prll_init[k]) for k in init)  # same start ...
    assert not all(th.equal(init[k], weights[k]) for k in init)  # ... training moved the weights ...
    different = [k for k in weights if not th.equal(weights[k], prll_weights[k])]
    assert not different, f"alpha = 0 changed {different}"  # ... to exactly the same place
