"""The ego-attention extractor: the ego queries the vehicles, absent ones masked, their order irrelevant; PPO trains
with it, saves and loads it, and records it in the identity only when it is not the MLP."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from labels.vocab import KINEMATICS_SIZE
from pipeline.infra.common import BadInput
from pipeline.stages.retrain import RetrainConfig
from trainer.algos.attention import EgoAttentionExtractor
from trainer.algos.hyperparams import PPOConfig
from trainer.algos.ppo import make_ppo
from trainer.envs.factory import make_vec_env

SLOTS = 16


def extractor() -> EgoAttentionExtractor:
    th.manual_seed(0)
    return EgoAttentionExtractor(gym.spaces.Box(-1, 1, (KINEMATICS_SIZE + SLOTS,), np.float32))


def observations(batch: int = 4) -> th.Tensor:
    g = th.Generator().manual_seed(1)
    obs = th.rand(batch, KINEMATICS_SIZE + SLOTS, generator=g) * 2 - 1
    obs[:, 0:KINEMATICS_SIZE:5] = 1.0  # every vehicle present
    return obs


def test_the_feature_is_the_attended_vector_then_the_slots():
    out = extractor()(observations())
    assert out.shape == (4, 64 + SLOTS)
    assert th.equal(out[:, 64:], observations()[:, KINEMATICS_SIZE:])


def test_the_order_of_the_other_vehicles_does_not_matter_and_the_egos_does():
    net, obs = extractor(), observations()
    rows = obs[:, :KINEMATICS_SIZE].reshape(-1, 5, 5)
    swapped = th.cat([rows[:, [0, 3, 1, 4, 2]].reshape(-1, KINEMATICS_SIZE), obs[:, KINEMATICS_SIZE:]], dim=1)
    assert th.allclose(net(obs), net(swapped), atol=1e-6)
    ego_moved = th.cat([rows[:, [1, 0, 2, 3, 4]].reshape(-1, KINEMATICS_SIZE), obs[:, KINEMATICS_SIZE:]], dim=1)
    assert not th.allclose(net(obs), net(ego_moved), atol=1e-3)


def test_an_absent_vehicle_is_not_attended_to():
    net, obs = extractor(), observations()
    obs[:, 20] = 0.0  # vehicle 4 absent
    other = obs.clone()
    other[:, 21:25] = th.rand(len(obs), 4)  # whatever an absent row holds
    assert th.allclose(net(obs), net(other), atol=1e-6)
    present = obs.clone()
    present[:, 20] = 1.0
    assert not th.allclose(net(obs), net(present), atol=1e-4)


def test_the_kinematics_observation_is_read_as_its_rows():
    th.manual_seed(0)
    net = EgoAttentionExtractor(gym.spaces.Box(-1, 1, (5, 5), np.float32))
    obs = observations()[:, :KINEMATICS_SIZE]
    assert net.features_dim == 64 and th.equal(net(obs.reshape(-1, 5, 5)), net(obs))


@pytest.mark.parametrize("policy_obs", ["scene", "kinematics"])
def test_ppo_trains_saves_and_loads_with_attention(tmp_path, policy_obs):
    from stable_baselines3 import PPO

    venv = make_vec_env("highway-fast-v0", seed=0, policy_obs=policy_obs)
    model = make_ppo(venv, seed=0, config=PPOConfig(n_steps=32, batch_size=16, n_epochs=1, extractor="attention"))
    assert isinstance(model.policy.features_extractor, EgoAttentionExtractor)
    model.learn(64)
    model.save(tmp_path / "m.zip")
    loaded = PPO.load(tmp_path / "m.zip", device="cpu")
    obs = venv.reset()
    assert isinstance(loaded.policy.features_extractor, EgoAttentionExtractor)
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])


def test_the_identity_names_the_extractor_only_when_it_is_not_the_mlp():
    assert "extractor" not in PPOConfig().to_dict()  # every model from before the setting keeps its identity
    assert PPOConfig(extractor="attention").to_dict()["extractor"] == "attention"


@pytest.mark.parametrize("cfg, match", [
    (RetrainConfig(ppo=PPOConfig(extractor="cnn")), "unknown extractor 'cnn'"),
    (RetrainConfig(algo="dqn", ppo=PPOConfig(extractor="attention")), "the attention extractor is PPO's"),
])
def test_bad_extractors_are_refused(cfg, match):
    with pytest.raises(BadInput, match=match):
        cfg.validate()
