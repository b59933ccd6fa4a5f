"""DQN for highway-env, plain and with PRLL's regulariser (PRLL eq. 7 read for a Q-learner).

PRLL ran its regulariser on DQN in Crafter. Eq. 7 adds ``- alpha * sum_a pi(a|s) T(s, a)``
to a policy's loss: the expected similarity of the agent's action to the suggestions,
under the agent's own policy. DQN has no policy network; its policy is read off Q. We
use the Boltzmann policy of Q, ``pi_Q(a|s) = softmax(Q(s, .))_a`` (temperature 1), so the
loss becomes

    loss = huber(Q(s, a_t), y_t) - alpha * mean_s [ sum_a softmax(Q(s, .))_a T(s, a) ]

Why it is faithful: it is eq. 7 term for term with pi replaced by DQN's own (soft) policy,
whose greedy limit is the policy DQN acts with; its gradient in Q(s, a) is
``alpha * pi_Q(a|s) * (T(s, a) - E_piQ[T(s, .)])``: it raises the Q-values of actions
more similar to the suggestions than the policy's average and lowers the others, which
shifts the greedy choice towards suggested actions exactly as eq. 7 shifts pi, and it is
zero on states without a similarity row (masked out, as in PRLLPPO). The TD term is
untouched, so the regulariser biases Q by an amount of order alpha and no more.

``PRLLDQN.train`` is SB3's ``DQN.train`` copied verbatim from stable-baselines3 2.9.2 with
the added lines marked ``# PRLL`` (tests/trainer/test_prll_dqn.py diffs the two); T rides
in ``trainer.algos.buffers.PRLLReplayBuffer``.
"""

from __future__ import annotations

import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.vec_env import VecEnv
from torch.nn import functional as F

from trainer.algos.buffers import PRLLReplayBuffer
from trainer.algos.hyperparams import DQNConfig


def make_dqn(env: VecEnv, seed: int, config: DQNConfig | None = None, algo: type[DQN] = DQN, verbose: int = 0,
             **extra) -> DQN:
    """A seeded CPU DQN (or subclass, with its ``extra`` arguments), one torch thread as for PPO."""
    config = config or DQNConfig()
    th.set_num_threads(1)
    return algo(
        "MlpPolicy",
        env,
        learning_rate=config.learning_rate,
        buffer_size=config.buffer_size,
        learning_starts=config.learning_starts,
        batch_size=config.batch_size,
        gamma=config.gamma,
        train_freq=config.train_freq,
        gradient_steps=config.gradient_steps,
        target_update_interval=config.target_update_interval,
        exploration_fraction=config.exploration_fraction,
        policy_kwargs={"net_arch": list(config.net_arch)},
        seed=seed,
        device="cpu",
        verbose=verbose,
        **extra,
    )


def expected_similarity(q_values: th.Tensor, similarity: th.Tensor) -> th.Tensor:
    """``sum_a softmax(Q(s, .))_a T(s, a)`` per state: eq. 7's expectation under DQN's Boltzmann policy."""
    return (th.softmax(q_values, dim=1) * similarity).sum(dim=1)


class PRLLDQN(DQN):
    """DQN with PRLL's similarity regulariser (module docstring).

    With ``prll_alpha = 0`` it trains bit-identical weights to plain DQN (tested).

    :param prll_alpha: weight alpha of ``- alpha * sum_a softmax(Q(s, .))_a T(s, a)``
    :param similarity_fn: obs batch -> (T, mask); usually a ``trainer.algos.prll_ppo.SimilarityLookup``
    """

    def __init__(self, *args, prll_alpha: float = 0.1, similarity_fn=None, **kwargs) -> None:
        kwargs.setdefault("replay_buffer_class", PRLLReplayBuffer)
        super().__init__(*args, **kwargs)
        self.prll_alpha = prll_alpha
        self.replay_buffer.similarity_fn = similarity_fn

    # Verbatim copy of stable-baselines3 2.9.2 DQN.train; only the lines marked # PRLL are ours.
    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        # Switch to train mode (this affects batch norm / dropout)
        self.policy.set_training_mode(True)
        # Update learning rate according to schedule
        self._update_learning_rate(self.policy.optimizer)

        losses = []
        prll_regs, prll_coverage = [], []  # PRLL
        for _ in range(gradient_steps):
            # Sample replay buffer
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            # For n-step replay, discount factor is gamma**n_steps (when no early termination)
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma

            with th.no_grad():
                # Compute the next Q-values using the target network
                next_q_values = self.q_net_target(replay_data.next_observations)
                # Follow greedy policy: use the one with the highest value
                next_q_values, _ = next_q_values.max(dim=1)
                # Avoid potential broadcast issue
                next_q_values = next_q_values.reshape(-1, 1)
                # 1-step TD target
                target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values

            # Get current Q-values estimates
            current_q_values = self.q_net(replay_data.observations)
            all_q_values = current_q_values  # PRLL: Q(s, .) for every action, before the gather

            # Retrieve the q-values for the actions from the replay buffer
            current_q_values = th.gather(current_q_values, dim=1, index=replay_data.actions.long())

            # Compute Huber loss (less sensitive to outliers)
            loss = F.smooth_l1_loss(current_q_values, target_q_values)
            losses.append(loss.item())
            # PRLL eq. 7 under DQN's Boltzmann policy; samples without a similarity row contribute nothing.
            similar = expected_similarity(all_q_values, replay_data.similarity)  # PRLL
            prll_reg = -self.prll_alpha * (similar * replay_data.has_similarity).mean()  # PRLL
            prll_regs.append(prll_reg.item())  # PRLL
            prll_coverage.append(replay_data.has_similarity.mean().item())  # PRLL
            loss = loss + prll_reg  # PRLL

            # Optimize the policy
            self.policy.optimizer.zero_grad()
            loss.backward()
            # Clip gradient norm
            th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()

        # Increase update counter
        self._n_updates += gradient_steps

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", np.mean(losses))
        self.logger.record("train/prll_reg", np.mean(prll_regs))  # PRLL
        self.logger.record("train/prll_coverage", np.mean(prll_coverage))  # PRLL
