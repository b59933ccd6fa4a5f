"""PPO construction with the hyperparameters we use for highway-env, in one place.

The defaults follow highway-env's own SB3 PPO example (scripts/sb3_highway_ppo.py):
short horizon (gamma 0.8), 256x256 MLP, lr 5e-4, batch 64, 10 epochs; n_steps is smaller
so that small budgets still get many updates.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnv


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (SB3 names)."""

    n_steps: int = 256
    """Steps per env per rollout; an update happens every n_steps * n_envs steps."""
    batch_size: int = 64
    n_epochs: int = 10
    learning_rate: float = 5e-4
    gamma: float = 0.8
    """Discount; highway rewards are dense and short-horizon."""
    gae_lambda: float = 0.95
    ent_coef: float = 0.0
    net_arch: tuple[int, ...] = (256, 256)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["net_arch"] = list(self.net_arch)
        return d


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
        policy_kwargs={"net_arch": list(config.net_arch)},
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
    import hashlib

    h = hashlib.sha256()
    for name, tensor in sorted(model.policy.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()
