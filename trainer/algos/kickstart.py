"""Kickstarted PPO (``bc+ppo``): start from behaviour cloning, then PPO with a decaying pull to the teacher.

Three phases in one ``learn()`` (Schmitt et al. 2018's kickstarting, on our label cache):
the actor starts from the bc weights (pipeline/stages/retrain.py clones it first); while
``num_timesteps <= warmup_steps`` the updates are value-only (the critic learns the cloned
policy's returns; those steps count in the budget; updates fall on rollout ends, so the warm-up
is whole rollouts of ``n_steps``, none when ``warmup_steps < n_steps``); then PPO adds
``lambda_t * CE(pi(.|s), a*)`` at states with an expert label, ``lambda_t`` decaying
linearly from ``kick_lambda`` to ``kick_final * kick_lambda`` over the rest of training. The expert action rides in
PRLL's rollout buffer as a one-hot row (``ExpertLookup``). ``train()`` is SB3's
``PPO.train`` copied verbatim from the pinned stable-baselines3 (2.9.2), only the lines
marked ``# KICKSTART`` ours; with ``kick_lambda = 0`` and no warm-up it trains
bit-identical weights to plain PPO (tests/trainer/test_kickstart.py).
"""

from __future__ import annotations

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.utils import explained_variance
from torch.nn import functional as F

from labels.table import LabelTable
from labels.vocab import N_ACTIONS
from trainer.algos.prll_ppo import PRLLRolloutBuffer
from trainer.guidance.wrappers import decay


class ExpertLookup:
    """obs batch -> (one-hot rows of the expert action, has-label mask), counting hits and misses."""

    def __init__(self, table: LabelTable, n_actions: int = N_ACTIONS) -> None:
        self.table, self.n_actions = table, n_actions
        self.hits = self.misses = 0

    def __call__(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        obs = np.asarray(obs)
        rows = np.zeros((len(obs), self.n_actions), dtype=np.float32)
        has = np.zeros(len(obs), dtype=np.float32)
        for i, o in enumerate(obs):
            action = self.table.expert.get(self.table.captioner.key(o))
            if action is not None:
                rows[i, action], has[i] = 1.0, 1.0
            self.hits += action is not None
            self.misses += action is None
        return rows, has


class KickstartPPO(PPO):
    """PPO with a value warm-up and a decaying cross-entropy to the teacher's actions.

    :param kick_lambda: weight of the cross-entropy at the end of the warm-up
    :param kick_final: its weight at ``total_steps``, as a fraction of ``kick_lambda``
    :param warmup_steps: env steps of value-only updates at the start (counted in the budget)
    :param total_steps: the budget the weight decays over (``learn``'s total timesteps)
    :param expert_fn: obs batch -> (one-hot expert rows, mask); usually an ``ExpertLookup``
    """

    def __init__(self, *args, kick_lambda: float = 0.0, kick_final: float = 0.0, warmup_steps: int = 0,
                 total_steps: int = 1, expert_fn=None, **kwargs) -> None:
        kwargs.setdefault("rollout_buffer_class", PRLLRolloutBuffer)
        super().__init__(*args, **kwargs)
        self.kick_lambda, self.warmup_steps, self.total_steps = kick_lambda, warmup_steps, total_steps
        self.kick_final = kick_final
        self.rollout_buffer.similarity_fn = expert_fn

    def kick_decay(self) -> float:
        """1 at the end of the warm-up, ``kick_final`` at ``total_steps``, linear in between."""
        span = max(self.total_steps - self.warmup_steps, 1)
        return decay("linear", (self.num_timesteps - self.warmup_steps) / span, self.kick_final)

    # Verbatim copy of stable-baselines3 2.9.2 PPO.train; only the lines marked # KICKSTART are ours.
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
        kick_losses, kick_coverage = [], []  # KICKSTART
        warm = self.num_timesteps <= self.warmup_steps  # KICKSTART: value-only updates first
        kick_weight = self.kick_lambda * self.kick_decay()  # KICKSTART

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
                # KICKSTART: cross-entropy to the teacher's action where the state has an expert label
                log_pi = self.policy.get_distribution(rollout_data.observations).distribution.logits  # KICKSTART
                cross_entropy = -(log_pi * rollout_data.similarity).sum(dim=1)  # KICKSTART
                kick_loss = kick_weight * (cross_entropy * rollout_data.has_similarity).mean()  # KICKSTART
                kick_losses.append(kick_loss.item())  # KICKSTART
                kick_coverage.append(rollout_data.has_similarity.mean().item())  # KICKSTART
                loss = loss + kick_loss  # KICKSTART
                if warm:  # KICKSTART: the value net learns the cloned policy's returns, the actor stays
                    loss = self.vf_coef * value_loss  # KICKSTART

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
        self.logger.record("train/kick_loss", np.mean(kick_losses))  # KICKSTART
        self.logger.record("train/kick_coverage", np.mean(kick_coverage))  # KICKSTART
        self.logger.record("train/value_warmup", float(warm))  # KICKSTART
        if hasattr(self.policy, "log_std"):
            self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        if self.clip_range_vf is not None:
            self.logger.record("train/clip_range_vf", clip_range_vf)
