"""The learning-curve callback measures the policy without changing its training."""

from __future__ import annotations

import torch

from trainer.algos.hyperparams import PPOConfig
from trainer.algos.ppo import make_ppo
from trainer.envs.factory import make_env, make_vec_env
from trainer.eval.callbacks import LearningCurve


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
    # the last point is the trained policy on the curve seeds 40000+i: run those episodes here by hand
    from labels.vocab import CURVE
    from trainer.eval.metrics import run_episode

    env = make_env("highway-fast-v0")
    by_hand = [run_episode(env, curved, seed=CURVE.seed(i)) for i in range(2)]
    last = curve.points[-1]
    assert last["sr"] == 100.0 * sum(not r.crashed for r in by_hand) / 2
    assert (last["ss_min"], last["ss_mean"]) == (min(r.survival_steps for r in by_hand),
                                                 sum(r.survival_steps for r in by_hand) / 2)
    assert last["mean_return"] == sum(r.total_reward for r in by_hand) / 2
    assert last["mean_speed"] == sum(r.mean_speed for r in by_hand) / 2
    for a, b in zip(plain.policy.state_dict().values(), curved.policy.state_dict().values()):
        assert torch.equal(a, b)
