"""Default budgets and sizes, defined once: the stage configs, the CLI and the Makefile read them.

This module imports nothing heavy, so ``llmppo --help`` stays fast. The Makefile restates
a few of them in its own syntax; tests/pipeline/test_defaults.py fails when they drift.
"""

TIMESTEPS = 15000
"""PPO training budget of retrain and of every experiment cell [env steps]."""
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
JOBS = 2
"""Trainings or evaluations side by side (processes): this machine has 2 cores."""
