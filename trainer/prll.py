"""PRLL's policy regulariser (PRLL eq. 5-7) as a PPO subclass, the sb3-contrib way.

The actor loss gains ``- alpha * sum_a pi(a|s) * T(s, a)``, where T(s, a) is the stored
max cosine similarity between action a's sentence and the teacher's suggestions for s.
Like sb3-contrib's MaskablePPO, the extra per-step data rides in a rollout-buffer
subclass (filled from the observation when the step is added) and ``train()`` is SB3's
PPO.train with the few changed lines marked ``# PRLL``. Samples whose state has no
similarity row (outside the critical-step gate, or never labelled) contribute nothing.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.utils import explained_variance
from torch.nn import functional as F

from trainer.guidance import LabelGuidance, LabelTable

N_ACTIONS = 5


class SimilarityLookup:
    """obs batch -> (T rows, has-row mask), counting hits and misses; no teacher involved."""

    def __init__(self, table: LabelTable) -> None:
        self.table = table
        self.hits = 0
        self.misses = 0

    def __call__(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        obs = np.asarray(obs)
        sims = np.zeros((len(obs), N_ACTIONS), dtype=np.float32)
        has = np.zeros(len(obs), dtype=np.float32)
        for i, o in enumerate(obs):
            row = self.table.similarity.get(self.table.captioner.key(o))
            if row is not None:
                sims[i], has[i] = row, 1.0
        n_hit = int(has.sum())
        self.hits += n_hit
        self.misses += len(obs) - n_hit
        return sims, has


class PRLLRolloutBufferSamples(NamedTuple):
    observations: th.Tensor
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    similarity: th.Tensor  # (batch, 5): T(s, a) for every action
    has_similarity: th.Tensor  # (batch,): 1 where s has a similarity row


class PRLLRolloutBuffer(RolloutBuffer):
    """RolloutBuffer that also stores T(s, .) and a has-row mask for every step."""

    similarity_fn: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None

    def reset(self) -> None:
        self.similarity = np.zeros((self.buffer_size, self.n_envs, N_ACTIONS), dtype=np.float32)
        self.has_similarity = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        super().reset()

    def add(self, obs, *args, **kwargs) -> None:
        if self.similarity_fn is not None:  # obs is s_t, the state the action is taken in
            self.similarity[self.pos], self.has_similarity[self.pos] = self.similarity_fn(obs)
        super().add(obs, *args, **kwargs)

    def get(self, batch_size: int | None = None):
        if not self.generator_ready:  # flatten ours once, as the parent does its own
            self.similarity = self.swap_and_flatten(self.similarity)
            self.has_similarity = self.swap_and_flatten(self.has_similarity)
        yield from super().get(batch_size)

    def _get_samples(self, batch_inds: np.ndarray, env=None) -> PRLLRolloutBufferSamples:
        base = super()._get_samples(batch_inds, env)
        return PRLLRolloutBufferSamples(
            *base,
            self.to_torch(self.similarity[batch_inds]),
            self.to_torch(self.has_similarity[batch_inds].flatten()),
        )


class PRLLPPO(PPO):
    """PPO with PRLL's similarity regulariser.

    :param prll_alpha: weight alpha of ``- alpha * sum_a pi(a|s) T(s, a)``
    :param similarity_fn: obs batch -> (T, mask); usually a ``SimilarityLookup``
    """

    def __init__(self, *args, prll_alpha: float = 0.1, similarity_fn=None, **kwargs) -> None:
        kwargs.setdefault("rollout_buffer_class", PRLLRolloutBuffer)
        super().__init__(*args, **kwargs)
        self.prll_alpha = prll_alpha
        self.rollout_buffer.similarity_fn = similarity_fn

    def train(self) -> None:
        """SB3 2.x ``PPO.train`` with the PRLL term; changed lines are marked ``# PRLL``."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        clip_range = self.clip_range(self._current_progress_remaining)
        if self.clip_range_vf is not None:
            clip_range_vf = self.clip_range_vf(self._current_progress_remaining)

        entropy_losses = []
        pg_losses, value_losses = [], []
        clip_fractions = []
        prll_regs, prll_coverage = [], []  # PRLL

        continue_training = True
        for epoch in range(self.n_epochs):
            approx_kl_divs = []
            for rollout_data in self.rollout_buffer.get(self.batch_size):
                actions = rollout_data.actions
                if isinstance(self.action_space, spaces.Discrete):
                    actions = rollout_data.actions.long().flatten()

                values, log_prob, entropy = self.policy.evaluate_actions(rollout_data.observations, actions)
                values = values.flatten()
                advantages = rollout_data.advantages
                if self.normalize_advantage and len(advantages) > 1:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)

                ratio = th.exp(log_prob - rollout_data.old_log_prob)
                policy_loss_1 = advantages * ratio
                policy_loss_2 = advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range)
                policy_loss = -th.min(policy_loss_1, policy_loss_2).mean()

                pg_losses.append(policy_loss.item())
                clip_fraction = th.mean((th.abs(ratio - 1) > clip_range).float()).item()
                clip_fractions.append(clip_fraction)

                if self.clip_range_vf is None:
                    values_pred = values
                else:
                    values_pred = rollout_data.old_values + th.clamp(
                        values - rollout_data.old_values, -clip_range_vf, clip_range_vf
                    )
                value_loss = F.mse_loss(rollout_data.returns, values_pred)
                value_losses.append(value_loss.item())

                if entropy is None:
                    entropy_loss = -th.mean(-log_prob)
                else:
                    entropy_loss = -th.mean(entropy)
                entropy_losses.append(entropy_loss.item())

                # PRLL eq. 5-7: pull probability mass towards actions similar to the suggestions;
                # samples without a similarity row are masked out (they contribute nothing).
                probs = self.policy.get_distribution(rollout_data.observations).distribution.probs  # PRLL
                expected_similarity = (probs * rollout_data.similarity).sum(dim=1)  # PRLL
                prll_reg = -self.prll_alpha * (expected_similarity * rollout_data.has_similarity).mean()  # PRLL
                prll_regs.append(prll_reg.item())  # PRLL
                prll_coverage.append(rollout_data.has_similarity.mean().item())  # PRLL

                loss = policy_loss + self.ent_coef * entropy_loss + self.vf_coef * value_loss + prll_reg  # PRLL

                with th.no_grad():
                    log_ratio = log_prob - rollout_data.old_log_prob
                    approx_kl_div = th.mean((th.exp(log_ratio) - 1) - log_ratio).cpu().numpy()
                    approx_kl_divs.append(approx_kl_div)

                if self.target_kl is not None and approx_kl_div > 1.5 * self.target_kl:
                    continue_training = False
                    if self.verbose >= 1:
                        print(f"Early stopping at step {epoch} due to reaching max kl: {approx_kl_div:.2f}")
                    break

                self.policy.optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()

            self._n_updates += 1
            if not continue_training:
                break

        explained_var = explained_variance(self.rollout_buffer.values.flatten(), self.rollout_buffer.returns.flatten())

        self.logger.record("train/entropy_loss", np.mean(entropy_losses))
        self.logger.record("train/policy_gradient_loss", np.mean(pg_losses))
        self.logger.record("train/value_loss", np.mean(value_losses))
        self.logger.record("train/approx_kl", np.mean(approx_kl_divs))
        self.logger.record("train/clip_fraction", np.mean(clip_fractions))
        self.logger.record("train/loss", loss.item())
        self.logger.record("train/explained_variance", explained_var)
        self.logger.record("train/prll_reg", np.mean(prll_regs))  # PRLL
        self.logger.record("train/prll_coverage", np.mean(prll_coverage))  # PRLL
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        if self.clip_range_vf is not None:
            self.logger.record("train/clip_range_vf", clip_range_vf)


class PreferenceReward(LabelGuidance):
    """PRLL eq. 8-10: ``r + sigma * 1[verdict(s, a) = yes]`` for the chosen preference."""

    name = "preference"

    def __init__(self, env, table: LabelTable, total_steps: int, sigma: float = 0.5) -> None:
        super().__init__(env, table, total_steps)
        if not 0.0 <= sigma <= 1.0:
            raise ValueError("sigma must be in [0, 1]")
        self.sigma = sigma

    def term(self, key, action):
        verdicts = self.table.verdicts.get(key)
        if verdicts is None:
            return None
        return self.sigma * float(verdicts[action])
