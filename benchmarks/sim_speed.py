"""Speed-up of the fast simulation core over stock highway-env, with its equivalence check.

Every figure is a ratio measured in this one run, stock and fast alternating so that the
machine's drift hits both alike (absolute times here are noisy, +-50%):

1. PPO training (highway-v0): plain SB3 PPO on stock highway-env against our trainer
   (``trainer.algos.ppo.make_ppo`` on ``make_vec_env(sim="fast")``), same hyperparameters and
   seed, ``--ppo-rounds`` rounds of ``--ppo-steps`` steps each, alternating. Both train
   exactly the same weights (checked after every round), so the ratio is pure speed.
2. The fast model trains on to ``--policy-steps`` (untimed): the trained policy below.
3. Simulator (highway-v0): ``--episodes`` full episodes driven by that policy
   (deterministic actions), stock and fast alternating, every observation, action, reward
   and end flag compared bit for bit; time inside reset() and step() only.
4. The cProfile of ``--profile-episodes`` such fast episodes: top entries by own time.
5. highway-fast-v0: fixed random action sequences (episodes crash early).

Exit code 1 if any trajectory or weight differs or a ratio is under its floor. ``--env`` runs
parts 1-4 on another env; ``--smoke`` runs every part at tiny budgets on highway-fast-v0 (stock
highway-v0 takes about a second a step on this machine), checks the trajectories and weights but
no floor (its ratios mean nothing; tests/test_benchmarks.py runs it so the script cannot rot).

    .venv/bin/python benchmarks/sim_speed.py --episodes 20
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from labels.vocab import EVALUATION, SUPPORTED_ENVS  # noqa: E402
from trainer.algos.hyperparams import PPOConfig  # noqa: E402
from trainer.envs.factory import EPISODE_STEPS  # noqa: E402
from trainer.envs.fastsim.equivalence import first_difference, fixed_actions, record, record_policy, sb3_policy  # noqa: E402

PAPER_ENV = "highway-v0"
FLOORS = {"highway-v0": 10.0, "highway-fast-v0": 1.5, "ppo": 8.0}  # the speed-ups each part of the fast core was accepted at
POLICY_SEED_BASE = EVALUATION.base  # labels/vocab.py: episodes the policy never trained on
SMOKE = {"env": "highway-fast-v0", "episodes": 1, "ppo_steps": 16, "ppo_n_steps": 16, "ppo_rounds": 1,
         "policy_steps": 0, "profile_episodes": 1}
"""``--smoke``: the budgets of a run that only checks the script works (overriding the flags)."""


def _global_rngs(state=None):
    """Get (no argument) or set the global RNG states SB3 draws from."""
    import random

    import numpy as np
    import torch

    if state is None:
        return torch.get_rng_state(), np.random.get_state(), random.getstate()
    torch.set_rng_state(state[0])
    np.random.set_state(state[1])
    random.setstate(state[2])


def measure_ppo(rounds: int, steps: int, env_id: str = PAPER_ENV, config: PPOConfig | None = None):
    """Alternating PPO rounds; returns (stock s, fast s, steps each, weights identical, fast model)."""
    import torch

    from trainer.algos.ppo import make_ppo
    from trainer.envs.factory import make_vec_env

    models, envs, rng_states, seconds = {}, {}, {}, {"stock": 0.0, "fast": 0.0}
    for sim in ("stock", "fast"):
        envs[sim] = make_vec_env(env_id, seed=0, sim=sim)
        models[sim] = make_ppo(envs[sim], seed=0, config=config)
        rng_states[sim] = _global_rngs()  # SB3 samples from the global torch/numpy RNGs:
    same = True                            # each model gets its own, as if it ran alone
    for r in range(rounds):
        for sim in ("stock", "fast"):
            _global_rngs(rng_states[sim])
            started = time.perf_counter()
            models[sim].learn(steps, reset_num_timesteps=(r == 0))
            seconds[sim] += time.perf_counter() - started
            rng_states[sim] = _global_rngs()
        pairs = zip(models["stock"].policy.state_dict().values(), models["fast"].policy.state_dict().values())
        same &= all(torch.equal(a, b) for a, b in pairs)
        print(f"  ppo round {r + 1}: stock {steps / seconds['stock'] * (r + 1):.1f} steps/s, "
              f"fast {steps / seconds['fast'] * (r + 1):.1f} steps/s (cumulative)", flush=True)
    envs["stock"].close()
    return seconds["stock"], seconds["fast"], models["fast"].num_timesteps, same, models["fast"]


def measure_policy_episodes(policy, episodes: int, env_id: str = PAPER_ENV):
    stock_s = fast_s = 0.0
    steps = crashes = 0
    problems = []
    for k in range(episodes):
        seed = POLICY_SEED_BASE + k
        stock = record_policy(env_id, "stock", seed, policy)
        fast = record_policy(env_id, "fast", seed, policy)
        stock_s += stock.seconds
        fast_s += fast.seconds
        steps += len(stock.rewards)
        crashes += any(stock.crashed)
        diff = first_difference(stock, fast)
        if diff:
            problems.append(f"{env_id} seed {seed}: {diff}")
    return stock_s, fast_s, steps, crashes, problems


def profile_fast(policy, episodes: int, top: int = 15, env_id: str = PAPER_ENV) -> str:
    profiler = cProfile.Profile()
    profiler.enable()
    for k in range(episodes):
        record_policy(env_id, "fast", POLICY_SEED_BASE + k, policy)
    profiler.disable()
    out = io.StringIO()
    stats = pstats.Stats(profiler, stream=out).sort_stats("tottime")
    stats.print_stats(top)
    root = str(Path(__file__).resolve().parents[1]) + "/"
    lines = [line.replace(root, "") for line in out.getvalue().splitlines() if line.strip()]
    start = next(i for i, line in enumerate(lines) if line.lstrip().startswith("ncalls"))
    return "\n".join("  " + line for line in [lines[0].strip()] + lines[start:])


def measure_fixed(env_id: str, episodes: int):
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
    return stock_s, fast_s, steps, crashes, problems


def _verdict(ratio: float, floor: float, checked: bool = True) -> str:
    if not checked:
        return f"(floor {floor}x not checked at smoke budgets)"
    return f"(floor {floor}x{'' if ratio >= floor else ', UNDER IT'})"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default=PAPER_ENV, choices=SUPPORTED_ENVS,
                    help=f"env of the PPO, policy and profile parts (default {PAPER_ENV})")
    ap.add_argument("--episodes", type=int, default=20, help="policy-driven --env episodes, and fixed-action "
                    "highway-fast-v0 episodes (default 20)")
    ap.add_argument("--ppo-steps", type=int, default=512, help="PPO steps per round and simulator (default 512)")
    ap.add_argument("--ppo-n-steps", type=int, default=PPOConfig().n_steps,
                    help=f"PPO's rollout length (default {PPOConfig().n_steps}, the trainer's)")
    ap.add_argument("--ppo-rounds", type=int, default=2, help="alternating PPO rounds (default 2)")
    ap.add_argument("--policy-steps", type=int, default=3072, help="total PPO steps of the policy (default 3072)")
    ap.add_argument("--profile-episodes", type=int, default=3, help="fast episodes to profile (default 3)")
    ap.add_argument("--skip-fast-env", action="store_true", help="skip the fixed-action highway-fast-v0 part")
    ap.add_argument("--smoke", action="store_true", help=f"tiny budgets, overriding the flags above: {SMOKE}")
    args = ap.parse_args(argv)
    if args.smoke:
        vars(args).update(SMOKE)
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    floors = not args.smoke
    env = args.env
    failed = False

    default = PPOConfig()
    config = None if args.ppo_n_steps == default.n_steps else PPOConfig(
        n_steps=args.ppo_n_steps, batch_size=min(default.batch_size, args.ppo_n_steps))
    stock_s, fast_s, ppo_steps, same, model = measure_ppo(args.ppo_rounds, args.ppo_steps, env, config)
    ratio = stock_s / fast_s
    print(f"PPO training, {env}: our trainer on the fast core / plain SB3 PPO on stock highway-env "
          f"{ratio:.2f}x ({ppo_steps} steps each: stock {ppo_steps / stock_s:.1f}, fast {ppo_steps / fast_s:.1f} "
          f"steps/s), weights {'identical' if same else 'DIFFER'} {_verdict(ratio, FLOORS['ppo'], floors)}", flush=True)
    failed |= not same or (floors and ratio < FLOORS["ppo"])

    remaining = args.policy_steps - ppo_steps
    if remaining > 0:
        model.learn(remaining, reset_num_timesteps=False)
    policy = sb3_policy(model)

    stock_s, fast_s, steps, crashes, problems = measure_policy_episodes(policy, args.episodes, env)
    ratio = stock_s / fast_s
    print(f"{env}: simulator fast / stock {ratio:.2f}x over {args.episodes} episodes of a PPO policy trained "
          f"{model.num_timesteps} steps ({steps} steps, {crashes} crashed; stock {steps / stock_s:.1f}, "
          f"fast {steps / fast_s:.1f} steps/s), trajectories "
          f"{'identical' if not problems else f'{len(problems)} DIFFER'} {_verdict(ratio, FLOORS[env], floors)}",
          flush=True)
    for p in problems:
        print("  " + p)
    failed |= bool(problems) or (floors and ratio < FLOORS[env])

    if args.profile_episodes:
        print(f"profile of {args.profile_episodes} fast {env} episodes of that policy, top 15 by own time:")
        print(profile_fast(policy, args.profile_episodes, env_id=env), flush=True)

    if not args.skip_fast_env:
        env_id = "highway-fast-v0"
        stock_s, fast_s, steps, crashes, problems = measure_fixed(env_id, args.episodes)
        ratio = stock_s / fast_s
        print(f"{env_id}: simulator fast / stock {ratio:.2f}x over {args.episodes} fixed-action episodes "
              f"({steps} steps, {crashes} crashed), trajectories "
              f"{'identical' if not problems else f'{len(problems)} DIFFER'} {_verdict(ratio, FLOORS[env_id], floors)}")
        for p in problems:
            print("  " + p)
        failed |= bool(problems) or (floors and ratio < FLOORS[env_id])
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
