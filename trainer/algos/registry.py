"""The training backbones' classes, keyed by their names (labels/vocab.py ``BACKBONES``).

One table says, per backbone, which SB3 class trains it plain, which subclass carries
PRLL's regulariser, and how a seeded model is built; retrain builds from it and evaluate
loads with it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from stable_baselines3 import DQN, PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm

from labels import vocab
from trainer.algos.ppo import make_ppo
from trainer.algos.prll_dqn import PRLLDQN, make_dqn
from trainer.algos.prll_ppo import PRLLPPO
from trainer.algos.prll_sac import PRLLSAC, make_sac


@dataclass(frozen=True)
class Backbone:
    plain: type[BaseAlgorithm]
    prll: type[BaseAlgorithm]
    make: Callable[..., BaseAlgorithm]
    """``make(venv, seed=..., config=..., algo=cls, **extra)``."""


BACKBONES = {
    vocab.PPO: Backbone(PPO, PRLLPPO, make_ppo),
    vocab.DQN: Backbone(DQN, PRLLDQN, make_dqn),
    vocab.SAC: Backbone(SAC, PRLLSAC, make_sac),
}


def make_model(algo: str, venv, seed: int, config, prll_alpha: float, similarity_fn=None):
    """A seeded model of backbone ``algo``; with ``similarity_fn``, its PRLL subclass at weight ``prll_alpha``."""
    b = BACKBONES[algo]
    if similarity_fn is None:
        return b.make(venv, seed=seed, config=config)
    return b.make(venv, seed=seed, config=config, algo=b.prll, prll_alpha=prll_alpha, similarity_fn=similarity_fn)


BUFFER_CLASSES = {"rollout_buffer_class": None, "replay_buffer_class": None}
"""Loaded as the backbone's defaults: a zip names its PRLL buffer by module path, which a model saved
before the buffers moved cannot resolve; acting never touches a buffer."""


def load_model(algo: str, path: str) -> BaseAlgorithm:
    """A saved model, loaded as its plain class to act (the regulariser and its buffer only matter in ``train``)."""
    return BACKBONES[algo].plain.load(path, device="cpu", custom_objects=BUFFER_CLASSES)
