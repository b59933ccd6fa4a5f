"""Where does the baseline stop improving? PPO on the env reward alone, evaluated on the
validation seeds (labels/vocab.py: never the evaluation seeds) every ``--every`` steps.

The experiment's training budget is read off this curve: the first budget after
which env return and SR stop rising beyond their noise. Prints one row per point and a
JSON line at the end; the figures behind the README's choice come from this command.

    python benchmarks/baseline_budget.py --env highway-v0 --timesteps 24000 --every 2048 --seeds 0 1
"""

from __future__ import annotations

import argparse
import json
import time

from labels.vocab import VALIDATION
from trainer.algos.ppo import make_ppo
from trainer.envs.factory import DEFAULT_SIM, EPISODE_STEPS, make_env, make_vec_env
from trainer.eval.callbacks import LearningCurve


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="highway-v0")
    ap.add_argument("--timesteps", type=int, default=24000)
    ap.add_argument("--every", type=int, default=2048)
    ap.add_argument("--episodes", type=int, default=20, help="validation episodes per point")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--sim", default=DEFAULT_SIM)
    args = ap.parse_args()
    curves = {}
    for seed in args.seeds:
        started = time.time()
        venv = make_vec_env(args.env, n_envs=1, seed=seed, max_steps=EPISODE_STEPS, sim=args.sim)
        model = make_ppo(venv, seed=seed)
        curve = LearningCurve(lambda: make_env(args.env, EPISODE_STEPS, sim=args.sim), args.every, args.episodes,
                              seeds=VALIDATION)
        model.learn(args.timesteps, callback=[curve])
        curves[seed] = curve.points
        print(f"seed {seed}: {args.timesteps} steps in {time.time() - started:.0f} s", flush=True)
        print(f"{'steps':>7} {'SR%':>6} {'speed':>6} {'return':>7} {'SS_mean':>7}")
        for p in curve.points:
            print(f"{p['timesteps']:>7} {p['sr']:>6.1f} {p['mean_speed']:>6.2f} {p['mean_return']:>7.2f} {p['ss_mean']:>7.2f}",
                  flush=True)
    print(json.dumps({"env": args.env, "episodes": args.episodes, "seed_base": VALIDATION.base, "curves": curves}))


if __name__ == "__main__":
    main()
