"""PPO construction (hyperparameters: trainer/algos/hyperparams.py) and the weights' digest."""

from __future__ import annotations

import hashlib

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnv

from trainer.algos.attention import policy_kwargs
from trainer.algos.hyperparams import PPOConfig


def make_ppo(env: VecEnv, seed: int, config: PPOConfig | None = None, verbose: int = 0,
             tensorboard_log: str | None = None, algo: type[PPO] = PPO, **extra) -> PPO:
    """A seeded CPU PPO (or subclass, with its ``extra`` arguments); one torch thread was
    faster than two for these small nets here."""
    config = config or PPOConfig()
    torch.set_num_threads(1)
    return algo(
        "MlpPolicy",
        env,
        n_steps=config.n_steps,
        batch_size=config.batch_size,
        n_epochs=config.n_epochs,
        learning_rate=config.learning_rate,
        gamma=config.gamma,
        gae_lambda=config.gae_lambda,
        ent_coef=config.ent_coef,
        policy_kwargs=policy_kwargs(config.extractor, config.net_arch),
        seed=seed,
        device="cpu",
        verbose=verbose,
        tensorboard_log=tensorboard_log,
        **extra,
    )


def weights_sha256(model: PPO) -> str:
    """A hash of the policy's weights alone, for identities that must repeat across runs.

    An SB3 zip also holds the wall-clock start time of training, so two identical trainings
    give different file hashes; their weights are bit for bit the same.
    """

    h = hashlib.sha256()
    for name, tensor in sorted(model.policy.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()
