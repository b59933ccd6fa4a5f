"""SAC on highway-env's ContinuousAction, plain and with PRLL's regulariser in the actor.

PRLL ran its method on SAC with continuous steering and speed. Eq. 7 adds
``- alpha * E_{a ~ pi(.|s)}[T(s, a)]`` to the policy's objective, so SAC's actor minimises

    E_s [ E_{a ~ pi}[ ent_coef * log pi(a|s) - Q(s, a) ] - alpha * E_{a ~ pi}[T(s, a)] ]

T(s, a) is a lookup: the action captioner (labels/caption/action.py) reads a continuous
action as one of the five meta-actions m(a), and T(s, a) is the stored similarity row's
entry T(s, m(a)). It is piecewise constant in a, so it has no gradient in a and the
reparameterised sample that carries ``Q`` to the actor carries nothing of T.

How the term reaches the actor: T is constant on each of the five caption regions, so the
expectation is a finite sum, ``E_pi[T(s, a)] = sum_m P_pi(m | s) T(s, m)``, where
``P_pi(m | s)`` is the probability mass SAC's squashed Gaussian puts on region m. The
regions are products of intervals in (acceleration, steering) and the Gaussian is
diagonal, so each mass is a product of normal CDFs at ``atanh`` of the thresholds, exact
and differentiable in the actor's mean and standard deviation. The gradient flows through
the region probabilities, as it flows through pi(a|s) in PRLLPPO.

Why that is faithful: with discrete actions eq. 7 is ``sum_a pi(a|s) T(s, a)``; here it is
the same sum over the only distinctions T can make (the captioned meta-actions), with
pi(m|s) the policy's exact probability of acting as m. Nothing is sampled, so it adds no
variance; a score-function estimate ``T(s, a) * grad log pi(a|s)`` would have the same
expectation and only more noise.

``PRLLSAC.train`` is SB3's ``SAC.train`` copied verbatim from stable-baselines3 2.9.2, the
added lines marked ``# PRLL`` (tests/trainer/test_prll_sac.py diffs the two); T rides in
``trainer.algos.buffers.PRLLReplayBuffer``.
"""

from __future__ import annotations

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.common.vec_env import VecEnv
from torch.nn import functional as F

from labels.caption import action as ac
from labels.vocab import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, N_ACTIONS, SLOWER
from trainer.algos.buffers import PRLLReplayBuffer
from trainer.algos.hyperparams import SACConfig


def make_sac(env: VecEnv, seed: int, config: SACConfig | None = None, algo: type[SAC] = SAC, verbose: int = 0,
             **extra) -> SAC:
    """A seeded CPU SAC (or subclass, with its ``extra`` arguments), one torch thread as for PPO."""
    config = config or SACConfig()
    th.set_num_threads(1)
    return algo(
        "MlpPolicy",
        env,
        learning_rate=config.learning_rate,
        buffer_size=config.buffer_size,
        learning_starts=config.learning_starts,
        batch_size=config.batch_size,
        tau=config.tau,
        gamma=config.gamma,
        train_freq=config.train_freq,
        gradient_steps=config.gradient_steps,
        policy_kwargs={"net_arch": list(config.net_arch)},
        seed=seed,
        device="cpu",
        verbose=verbose,
        **extra,
    )


# The four interval edges of the caption regions on the pre-tanh axis, and the dimension of each.
_EDGES = th.tensor(np.arctanh([-ac.STEER_STRAIGHT, ac.STEER_STRAIGHT, -ac.ACCEL_HOLD, ac.ACCEL_HOLD]), dtype=th.float32)
_EDGE_DIMS = th.tensor([ac.STEER, ac.STEER, ac.ACCEL, ac.ACCEL])
assert (LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER) == tuple(range(N_ACTIONS))  # the column order below


def region_probabilities(mean: th.Tensor, std: th.Tensor) -> th.Tensor:
    """P(m | s) for the five meta-action regions of labels/caption/action.py, (batch, 5).

    ``mean`` and ``std`` are the pre-tanh Gaussian's, (batch, 2) in (acceleration, steering)
    order; SAC acts with ``tanh(u)``, so ``P(a_i < t) = Phi((atanh(t) - mean_i) / std_i)``.
    This runs every gradient step, and at a batch of 256 its cost is the count of autograd
    ops, not arithmetic: one CDF call for the four edges, one ``index_select`` per input and
    one ``unbind`` (a column select per use costs a backward op each). Forward values and
    gradients are bit-identical to the plain column-by-column formula
    (tests/trainer/test_prll_sac.py keeps it as the reference).
    """
    cdf = th.special.ndtr((_EDGES - mean.index_select(1, _EDGE_DIMS)) / std.index_select(1, _EDGE_DIMS))
    steer_lo, steer_hi, accel_lo, accel_hi = cdf.unbind(1)  # P(steer < -t), P(steer < t), P(accel < -h), P(accel < h)
    left, straight, right = steer_lo, steer_hi - steer_lo, 1.0 - steer_hi
    slower, faster, idle = straight * accel_lo, straight * (1.0 - accel_hi), straight * (accel_hi - accel_lo)
    return th.stack([left, idle, right, faster, slower], dim=1)  # LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER


class PRLLSAC(SAC):
    """SAC with PRLL's similarity regulariser in the actor objective (module docstring).

    With ``prll_alpha = 0`` it trains bit-identical weights to plain SAC (tested).

    :param prll_alpha: weight alpha of ``- alpha * sum_m P_pi(m|s) T(s, m)``
    :param similarity_fn: obs batch -> (T over the meta-actions, mask); usually a ``SimilarityLookup``
    """

    def __init__(self, *args, prll_alpha: float = 0.1, similarity_fn=None, **kwargs) -> None:
        kwargs.setdefault("replay_buffer_class", PRLLReplayBuffer)
        super().__init__(*args, **kwargs)
        space = self.action_space
        if not (isinstance(space, spaces.Box) and space.shape == (2,) and np.all(space.low == -1)
                and np.all(space.high == 1)):  # the captioner's thresholds are on this box
            raise TypeError(f"PRLL on SAC needs highway-env's ContinuousAction Box(-1, 1, (2,)), got {space}")
        if self.use_sde:
            raise TypeError("PRLL on SAC reads the actor's diagonal Gaussian; gSDE is not supported")
        self.prll_alpha = prll_alpha
        self.replay_buffer.similarity_fn = similarity_fn

    # Verbatim copy of stable-baselines3 2.9.2 SAC.train; only the lines marked # PRLL are ours.
    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        # Switch to train mode (this affects batch norm / dropout)
        self.policy.set_training_mode(True)
        # Update optimizers learning rate
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]

        # Update learning rate according to lr schedule
        self._update_learning_rate(optimizers)

        ent_coef_losses, ent_coefs = [], []
        actor_losses, critic_losses = [], []
        prll_regs, prll_coverage = [], []  # PRLL

        for gradient_step in range(gradient_steps):
            # Sample replay buffer
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            # For n-step replay, discount factor is gamma**n_steps (when no early termination)
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma

            # We need to sample because `log_std` may have changed between two gradient steps
            if self.use_sde:
                self.actor.reset_noise()

            # Action by the current actor for the sampled state
            actions_pi, log_prob = self.actor.action_log_prob(replay_data.observations)
            log_prob = log_prob.reshape(-1, 1)
            pi_dist = self.actor.action_dist.distribution  # PRLL: pi(.|s) before the target pass replaces it

            ent_coef_loss = None
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                # Important: detach the variable from the graph
                # so we don't change it with other losses
                # see https://github.com/rail-berkeley/softlearning/issues/60
                ent_coef = th.exp(self.log_ent_coef.detach())
                assert isinstance(self.target_entropy, float)
                ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
                ent_coef_losses.append(ent_coef_loss.item())
            else:
                ent_coef = self.ent_coef_tensor

            ent_coefs.append(ent_coef.item())

            # Optimize entropy coefficient, also called
            # entropy temperature or alpha in the paper
            if ent_coef_loss is not None and self.ent_coef_optimizer is not None:
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                self.ent_coef_optimizer.step()

            with th.no_grad():
                # Select action according to policy
                next_actions, next_log_prob = self.actor.action_log_prob(replay_data.next_observations)
                # Compute the next Q values: min over all critics targets
                next_q_values = th.cat(self.critic_target(replay_data.next_observations, next_actions), dim=1)
                next_q_values, _ = th.min(next_q_values, dim=1, keepdim=True)
                # add entropy term
                next_q_values = next_q_values - ent_coef * next_log_prob.reshape(-1, 1)
                # td error + entropy term
                target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values

            # Get current Q-values estimates for each critic network
            # using action from the replay buffer
            current_q_values = self.critic(replay_data.observations, replay_data.actions)

            # Compute critic loss
            critic_loss = 0.5 * sum(F.mse_loss(current_q, target_q_values) for current_q in current_q_values)
            assert isinstance(critic_loss, th.Tensor)  # for type checker
            critic_losses.append(critic_loss.item())  # type: ignore[union-attr]

            # Optimize the critic
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            # Compute actor loss
            # Alternative: actor_loss = th.mean(log_prob - qf1_pi)
            # Min over all critic networks
            q_values_pi = th.cat(self.critic(replay_data.observations, actions_pi), dim=1)
            min_qf_pi, _ = th.min(q_values_pi, dim=1, keepdim=True)
            actor_loss = (ent_coef * log_prob - min_qf_pi).mean()
            actor_losses.append(actor_loss.item())
            # PRLL eq. 7: E_pi[T(s, a)] as the sum over the caption regions; rows without T contribute nothing.
            probs = region_probabilities(pi_dist.mean, pi_dist.stddev)  # PRLL
            similar = (probs * replay_data.similarity).sum(dim=1)  # PRLL
            prll_reg = -self.prll_alpha * (similar * replay_data.has_similarity).mean()  # PRLL
            prll_regs.append(prll_reg.item())  # PRLL
            prll_coverage.append(replay_data.has_similarity.mean().item())  # PRLL
            actor_loss = actor_loss + prll_reg  # PRLL

            # Optimize the actor
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()

            # Update target networks
            if gradient_step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                # Copy running stats, see GH issue #996
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

        self._n_updates += gradient_steps

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", np.mean(ent_coefs))
        self.logger.record("train/actor_loss", np.mean(actor_losses))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        if len(ent_coef_losses) > 0:
            self.logger.record("train/ent_coef_loss", np.mean(ent_coef_losses))
        self.logger.record("train/prll_reg", np.mean(prll_regs))  # PRLL
        self.logger.record("train/prll_coverage", np.mean(prll_coverage))  # PRLL
