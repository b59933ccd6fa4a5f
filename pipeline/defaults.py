"""Default budgets and sizes, defined once: the stage configs, the CLI and the Makefile read them.

This module imports nothing heavy, so ``llmppo --help`` stays fast. The Makefile restates
a few of them in its own syntax; tests/pipeline/test_defaults.py fails when they drift.
"""

from labels.preferences import DEFAULT_PREFERENCE

TIMESTEPS = 10000
"""PPO training budget of retrain and of every experiment cell [env steps] on highway-v0.

What 2 cores can train for 5 seeds x 4 methods in a session (the grid took 50 minutes). It is
short of where the baseline stops improving: on the validation seeds its env return is flat
from 2.5k to 12.8k steps and peaks near 25k (benchmarks/baseline_budget.py, one seed; README
"Choosing the budget"), so results at this budget compare methods early in training."""
ROLLOUT_TIMESTEPS = TIMESTEPS
"""The rollout's baseline PPO: the same budget, so `make retrain`'s baseline row is a fair one."""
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
"""The headline grid (issue 10): what 2 cores can train at 5 seeds; the other methods run at 3 seeds
in a second experiment (README)."""
ROUNDS = 3
"""Labelling rounds after round 0 (`llmppo rounds`): issue 15 asks for coverage within three."""
JOBS = 2
"""Trainings or evaluations side by side (processes): this machine has 2 cores."""
BACKEND = "local"
"""Where cells and evaluations run: local (a process pool on this machine) or ray (pipeline/backends.py)."""

# The guidance weights of the methods (RetrainConfig and `llmppo retrain` read them; an
# experiment's --sweep varies them). A weight chosen by comparing runs is chosen on the
# validation seeds (labels/vocab.py VALIDATION), never on the evaluation seeds.
BETA = 0.3
"""Imitation weight beta (LLM-PPO eq. 1)."""
ALPHA = 0.2
"""Imitation penalty ratio alpha: a non-expert action costs beta * alpha (eq. 1)."""
BETA_SCHEDULE = "linear"
"""How beta decays over training (trainer/guidance.py SCHEDULES)."""
BETA_FINAL = 0.25
"""beta at the end of training, as a fraction of beta. Chosen on the validation seeds for the default
policy observation, scene (experiment ``select-scene``, README "Choosing the schedules on the scene"); on
Kinematics the same choice gave 0 (experiment ``beta``), which the Kinematics rows were trained with."""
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
validation seeds between the authors' wrapper default 0.5 and 0.75 (experiment ``select-ellm``)."""
KICK_LAMBDA = 1.0
"""bc+ppo: weight of the cross-entropy to the teacher's action after the value warm-up, decaying
linearly to KICK_FINAL * KICK_LAMBDA by the end of training (trainer/kickstart.py)."""
KICK_FINAL = 0.25
"""bc+ppo: the cross-entropy weight at the end of training, as a fraction of KICK_LAMBDA. Chosen on the
validation seeds (experiment ``select-scene``, README "Choosing the schedules on the scene")."""
KICK_WARMUP = 0.08
"""bc+ppo: the share of the training budget spent on value-only updates first (2000 of 25000 steps), counted
in the budget."""
