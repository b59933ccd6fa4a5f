"""Default budgets and sizes, defined once: the stage configs, the CLI and the Makefile read them.

This module imports nothing heavy, so ``llmppo --help`` stays fast. The Makefile restates
a few of them in its own syntax; tests/pipeline/test_defaults.py fails when they drift.
"""

from labels.teachers.preferences import DEFAULT_PREFERENCE
from labels.vocab import DQN, PPO, SAC

HOME = "artifacts"
"""The artifacts folder every command uses without ``--home`` or ``LLMPPO_HOME`` (the Makefile's ``LLMPPO_HOME``)."""
TIMESTEPS = 10000
"""PPO training budget of retrain [env steps]: what 2 cores train for 5 seeds x 4 methods in a session,
short of where the baseline stops improving (docs/experiments.md, "Choosing the budget")."""
ROLLOUT_TIMESTEPS = TIMESTEPS
"""The rollout's baseline PPO: the same budget, so `make retrain`'s baseline row is a fair one."""
LABEL_TASKS = ("expert", "critic")
"""What ``llmppo label`` asks without ``--tasks`` or ``--for``: il, rs and bc's labels (``make label`` asks ``--for`` its methods)."""
ROLLOUT_EPISODES = 40
"""Episodes rolled out (and so labelled)."""
EVAL_EPISODES = 50
"""Evaluation episodes per policy (the evaluation seeds 10000+i)."""
EXPERIMENT_SEEDS = (0, 1, 2, 3, 4)
"""Training seeds of an experiment: five, so that a difference can be told from the spread."""
CURVE_EPISODES = 10
"""Learning-curve episodes per point (the curve seeds 40000+i)."""
CURVE_POINTS = 5
"""Learning-curve points after step 0 when no interval is given (one every timesteps / 5)."""
EXPERIMENT_METHODS = ("baseline", "il", "rs", "prll")
"""The headline grid: what 2 cores can train at 5 seeds."""
ROUNDS = 3
"""Labelling rounds after round 0 (`llmppo rounds`)."""
JOBS = 2
"""Trainings or evaluations side by side (processes): this machine has 2 cores."""
BACKEND = "local"
"""Where cells and evaluations run: local (a process pool on this machine) or ray (pipeline/infra/backends.py)."""

# The guidance weights of the methods (RetrainConfig and `llmppo retrain` read them; an
# experiment's --sweep varies them). A weight chosen by comparing runs is chosen on the
# validation seeds (labels/vocab.py VALIDATION), never on the evaluation seeds.
BETA = 0.3
"""Imitation weight beta (LLM-PPO eq. 1)."""
ALPHA = 0.2
"""Imitation penalty ratio alpha: a non-expert action costs beta * alpha (eq. 1)."""
BETA_SCHEDULE = "linear"
"""How beta decays over training (trainer/guidance/wrappers.py SCHEDULES)."""
BETA_FINAL = 0.25
"""beta at the end of training, as a fraction of beta; chosen on the validation seeds for the scene
observation (docs/experiments.md, "Choosing the schedules on the scene")."""
SHAPING_GAMMA = 0.3
"""Reward-shaping weight gamma (LLM-PPO eq. 2)."""
PRLL_ALPHA = 0.1
"""PRLL regulariser weight alpha: loss - alpha * sum_a pi(a|s) T(s, a)."""
SIGMA = 0.5
"""PRLL preference reward weight sigma in [0, 1]."""
PREFERENCE = DEFAULT_PREFERENCE
"""PRLL preference whose verdicts prll-rs rewards (and that the label stage asks about)."""
ELLM_WEIGHT = 1.0
"""ELLM similarity reward weight (ELLM adds T at weight 1)."""
ELLM_THRESHOLD = 0.75
"""ELLM: a suggestion counts as achieved, and pays its cosine, only above this similarity; chosen on the
validation seeds between the authors' wrapper default 0.5 and 0.75 (docs/experiments.md, "ELLM's threshold")."""
KICK_LAMBDA = 1.0
"""bc+ppo: weight of the cross-entropy to the teacher's action after the value warm-up, decaying
linearly to KICK_FINAL * KICK_LAMBDA by the end of training (trainer/algos/kickstart.py)."""
KICK_FINAL = 0.25
"""bc+ppo: the cross-entropy weight at the end of training, as a fraction of KICK_LAMBDA; chosen on the
validation seeds (docs/experiments.md, "Choosing the schedules on the scene")."""
KICK_WARMUP = 0.08
"""bc+ppo: the share of the training budget spent on value-only updates first (2000 of 25000 steps), counted
in the budget."""

N_ENVS = {PPO: 2, DQN: 1, SAC: 1}
"""Envs a training of each backbone steps at once unless ``--n-envs`` says otherwise, as RL Zoo
keeps ``n_envs`` among each algorithm's hyperparameters. Above 1, PPO's rollout per env shrinks
so that an update still sees ``PPOConfig.n_steps`` steps (DQN and SAC take that many more
gradient steps per vector step), and the fast simulator steps the envs as one batch
(trainer/envs/batched.py). PPO's 2 was chosen on the validation seeds (docs/experiments.md,
"Training on several envs at once"); DQN's and SAC's stay 1, no validation grid has chosen another."""


def n_envs_of(algo: str, n_envs: int | None = None) -> int:
    """``n_envs`` where given, else the default of backbone ``algo``."""
    return N_ENVS[algo] if n_envs is None else n_envs
