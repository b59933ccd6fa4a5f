"""The learning-curve callback measures the policy without changing its training."""

from __future__ import annotations

import torch

from trainer.callbacks import LearningCurve
from trainer.env import make_env, make_vec_env
from trainer.ppo import PPOConfig, make_ppo


def _train(with_curve: bool):
    venv = make_vec_env("highway-fast-v0", seed=3)
    model = make_ppo(venv, seed=3, config=PPOConfig(n_steps=64, batch_size=32, n_epochs=2))
    curve = LearningCurve(lambda: make_env("highway-fast-v0"), every=64, episodes=2) if with_curve else None
    model.learn(192, callback=[curve] if curve else None)
    venv.close()
    return model, curve


def test_curve_points_and_identical_training():
    plain, _ = _train(False)
    curved, curve = _train(True)
    assert [p["timesteps"] for p in curve.points] == [0, 64, 128, 192]
    for p in curve.points:
        assert 0 <= p["sr"] <= 100 and 1 <= p["ss_min"] <= p["ss_mean"] <= 30 and p["episodes"] == 2
    for a, b in zip(plain.policy.state_dict().values(), curved.policy.state_dict().values()):
        assert torch.equal(a, b)
