"""Speed of N fast highway-v0 envs stepped as one batch (trainer/envs/batched.py), per core.

Every figure is a ratio measured in this one run, its parts alternating round by round so
that the machine's drift hits all alike (absolute times here are noisy, +-50%):

1. Simulator: one stock highway-env env against ``BatchedVecEnv`` at each N of ``--n``,
   all driven by the same closed-loop rule (``cautious_policy``), env steps per second.
   Env 0 of every batch has the stock env's seed, so its trajectory must be the stock one,
   bit for bit, over the steps both ran (checked).
2. PPO training: plain SB3 PPO on stock highway-env (1 env) against our trainer on N batched
   fast envs (``n_steps / N`` per env: the same update size), env steps per second,
   timed end to end: env and model construction included.
3. DQN and SAC training (``--off-policy``) on N batched fast envs against the same on 1,
   env steps per second, start-up included; at N envs each vector step takes N times the
   gradient steps (``RetrainConfig.algo_config``), so the gradient work per env step stays.
4. Peak memory of a short training at each N, each in a fresh process (ratio to N = 1).
5. The cProfile of the largest batch: what is left.

    .venv/bin/python benchmarks/batch_speed.py
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trainer.envs.fastsim.equivalence import cautious_policy  # noqa: E402

ENV = "highway-v0"
SEED = 20000


def _venv(sim: str, n: int, actions: str = "discrete"):
    from trainer.envs.factory import make_vec_env

    return make_vec_env(ENV, n_envs=n, seed=SEED, sim=sim, actions=actions)


def drive(venv, steps: int) -> tuple[float, list[bytes]]:
    """``steps`` vector steps of the closed-loop rule; (seconds, env 0's observations as bytes)."""
    started = time.perf_counter()
    obs = venv.reset()
    first = [obs[0].tobytes()]
    for _ in range(steps):
        actions = np.array([cautious_policy(o) for o in obs])
        obs, _, dones, infos = venv.step(actions)
        first.append((infos[0]["terminal_observation"] if dones[0] else obs[0]).tobytes())
    return time.perf_counter() - started, first


def measure_simulator(ns: list[int], steps: int, rounds: int) -> tuple[dict, bool]:
    seconds = {"stock": 0.0, **{n: 0.0 for n in ns}}
    env_steps = {"stock": 0, **{n: 0 for n in ns}}
    same = True
    for r in range(rounds):
        t, stock_trace = drive(_venv("stock", 1), steps)
        seconds["stock"] += t
        env_steps["stock"] += steps
        for n in ns:
            vec_steps = max(steps, 4 * steps // n)  # enough env steps that small N is timed as long
            t, trace = drive(_venv("fast", n), vec_steps)
            seconds[n] += t
            env_steps[n] += vec_steps * n
            same &= trace[: steps + 1] == stock_trace
        line = ", ".join(f"N={n} {env_steps[n] / seconds[n]:.1f}" for n in ns)
        print(f"  simulator round {r + 1}: stock {env_steps['stock'] / seconds['stock']:.1f}, {line} env steps/s "
              "(cumulative)", flush=True)
    return {k: env_steps[k] / seconds[k] for k in seconds}, same


def _train(sim: str, n: int, steps: int, algo: str = "ppo") -> float:
    """Seconds to build the envs and the model of backbone ``algo`` and train ``steps`` env steps,
    with the per-env hyperparameters retrain uses at ``n`` envs."""
    from pipeline.methods import ALGOS
    from pipeline.stages.retrain import RetrainConfig
    from trainer.algos.registry import BACKBONES

    started = time.perf_counter()
    venv = _venv(sim, n, ALGOS[algo].actions)
    config = RetrainConfig(method="baseline", algo=algo, env_id=ENV, n_envs=n).algo_config
    model = BACKBONES[algo].make(venv, seed=0, config=config)
    model.learn(steps)
    venv.close()
    return time.perf_counter() - started


def measure_ppo(ns: list[int], stock_steps: int, fast_steps: int, rounds: int) -> dict:
    seconds = {"stock": 0.0, **{n: 0.0 for n in ns}}
    for r in range(rounds):
        seconds["stock"] += _train("stock", 1, stock_steps)
        for n in ns:
            seconds[n] += _train("fast", n, fast_steps)
        rates = {k: (stock_steps if k == "stock" else fast_steps) * (r + 1) / s for k, s in seconds.items()}
        print("  ppo round {}: ".format(r + 1) + ", ".join(f"{k} {v:.1f}" for k, v in rates.items())
              + " steps/s (cumulative)", flush=True)
    return rates


def measure_off_policy(algos: list[str], ns: list[int], steps: int, rounds: int) -> dict:
    """Env steps/s of each off-policy backbone at each N (the first N is the reference)."""
    seconds = {a: {n: 0.0 for n in ns} for a in algos}
    for r in range(rounds):
        for algo in algos:
            for n in ns:
                seconds[algo][n] += _train("fast", n, steps, algo)
        print(f"  off-policy round {r + 1}: " + "; ".join(
            f"{a} " + ", ".join(f"N={n} {steps * (r + 1) / s:.1f}" for n, s in seconds[a].items()) for a in algos)
            + " steps/s (cumulative)", flush=True)
    return {a: {n: steps * rounds / s for n, s in by_n.items()} for a, by_n in seconds.items()}


def peak_memory(n: int, steps: int) -> tuple[int, int]:
    """Memory of a fresh process that trains ``steps`` at ``n`` envs [KiB]: its peak resident
    set (imports included), and the peak of what the training itself allocates in Python and
    numpy (``tracemalloc``, from env construction on)."""
    code = ("import resource, sys, tracemalloc; sys.path.insert(0, %r); from benchmarks.batch_speed import _train; "
            "import torch, stable_baselines3, highway_env; tracemalloc.start(); _train('fast', %d, %d); "
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, tracemalloc.get_traced_memory()[1] // 1024)"
            ) % (str(ROOT), n, steps)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    rss, traced = out.stdout.strip().splitlines()[-1].split()
    return int(rss), int(traced)


def profile(n: int, steps: int, top: int = 15) -> str:
    venv = _venv("fast", n)
    profiler = cProfile.Profile()
    profiler.enable()
    drive(venv, steps)
    profiler.disable()
    out = io.StringIO()
    pstats.Stats(profiler, stream=out).sort_stats("tottime").print_stats(top)
    lines = [line.replace(str(ROOT) + "/", "") for line in out.getvalue().splitlines() if line.strip()]
    start = next(i for i, line in enumerate(lines) if line.lstrip().startswith("ncalls"))
    return "\n".join("  " + line for line in [lines[0].strip()] + lines[start:])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", default="1,4,8,16", help="batch sizes (default 1,4,8,16)")
    ap.add_argument("--steps", type=int, default=60, help="stock simulator steps per round (default 60)")
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds (default 2)")
    ap.add_argument("--ppo-stock-steps", type=int, default=256, help="stock PPO steps per round (default 256)")
    ap.add_argument("--ppo-steps", type=int, default=2048, help="fast PPO steps per round and N (default 2048)")
    ap.add_argument("--off-policy", default="dqn,sac", help="off-policy backbones timed at N against 1 ('' for none)")
    ap.add_argument("--off-policy-steps", type=int, default=1024, help="their env steps per round and N (default 1024)")
    ap.add_argument("--out", type=Path, help="also write the figures as JSON here")
    args = ap.parse_args()
    ns = [int(n) for n in args.n.split(",")]
    load = Path("/proc/loadavg").read_text().split()[0] if Path("/proc/loadavg").exists() else "?"
    print(f"{ENV}, per core (one process), load average {load} at the start", flush=True)

    sim, same = measure_simulator(ns, args.steps, args.rounds)
    print("simulator, env steps/s against one stock env: " + ", ".join(
        f"N={n} {sim[n] / sim['stock']:.2f}x ({sim[n]:.1f})" for n in ns)
        + f"; stock {sim['stock']:.1f}; env 0 of every batch {'identical to' if same else 'DIFFERS from'} stock",
        flush=True)
    ppo = measure_ppo(ns, args.ppo_stock_steps, args.ppo_steps, args.rounds)
    print("PPO training (start-up included) against plain SB3 PPO on one stock env: " + ", ".join(
        f"n_envs={n} {ppo[n] / ppo['stock']:.2f}x ({ppo[n]:.1f})" for n in ns) + f"; stock {ppo['stock']:.1f} steps/s",
        flush=True)
    algos = [a for a in args.off_policy.split(",") if a]
    off = measure_off_policy(algos, ns, args.off_policy_steps, args.rounds) if algos else {}
    for algo, rates in off.items():
        print(f"{algo.upper()} training (start-up included) on N batched envs against 1: " + ", ".join(
            f"n_envs={n} {rates[n] / rates[ns[0]]:.2f}x ({rates[n]:.1f})" for n in ns) + " steps/s", flush=True)
    memory = {n: peak_memory(n, 512) for n in (ns[0], ns[-1])}
    (rss_hi, traced_hi), (rss_lo, traced_lo) = memory[ns[-1]], memory[ns[0]]
    print(f"peak memory of a 512-step training, N={ns[-1]} / N={ns[0]}: process {rss_hi / rss_lo:.2f}x "
          f"({rss_hi // 1024} / {rss_lo // 1024} MiB, imports included), what the training allocates "
          f"{traced_hi / traced_lo:.2f}x ({traced_hi // 1024} / {traced_lo // 1024} MiB)", flush=True)
    print(f"profile of {4 * args.steps // ns[-1]} vector steps at N={ns[-1]}, top 15 by own time:")
    print(profile(ns[-1], max(4 * args.steps // ns[-1], 8)), flush=True)
    if args.out:
        args.out.write_text(json.dumps({"load": load, "simulator": {str(k): v for k, v in sim.items()},
                                        "ppo": {str(k): v for k, v in ppo.items()},
                                        "off_policy": {a: {str(k): v for k, v in r.items()} for a, r in off.items()},
                                        "peak_memory_kib": {str(k): v for k, v in memory.items()},
                                        "identical": same}, indent=1))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
