"""PRLL on SAC: upstream code verbatim plus marked lines, alpha = 0 is plain SAC, the term's direction,
and the closed-form region masses agree with the action captioner."""

import copy

import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from upstream import FAVOURED, FavourOne, assert_upstream_plus_marked_lines

from labels.caption.action import meta_action
from labels.vocab import N_ACTIONS
from trainer.algos.hyperparams import SACConfig
from trainer.algos.prll_sac import PRLLSAC, make_sac, region_probabilities
from trainer.envs.factory import make_vec_env

SMALL = SACConfig(learning_starts=32, batch_size=32)




def test_train_is_upstream_sac_train_plus_marked_prll_lines():
    """Fails when an SB3 upgrade changes SAC.train: re-copy it then."""
    assert_upstream_plus_marked_lines(SAC.train, PRLLSAC.train, max_added=12)


def test_region_masses_match_the_captioner_on_samples():
    """P(m|s) in closed form = the share of tanh(N(mean, std)) samples the captioner reads as m."""
    mean = th.tensor([[0.3, -0.01], [-0.2, 0.05], [0.0, 0.0]])
    std = th.tensor([[0.2, 0.03], [0.5, 0.04], [0.05, 0.01]])
    probs = region_probabilities(mean, std)
    assert th.allclose(probs.sum(dim=1), th.ones(3)) and (probs >= 0).all()
    rng = np.random.default_rng(0)
    for i in range(3):
        actions = np.tanh(rng.normal(mean[i].numpy(), std[i].numpy(), size=(20000, 2)))
        share = np.bincount([meta_action(a) for a in actions], minlength=N_ACTIONS) / len(actions)
        assert np.allclose(share, probs[i].numpy(), atol=0.01), (i, share, probs[i])


def test_region_masses_match_200k_squashed_samples_at_the_edges():
    """Monte Carlo at the hard cases: a mean on a threshold, a very wide and a very narrow std, saturated
    means. 200k tanh-squashed samples per case, read by the captioner itself; within 0.003."""
    from labels.caption import action as ac

    on_edges = [np.arctanh(ac.ACCEL_HOLD), np.arctanh(ac.STEER_STRAIGHT)]
    cases = [(on_edges, [0.1, 0.01]), ([0.0, 0.0], [7.0, 7.0]), ([0.3, -0.01], [0.001, 0.001]),
             ([0.0, np.arctanh(-ac.STEER_STRAIGHT)], [0.001, 0.001]), ([5.0, -5.0], [0.5, 0.5]), ([-6.0, 0.0], [1.0, 0.001])]
    mean = th.tensor([m for m, _ in cases], dtype=th.float32)
    std = th.tensor([d for _, d in cases], dtype=th.float32)
    probs = region_probabilities(mean, std).numpy()
    rng = np.random.default_rng(1)
    for i, (m, d) in enumerate(cases):
        actions = np.tanh(rng.normal(m, d, size=(200_000, 2)))
        share = np.bincount(ac.meta_actions(actions), minlength=N_ACTIONS) / len(actions)
        assert np.abs(share - probs[i]).max() < 0.003, (i, share, probs[i])


def reference_region_probabilities(mean: th.Tensor, std: th.Tensor) -> th.Tensor:
    """The masses written column by column, as before the op-lean rewrite (the second version, commit 17e7084:
    one CDF call for the four edges)."""
    from labels.caption import action as ac
    from labels.vocab import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER

    edges = th.tensor(np.arctanh([-ac.STEER_STRAIGHT, ac.STEER_STRAIGHT, -ac.ACCEL_HOLD, ac.ACCEL_HOLD]), dtype=th.float32)
    dims = [ac.STEER, ac.STEER, ac.ACCEL, ac.ACCEL]
    cdf = th.special.ndtr((edges - mean[:, dims]) / std[:, dims])
    left, straight, right = cdf[:, 0], cdf[:, 1] - cdf[:, 0], 1.0 - cdf[:, 1]
    slower, faster, idle = straight * cdf[:, 2], straight * (1.0 - cdf[:, 3]), straight * (cdf[:, 3] - cdf[:, 2])
    columns = {LANE_LEFT: left, IDLE: idle, LANE_RIGHT: right, FASTER: faster, SLOWER: slower}
    return th.stack([columns[m] for m in range(N_ACTIONS)], dim=1)


def test_region_probabilities_and_their_gradients_are_bit_identical_to_the_reference():
    """The op-lean formula changes no bit of PRLL-SAC's training (forward and both gradients)."""

    def masses_and_grads(fn, seed):
        g = th.Generator().manual_seed(seed)
        mean = (2 * th.randn(256, 2, generator=g)).requires_grad_()
        log_std = th.randn(256, 2, generator=g).requires_grad_()
        similarity, has = th.rand(256, N_ACTIONS, generator=g), (th.rand(256, generator=g) < 0.3).float()
        probs = fn(mean, log_std.exp())
        (-0.1 * ((probs * similarity).sum(dim=1) * has).mean()).backward()
        return probs.detach(), mean.grad, log_std.grad

    for seed in range(50):
        for ours, reference in zip(masses_and_grads(region_probabilities, seed),
                                   masses_and_grads(reference_region_probabilities, seed)):
            assert th.equal(ours, reference), seed


def favoured_mass(model, obs):
    with th.no_grad():
        mean, log_std, _ = model.actor.get_action_dist_params(model.policy.obs_to_tensor(obs)[0])
        return float(region_probabilities(mean, log_std.exp())[0, FAVOURED])


def test_the_regulariser_moves_the_actor_towards_the_favoured_region():
    """The same batches with and without the term: the actor's mass on the favoured region grows more with it."""
    venv = make_vec_env("highway-fast-v0", seed=0, actions="continuous")
    model = make_sac(venv, seed=0, config=SACConfig(learning_starts=48, batch_size=32), algo=PRLLSAC,
                     similarity_fn=FavourOne())
    model.learn(48)
    assert model._n_updates == 0 and model.replay_buffer.has_similarity[:48].all()
    obs = venv.reset()
    nets = [model.policy, model.actor.optimizer, model.critic.optimizer, model.ent_coef_optimizer]
    start = copy.deepcopy([n.state_dict() for n in nets] + [model.log_ent_coef.detach().clone()])
    before = favoured_mass(model, obs)
    gains = {}
    for alpha in (0.0, 5.0):
        for n, state in zip(nets, start):
            n.load_state_dict(state)
        with th.no_grad():
            model.log_ent_coef.copy_(start[-1])
        model.prll_alpha = alpha
        np.random.seed(0)  # the replay buffer samples with numpy's global generator
        model.train(gradient_steps=5, batch_size=32)
        gains[alpha] = favoured_mass(model, obs) - before
        reg = model.logger.name_to_value["train/prll_reg"]
        assert (reg < 0) if alpha else (reg == 0.0)
    assert gains[5.0] > gains[0.0] + 0.005, gains


@pytest.mark.parametrize("timesteps", [pytest.param(96, id="96"), pytest.param(1024, id="1024", marks=pytest.mark.slow)])
def test_alpha_zero_trains_the_same_weights_as_plain_sac(timesteps):
    """prll_alpha = 0 with a similarity row on every sample: bit-identical to SB3's SAC."""

    def trained(algo, **extra):
        venv = make_vec_env("highway-fast-v0", seed=0, actions="continuous")
        model = make_sac(venv, seed=0, config=SMALL, algo=algo, **extra)
        init = {k: v.clone() for k, v in model.policy.state_dict().items()}
        model.learn(timesteps)
        return model, init

    plain, init = trained(SAC)
    prll, prll_init = trained(PRLLSAC, prll_alpha=0.0, similarity_fn=FavourOne())
    assert prll.logger.name_to_value["train/prll_coverage"] == 1.0
    weights, prll_weights = plain.policy.state_dict(), prll.policy.state_dict()
    assert all(th.equal(init[k], prll_init[k]) for k in init)
    assert not all(th.equal(init[k], weights[k]) for k in init)
    different = [k for k in weights if not th.equal(weights[k], prll_weights[k])]
    assert not different, f"alpha = 0 changed {different}"
    assert th.equal(plain.log_ent_coef, prll.log_ent_coef)
