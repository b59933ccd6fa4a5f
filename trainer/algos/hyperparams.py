"""The hyperparameters of every backbone (SB3 names), in one place, as rl-zoo keeps them.

PPO and DQN follow highway-env's own SB3 examples (its scripts/sb3_highway_ppo.py and
sb3_highway_dqn.py): short horizon (gamma 0.8), 256x256 MLP; PPO's n_steps is smaller so
that small budgets still get many updates. SAC takes SB3's defaults with the same discount,
network and a replay buffer sized like DQN's.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace


MLP, ATTENTION = "mlp", "attention"
EXTRACTORS = (MLP, ATTENTION)
"""PPO's features extractors (``PPOConfig.extractor``): SB3's flatten-then-MLP, or ego attention over the vehicles."""


class _Recorded:
    """What a card records of a config: its fields, the network as a list (JSON has no tuples); PPO's
    extractor only when not the MLP, so the models from before it existed stay valid."""

    def to_dict(self) -> dict:
        d = asdict(self)
        d["net_arch"] = list(self.net_arch)
        if d.get("extractor") == MLP:
            del d["extractor"]
        return d


@dataclass(frozen=True)
class PPOConfig(_Recorded):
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
    extractor: str = MLP
    """Features extractor under the ``net_arch`` heads: mlp (SB3's flatten) or attention (ego attention over the
    vehicles, highway-env's transformer example: trainer/algos/attention.py)."""


@dataclass(frozen=True)
class DQNConfig(_Recorded):
    """DQN hyperparameters (SB3 names)."""

    learning_rate: float = 5e-4
    buffer_size: int = 15000
    learning_starts: int = 200
    """Env steps of random actions before the first update."""
    batch_size: int = 32
    gamma: float = 0.8
    """Discount; the same short horizon as PPO's."""
    train_freq: int = 1
    gradient_steps: int = 1
    target_update_interval: int = 50
    exploration_fraction: float = 0.7
    net_arch: tuple[int, ...] = (256, 256)


@dataclass(frozen=True)
class SACConfig(_Recorded):
    """SAC hyperparameters (SB3 names): SB3's defaults, with PPO's and DQN's discount,
    network and a replay buffer sized like DQN's."""

    learning_rate: float = 3e-4
    buffer_size: int = 15000
    learning_starts: int = 200
    """Env steps of random actions before the first update."""
    batch_size: int = 256
    tau: float = 0.005
    gamma: float = 0.8
    train_freq: int = 1
    gradient_steps: int = 1
    net_arch: tuple[int, ...] = (256, 256)


def per_env(config: PPOConfig | DQNConfig | SACConfig, n_envs: int):
    """``config`` for ``n_envs`` envs stepped at once, keeping the updates per env step: PPO's
    rollout per env is n_steps / n_envs; DQN and SAC, whose every vector step adds n_envs
    transitions, take n_envs times the gradient steps."""
    if n_envs == 1:
        return config
    if isinstance(config, PPOConfig):
        return replace(config, n_steps=config.n_steps // n_envs)
    return replace(config, gradient_steps=config.gradient_steps * n_envs)
