"""Behaviour cloning from the label cache: the actor of an SB3 policy fitted to the teacher's actions.

Cross-entropy on (policy observation, expert action) pairs, minibatch Adam, early stopping on
the agreement with the teacher on held-out state keys (a key is in one split only, so
held-out agreement measures what the student does in states it never saw labelled). Only
the actor is trained (``mlp_extractor.policy_net`` and ``action_net``); the value head is
left as built, so a kickstarted PPO can fit it afterwards.

A short torch loop rather than the ``imitation`` library's BC: imitation 1.0.1 requires
gymnasium~=0.29 and stable-baselines3~=2.2.1, which cannot install beside ours.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass

import numpy as np
import torch as th


@dataclass(frozen=True)
class BCConfig:
    """Behaviour-cloning hyperparameters."""

    learning_rate: float = 1e-3
    batch_size: int = 64
    max_epochs: int = 500
    patience: int = 50
    """Epochs without a better (held-out, training) agreement before stopping; the best epoch's weights are kept."""
    holdout: float = 0.2
    """Share of the distinct labelled state keys held out of training."""

    def to_dict(self) -> dict:
        return asdict(self)


def heldout_keys(keys, holdout: float, seed: int) -> set[str]:
    """The held-out share of the distinct keys, chosen by a seeded hash (the same keys in any process).

    At least one key stays in training; with a single key nothing is held out.
    """
    distinct = sorted(set(keys))
    ranked = sorted(distinct, key=lambda k: hashlib.blake2b(f"{seed}:{k}".encode(), digest_size=8).digest())
    n = min(int(round(holdout * len(distinct))), len(distinct) - 1)
    return set(ranked[:n])


def actor_parameters(policy) -> list[th.nn.Parameter]:
    """The parameters between the observation and the action logits (the features extractor has none)."""
    return [*policy.features_extractor.parameters(), *policy.mlp_extractor.policy_net.parameters(),
            *policy.action_net.parameters()]


def agreement(policy, obs: th.Tensor, actions: th.Tensor) -> float:
    """Share of the states where the policy's greedy action is the teacher's (nan for none)."""
    if len(obs) == 0:
        return float("nan")
    with th.no_grad():
        greedy = policy.get_distribution(obs).distribution.probs.argmax(dim=1)
    return float((greedy == actions).float().mean())


def clone(policy, obs: np.ndarray, actions: np.ndarray, keys: list[str], cfg: BCConfig, seed: int) -> dict:
    """Fit ``policy``'s actor to ``actions`` in place; returns agreements and the epochs run.

    ``obs`` are policy observations (the shape of the policy's observation space), ``keys``
    the state key of each row. Deterministic for a seed: minibatches come from a seeded generator.
    """
    if len(obs) == 0:
        raise ValueError("behaviour cloning needs at least one labelled step")
    held = heldout_keys(keys, cfg.holdout, seed)
    is_held = np.array([k in held for k in keys], dtype=bool)
    x = th.as_tensor(np.asarray(obs, dtype=np.float32))
    y = th.as_tensor(np.asarray(actions, dtype=np.int64))
    x_train, y_train, x_held, y_held = x[~is_held], y[~is_held], x[is_held], y[is_held]
    params = actor_parameters(policy)
    optimizer = th.optim.Adam(params, lr=cfg.learning_rate)
    generator = th.Generator().manual_seed(seed)
    policy.set_training_mode(True)

    def score() -> tuple[float, float]:
        """Held-out agreement first, training agreement to break ties (nothing held out: training only)."""
        train = agreement(policy, x_train, y_train)
        return (agreement(policy, x_held, y_held) if len(x_held) else train), train

    best, best_state, best_epoch, since = (-1.0, -1.0), None, 0, 0
    for epoch in range(1, cfg.max_epochs + 1):
        order = th.randperm(len(x_train), generator=generator)
        for start in range(0, len(order), cfg.batch_size):
            batch = order[start:start + cfg.batch_size]
            loss = -policy.get_distribution(x_train[batch]).log_prob(y_train[batch]).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        now = score()
        if now > best:
            best, best_epoch, since = now, epoch, 0
            best_state = {k: v.clone() for k, v in policy.state_dict().items()}
        else:
            since += 1
            if since >= cfg.patience:
                break
    policy.load_state_dict(best_state)
    policy.set_training_mode(False)
    return {
        "labelled_steps": int(len(x)),
        "keys": len(set(keys)),
        "heldout_keys": len(held),
        "heldout_steps": int(is_held.sum()),
        "train_agreement": round(agreement(policy, x_train, y_train), 4),
        "heldout_agreement": None if not len(x_held) else round(agreement(policy, x_held, y_held), 4),
        "best_epoch": best_epoch,
        "epochs": epoch,
    }
