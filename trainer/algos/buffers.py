"""A replay buffer that carries PRLL's T(s, .) beside every transition, for DQN and SAC.

The off-policy twin of ``trainer.algos.prll_ppo.PRLLRolloutBuffer``: T(s, .) is looked up once, when
the step is added (captioning a state costs far more than an env step's bookkeeping, and a
sampled batch of 256 states would caption 256 states per gradient step), and sampled with
the transition. SB3's ``ReplayBuffer._get_samples`` draws the env index of each sample
inside itself, so to return the T rows of the same (step, env) cells it is copied verbatim
from stable-baselines3 2.9.2 with the added lines marked ``# PRLL``
(tests/trainer/test_prll_dqn.py diffs it against upstream). The lookup draws no random
numbers, so the samples, and so training, are those of the plain buffer.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from labels.vocab import N_ACTIONS


class PRLLReplayBufferSamples(NamedTuple):
    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    discounts: th.Tensor | None
    similarity: th.Tensor  # (batch, 5): T(s, m) for the five meta-actions
    has_similarity: th.Tensor  # (batch,): 1 where s has a similarity row


class PRLLReplayBuffer(ReplayBuffer):
    """ReplayBuffer that also stores T(s, .) over the five meta-actions and a has-row mask.

    The row is over the meta-actions whatever the action space: SAC reads a continuous
    action's entry through the action captioner (trainer/algos/prll_sac.py).
    """

    similarity_fn: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None

    def __init__(self, buffer_size, observation_space, action_space, *args, **kwargs) -> None:
        super().__init__(buffer_size, observation_space, action_space, *args, **kwargs)
        self.similarity = np.zeros((self.buffer_size, self.n_envs, N_ACTIONS), dtype=np.float32)
        self.has_similarity = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)

    def add(self, obs, *args, **kwargs) -> None:
        if self.similarity_fn is not None:  # obs is s_t, the state the action is taken in
            self.similarity[self.pos], self.has_similarity[self.pos] = self.similarity_fn(obs)
        super().add(obs, *args, **kwargs)

    # Verbatim copy of stable-baselines3 2.9.2 ReplayBuffer._get_samples; only the lines marked # PRLL are ours.
    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        # Sample randomly the env idx
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))

        if self.optimize_memory_usage:
            next_obs = self._normalize_obs(self.observations[(batch_inds + 1) % self.buffer_size, env_indices, :], env)
        else:
            next_obs = self._normalize_obs(self.next_observations[batch_inds, env_indices, :], env)

        data = (
            self._normalize_obs(self.observations[batch_inds, env_indices, :], env),
            self.actions[batch_inds, env_indices, :],
            next_obs,
            # Only use dones that are not due to timeouts
            # deactivated by default (timeouts is initialized as an array of False)
            (self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(-1, 1),
            self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env),
        )
        base = tuple(map(self.to_torch, data))  # PRLL
        similarity = self.to_torch(self.similarity[batch_inds, env_indices])  # PRLL
        has_similarity = self.to_torch(self.has_similarity[batch_inds, env_indices])  # PRLL
        return PRLLReplayBufferSamples(*base, None, similarity, has_similarity)  # PRLL
