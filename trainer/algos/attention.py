"""An ego-attention features extractor for PPO (``extractor = "attention"``).

highway-env's own SB3 example for the Kinematics observation (its scripts/sb3_highway_ppo_transformer.py,
after Leurent & Mercat 2019, "Social attention for autonomous decision-making in dense traffic"): every
vehicle row is embedded by one shared MLP, the ego's embedding queries all rows with multi-head attention
(absent vehicles masked by their presence feature), and the attended vector, averaged with the ego's own
embedding, is the feature; SB3's ``net_arch`` heads sit on top as with the MLP. Written here from the
paper's equations (the example's ``EgoAttentionNetwork``: 64-wide embeddings, 2 heads), not copied.

The policy observation's head is the flattened Kinematics array (labels/vocab.py ``KINEMATICS_SHAPE``);
a ``scene`` observation's caption slots after it are concatenated to the attended feature unchanged.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from labels.vocab import KINEMATICS_SHAPE, KINEMATICS_SIZE
from trainer.algos.hyperparams import ATTENTION, EXTRACTORS


class EgoAttentionExtractor(BaseFeaturesExtractor):
    """obs (B, 25 [+ slots]) -> (B, feature_size [+ slots]): the ego's attention over the observed vehicles."""

    def __init__(self, observation_space: gym.spaces.Box, feature_size: int = 64, heads: int = 2) -> None:
        size = int(np.prod(observation_space.shape))  # kinematics: (5, 5); scene: (25 + slots,)
        if size < KINEMATICS_SIZE or feature_size % heads:
            raise ValueError(f"ego attention needs the {KINEMATICS_SIZE}-float Kinematics head and heads dividing "
                             f"feature_size; got an observation of {size} floats, {feature_size}/{heads}")
        self.vehicles, self.features = KINEMATICS_SHAPE
        self.slots = size - KINEMATICS_SIZE
        super().__init__(observation_space, features_dim=feature_size + self.slots)
        self.heads, self.per_head = heads, feature_size // heads
        self.embed = nn.Sequential(nn.Linear(self.features, feature_size), nn.ReLU(),
                                   nn.Linear(feature_size, feature_size), nn.ReLU())
        self.query = nn.Linear(feature_size, feature_size, bias=False)
        self.key = nn.Linear(feature_size, feature_size, bias=False)
        self.value = nn.Linear(feature_size, feature_size, bias=False)
        self.combine = nn.Linear(feature_size, feature_size, bias=False)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        obs = obs.flatten(1)
        rows = obs[:, :KINEMATICS_SIZE].reshape(-1, self.vehicles, self.features)
        batch = rows.shape[0]
        absent = rows[:, :, 0] < 0.5  # the presence feature; the ego (row 0) is always present
        absent[:, 0] = False
        e = self.embed(rows)  # (B, V, F)
        q = self.query(e[:, :1]).view(batch, 1, self.heads, self.per_head).transpose(1, 2)  # (B, H, 1, d)
        k = self.key(e).view(batch, self.vehicles, self.heads, self.per_head).transpose(1, 2)  # (B, H, V, d)
        v = self.value(e).view(batch, self.vehicles, self.heads, self.per_head).transpose(1, 2)
        scores = (q @ k.transpose(-1, -2)) / self.per_head ** 0.5  # (B, H, 1, V)
        scores = scores.masked_fill(absent[:, None, None, :], float("-inf"))
        attended = (scores.softmax(dim=-1) @ v).transpose(1, 2).reshape(batch, -1)  # (B, F)
        feature = (self.combine(attended) + e[:, 0]) / 2
        return th.cat([feature, obs[:, KINEMATICS_SIZE:]], dim=1)


def policy_kwargs(extractor: str, net_arch: tuple[int, ...]) -> dict:
    """SB3 ``policy_kwargs`` for a features extractor and the heads' ``net_arch``."""
    if extractor not in EXTRACTORS:
        raise ValueError(f"unknown extractor {extractor!r}; use one of {', '.join(EXTRACTORS)}")
    kwargs = {"net_arch": list(net_arch)}
    if extractor == ATTENTION:
        kwargs["features_extractor_class"] = EgoAttentionExtractor
    return kwargs
