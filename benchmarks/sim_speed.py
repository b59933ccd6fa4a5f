"""Speed-up of the fast simulation core over stock highway-env, and the long equivalence check.

For each env, plays the same episodes (fixed action sequences, seeds 0..N-1) under both
simulators, alternating stock and fast episode by episode so that machine drift hits both
alike, and checks that every observation, reward and end flag is identical bit for bit.
Prints the ratio stock time / fast time, measured in this one run (time inside reset() and
step() only). Exit code 1 if any trajectory differs or a ratio is under its floor.

    .venv/bin/python benchmarks/sim_speed.py --episodes 20
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trainer.env import EPISODE_STEPS  # noqa: E402
from trainer.sim_check import first_difference, fixed_actions, record  # noqa: E402

FLOORS = {"highway-v0": 3.0, "highway-fast-v0": 1.5}  # issue #5: at least 3x and 1.5x


def measure(env_id: str, episodes: int) -> tuple[float, int, int, list[str]]:
    stock_s = fast_s = 0.0
    steps = crashes = 0
    problems = []
    for seed in range(episodes):
        actions = fixed_actions(seed, EPISODE_STEPS)
        stock = record(env_id, "stock", seed, actions, episodes=1)
        fast = record(env_id, "fast", seed, actions, episodes=1)
        stock_s += stock.seconds
        fast_s += fast.seconds
        steps += len(stock.rewards)
        crashes += any(stock.crashed)
        diff = first_difference(stock, fast)
        if diff:
            problems.append(f"{env_id} seed {seed}: {diff}")
    return stock_s / fast_s, steps, crashes, problems


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20, help="episodes per env (default 20)")
    ap.add_argument("--env", action="append", choices=sorted(FLOORS), help="env(s) to measure (default both)")
    args = ap.parse_args()
    failed = False
    for env_id in args.env or ["highway-v0", "highway-fast-v0"]:
        ratio, steps, crashes, problems = measure(env_id, args.episodes)
        same = "identical" if not problems else f"{len(problems)} DIFFER"
        print(f"{env_id}: fast / stock speed-up {ratio:.2f}x over {args.episodes} episodes "
              f"({steps} steps, {crashes} crashed), trajectories {same} (floor {FLOORS[env_id]}x)")
        for p in problems:
            print("  " + p)
        failed |= bool(problems) or ratio < FLOORS[env_id]
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
