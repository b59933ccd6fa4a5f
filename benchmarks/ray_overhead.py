"""Ray's overhead on this machine: the same experiment grid on the local backend and on Ray, in one run.

Each round trains the grid twice from the same fresh home copy: once on the local backend
(``jobs`` worker processes) and once with ``--backend ray`` without an address, which starts
a private local Ray with ``jobs`` CPUs and stops it at the end, as a user's run does. The
ray wall time includes that start. Rounds alternate the order (local first, then ray first),
and the ratio printed is the median of the per-round ratios: this shared machine's speed
drifts by 20% within a minute (benchmarks/bench.py). Per-cell wall times (train + final
evaluation, measured inside the worker) are what the README's scaling argument reads.

Target: ray wall / local wall <= 1.1.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.stages import experiment, label, rollout  # noqa: E402


def grid(home: Path, backend: str, args) -> dict:
    """One grid run on ``backend``; wall time in all, and from the first experiment log line on (Ray up)."""
    started, up = time.time(), []

    def log(msg: str) -> None:
        if msg.startswith("experiment ") and not up:
            up.append(time.time())

    cfg = experiment.ExperimentConfig(home=str(home), env_id=args.env, methods=args.methods, seeds=args.seeds,
                                      timesteps=args.timesteps, eval_episodes=args.eval_episodes,
                                      curve_episodes=args.curve_episodes, jobs=args.jobs, backend=backend)
    result = experiment.run(cfg, log=log)
    assert result["trained"] == len(args.methods) * len(args.seeds), result
    end = time.time()
    return {"wall": end - started, "after_start": end - up[0], "cells": result["cell_seconds"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="highway-fast-v0")
    ap.add_argument("--methods", nargs="+", default=["baseline", "il"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--timesteps", type=int, default=2048, help="PPO steps per cell (default 2048)")
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--curve-episodes", type=int, default=2)
    ap.add_argument("--jobs", type=int, default=2, help="worker processes, and the local Ray's CPUs (default 2)")
    ap.add_argument("--rounds", type=int, default=2, help="rounds, alternating which backend goes first (default 2)")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="llmppo-ray-bench-") as tmp:
        base = Path(tmp) / "base"
        rollout.run(rollout.RolloutConfig(home=str(base), env_id=args.env, timesteps=256, episodes=4), log=lambda m: None)
        label.run(label.LabelConfig(home=str(base)), log=lambda m: None)
        print(f"grid: {len(args.methods)} methods x {len(args.seeds)} seeds = {len(args.methods) * len(args.seeds)} "
              f"cells of {args.timesteps} steps on {args.env}, {args.eval_episodes} evaluation episodes each, "
              f"{args.jobs} at a time")
        ratios, ratios_after, cells = [], [], {"local": [], "ray": []}
        for r in range(args.rounds):
            order = ("local", "ray") if r % 2 == 0 else ("ray", "local")
            got = {}
            for backend in order:
                home = Path(tmp) / f"{backend}-{r}"
                shutil.copytree(base, home)
                got[backend] = grid(home, backend, args)
                cells[backend] += list(got[backend]["cells"].values())
                shutil.rmtree(home)
            ratios.append(got["ray"]["wall"] / got["local"]["wall"])
            ratios_after.append(got["ray"]["after_start"] / got["local"]["after_start"])
            print(f"round {r + 1} ({' then '.join(order)}): local {got['local']['wall']:.1f} s, "
                  f"ray {got['ray']['wall']:.1f} s ({got['ray']['wall'] - got['ray']['after_start']:.1f} s of it "
                  f"starting Ray); ratio {ratios[-1]:.3f}")
            for backend in ("local", "ray"):
                print(f"  per-cell s on {backend}: " + ", ".join(f"{n} {s:.1f}" for n, s in got[backend]["cells"].items()))
    print(f"per-cell mean: local {statistics.mean(cells['local']):.1f} s, ray {statistics.mean(cells['ray']):.1f} s")
    print(f"ratio ray wall / local wall (median of {args.rounds} rounds): {statistics.median(ratios):.3f} "
          f"(target <= 1.1); without Ray's start: {statistics.median(ratios_after):.3f}")


if __name__ == "__main__":
    main()
