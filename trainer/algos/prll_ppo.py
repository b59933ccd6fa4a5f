"""PRLL's policy regulariser (PRLL eq. 5-7) as a PPO subclass, the sb3-contrib way.

The actor loss gains ``- alpha * sum_a pi(a|s) * T(s, a)``, where T(s, a) is the stored
max cosine similarity between action a's sentence and the teacher's suggestions for s.
Like sb3-contrib's MaskablePPO (``ppo_mask/ppo_mask.py``), the extra per-step data rides in
a rollout-buffer subclass (filled from the observation when the step is added) and
``train()`` is SB3's ``PPO.train`` copied verbatim from the pinned stable-baselines3
(2.9.2), comments and all, with only the added lines marked ``# PRLL``.
tests/trainer/test_prll.py diffs the two sources, so an SB3 upgrade that changes
``train()`` fails there instead of silently training the old algorithm. Samples whose
state has no similarity row (outside the critical-step gate, or never labelled)
contribute nothing. The preference reward (PRLL eq. 8-10) is a reward wrapper:
``trainer.guidance.wrappers.PreferenceReward``.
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

from labels.table import LabelTable
from labels.vocab import N_ACTIONS


class SimilarityLookup:
    """obs batch -> (T rows, has-row mask), counting hits, nearest hits, misses and gated; no teacher involved.

    :param n_actions: width of a T row; the five highway-env meta-actions by default
    """

    def __init__(self, table: LabelTable, n_actions: int = N_ACTIONS) -> None:
        self.table = table
        self.n_actions = n_actions
        self.hits = 0
        self.nearest = 0
        self.misses = 0
        self.gated = 0
        """Lookups outside the critical-step gate: PRLL has no term there by design (LabelTable.lookup)."""
        self.missed: dict[str, np.ndarray] = {}
        """State key -> the first observation without its own similarity row: what labelling rounds
        label next (the regulariser sees every state, the gated preference wrapper only some)."""

    def __call__(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        obs = np.asarray(obs)
        sims = np.zeros((len(obs), self.n_actions), dtype=np.float32)
        has = np.zeros(len(obs), dtype=np.float32)
        for i, o in enumerate(obs):
            key = self.table.captioner.key(o)
            row, source = self.table.lookup("similarity", key, o, gated=True)
            if row is not None:
                sims[i], has[i] = row, 1.0
            if source in ("miss", "nearest") and key not in self.missed:
                self.missed[key] = np.array(o, dtype=np.float32)
            self.hits += source == "hit"
            self.nearest += source == "nearest"
            self.misses += source == "miss"
            self.gated += source == "gated"
        return sims, has


class PRLLRolloutBufferSamples(NamedTuple):
    observations: th.Tensor
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    similarity: th.Tensor  # (batch, n_actions): T(s, a) for every action
    has_similarity: th.Tensor  # (batch,): 1 where s has a similarity row


class PRLLRolloutBuffer(RolloutBuffer):
    """RolloutBuffer that also stores T(s, .) and a has-row mask for every step."""

    similarity_fn: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None

    def reset(self) -> None:
        if not isinstance(self.action_space, spaces.Discrete):  # T(s, a) needs a finite action set
            raise TypeError(f"PRLL needs a Discrete action space, got {self.action_space}")
        n_actions = int(self.action_space.n)
        self.similarity = np.zeros((self.buffer_size, self.n_envs, n_actions), dtype=np.float32)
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

    With ``prll_alpha = 0`` it trains bit-identical weights to plain PPO (tested).

    :param prll_alpha: weight alpha of ``- alpha * sum_a pi(a|s) T(s, a)``
    :param similarity_fn: obs batch -> (T, mask); usually a ``SimilarityLookup``
    """

    def __init__(self, *args, prll_alpha: float = 0.1, similarity_fn=None, **kwargs) -> None:
        kwargs.setdefault("rollout_buffer_class", PRLLRolloutBuffer)
        super().__init__(*args, **kwargs)
        self.prll_alpha = prll_alpha
        self.rollout_buffer.similarity_fn = similarity_fn

    # Verbatim copy of stable-baselines3 2.9.2 PPO.train; only the lines marked # PRLL are ours.
    def train(self) -> None:
        """
        Update policy using the currently gathered rollout buffer.
        """
        # Switch to train mode (this affects batch norm / dropout)
        self.policy.set_training_mode(True)
        # Update optimizer learning rate
        self._update_learning_rate(self.policy.optimizer)
        # Compute current clip range
        clip_range = self.clip_range(self._current_progress_remaining)  # type: ignore[operator]
        # Optional: clip range for the value function
        if self.clip_range_vf is not None:
            clip_range_vf = self.clip_range_vf(self._current_progress_remaining)  # type: ignore[operator]

        entropy_losses = []
        pg_losses, value_losses = [], []
        clip_fractions = []
        prll_regs, prll_coverage = [], []  # PRLL

        continue_training = True
        # train for n_epochs epochs
        for epoch in range(self.n_epochs):
            approx_kl_divs = []
            # Do a complete pass on the rollout buffer
            for rollout_data in self.rollout_buffer.get(self.batch_size):
                actions = rollout_data.actions
                if isinstance(self.action_space, spaces.Discrete):
                    # Convert discrete action from float to long
                    actions = rollout_data.actions.long().flatten()

                values, log_prob, entropy = self.policy.evaluate_actions(rollout_data.observations, actions)
                values = values.flatten()
                # Normalize advantage
                advantages = rollout_data.advantages
                # Normalization does not make sense if mini batchsize == 1, see GH issue #325
                if self.normalize_advantage and len(advantages) > 1:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)

                # ratio between old and new policy, should be one at the first iteration
                ratio = th.exp(log_prob - rollout_data.old_log_prob)

                # clipped surrogate loss
                policy_loss_1 = advantages * ratio
                policy_loss_2 = advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range)
                policy_loss = -th.min(policy_loss_1, policy_loss_2).mean()

                # Logging
                pg_losses.append(policy_loss.item())
                clip_fraction = th.mean((th.abs(ratio - 1) > clip_range).float()).item()
                clip_fractions.append(clip_fraction)

                if self.clip_range_vf is None:
                    # No clipping
                    values_pred = values
                else:
                    # Clip the difference between old and new value
                    # NOTE: this depends on the reward scaling
                    values_pred = rollout_data.old_values + th.clamp(
                        values - rollout_data.old_values, -clip_range_vf, clip_range_vf
                    )
                # Value loss using the TD(gae_lambda) target
                value_loss = F.mse_loss(rollout_data.returns, values_pred)
                value_losses.append(value_loss.item())

                # Entropy loss favor exploration
                if entropy is None:
                    # Approximate entropy when no analytical form
                    entropy_loss = -th.mean(-log_prob)
                else:
                    entropy_loss = -th.mean(entropy)

                entropy_losses.append(entropy_loss.item())

                loss = policy_loss + self.ent_coef * entropy_loss + self.vf_coef * value_loss
                # PRLL eq. 5-7: pull probability mass towards actions similar to the suggestions;
                # PRLL: samples without a similarity row are masked out (they contribute nothing).
                probs = self.policy.get_distribution(rollout_data.observations).distribution.probs  # PRLL
                expected_similarity = (probs * rollout_data.similarity).sum(dim=1)  # PRLL
                prll_reg = -self.prll_alpha * (expected_similarity * rollout_data.has_similarity).mean()  # PRLL
                prll_regs.append(prll_reg.item())  # PRLL
                prll_coverage.append(rollout_data.has_similarity.mean().item())  # PRLL
                loss = loss + prll_reg  # PRLL

                # Calculate approximate form of reverse KL Divergence for early stopping
                # see issue #417: https://github.com/DLR-RM/stable-baselines3/issues/417
                # and discussion in PR #419: https://github.com/DLR-RM/stable-baselines3/pull/419
                # and Schulman blog: http://joschu.net/blog/kl-approx.html
                with th.no_grad():
                    log_ratio = log_prob - rollout_data.old_log_prob
                    approx_kl_div = th.mean((th.exp(log_ratio) - 1) - log_ratio).cpu().numpy()
                    approx_kl_divs.append(approx_kl_div)

                if self.target_kl is not None and approx_kl_div > 1.5 * self.target_kl:
                    continue_training = False
                    if self.verbose >= 1:
                        print(f"Early stopping at step {epoch} due to reaching max kl: {approx_kl_div:.2f}")
                    break

                # Optimization step
                self.policy.optimizer.zero_grad()
                loss.backward()
                # Clip grad norm
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()

            self._n_updates += 1
            if not continue_training:
                break

        explained_var = explained_variance(self.rollout_buffer.values.flatten(), self.rollout_buffer.returns.flatten())

        # Logs
        self.logger.record("train/entropy_loss", np.mean(entropy_losses))
        self.logger.record("train/policy_gradient_loss", np.mean(pg_losses))
        self.logger.record("train/value_loss", np.mean(value_losses))
        self.logger.record("train/approx_kl", np.mean(approx_kl_divs))
        self.logger.record("train/clip_fraction", np.mean(clip_fractions))
        self.logger.record("train/loss", loss.item())
        self.logger.record("train/explained_variance", explained_var)
        self.logger.record("train/prll_reg", np.mean(prll_regs))  # PRLL
        self.logger.record("train/prll_coverage", np.mean(prll_coverage))  # PRLL
        if hasattr(self.policy, "log_std"):
            self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        if self.clip_range_vf is not None:
            self.logger.record("train/clip_range_vf", clip_range_vf)
