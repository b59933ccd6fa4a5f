"""Pipeline overhead benchmarks: ratios measured in one run, never bare times.

(a) rollout stage (caption + key per step, Parquet write) steps/s / a bare env + predict loop
(b) retrain with guidance (il + rs wrappers and the guidance logger) steps/s / plain SB3 PPO
    on the same env config. Both runs use learning_rate 0 and the same seeds, so they take
    exactly the same actions in exactly the same states: the ratio is the guidance overhead
    alone, not a difference in how often the two policies crash and reset.
(c) label hit rate during a retrain after a small rollout + label.
(d) retrain with prll-pr (PRLLPPO: similarity lookup per step, extra loss term) / plain PPO.

Rounds alternate A, B, A, B... and each ratio printed is the median of the per-round
ratios A/B: this shared machine's speed drifts by 20% within a minute, so a ratio of
two totals would measure the drift as much as our code.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pyarrow.parquet as pq  # noqa: E402

from labels.vocab import ROLLOUT  # noqa: E402
import torch  # noqa: E402

from labels.caption.scene import Captioner, CaptionerConfig  # noqa: E402
from pipeline import defaults  # noqa: E402
from pipeline.stages import label, retrain, rollout  # noqa: E402
from trainer.eval.callbacks import GuidanceLogger  # noqa: E402
from trainer.envs.factory import lanes_count, make_env, make_vec_env  # noqa: E402
from trainer.guidance.wrappers import CriticShaping, ImitationBonus  # noqa: E402
from trainer.algos.prll_ppo import PRLLPPO, SimilarityLookup  # noqa: E402
from trainer.algos.ppo import make_ppo  # noqa: E402
from trainer.algos.hyperparams import PPOConfig


def bare_loop(model, env_id: str, episodes: range) -> int:
    env = make_env(env_id)
    steps = 0
    for ep in episodes:
        obs, _ = env.reset(seed=ROLLOUT.seed(ep))
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=False)
            obs, _, term, trunc, _ = env.step(int(action))
            steps += 1
            done = term or trunc
    return steps


def rollout_stage(model, cfg: rollout.RolloutConfig, episodes: range, out: Path) -> int:
    cap = Captioner(CaptionerConfig(lanes_count(cfg.env_id), cfg.granularity))
    cols = rollout.roll_out_part(model, cfg, "bench", episodes, cap)
    pq.write_table(rollout._part_table(cols, {"bench": True}), out / f"part-{episodes.start}.parquet")
    return len(cols["step"])


def bench_rollout(env_id: str, rounds: int, episodes: int) -> float:
    cfg = rollout.RolloutConfig(env_id=env_id, episodes=episodes)
    venv = make_vec_env(env_id, seed=0)
    model = make_ppo(venv, seed=0)
    ratios = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            eps = range(r * episodes, (r + 1) * episodes)
            model.set_random_seed(cfg.seed * 1_000_003 + eps.start)  # the same actions as the stage
            t = time.perf_counter()
            n_bare = bare_loop(model, env_id, eps)
            t_bare = time.perf_counter() - t
            t = time.perf_counter()
            n_stage = rollout_stage(model, cfg, eps, Path(tmp))
            t_stage = time.perf_counter() - t
            ratios.append((n_stage / t_stage) / (n_bare / t_bare))
    return ratios


def train_steps_per_s(env_id: str, steps: int, wrap, table=None) -> float:
    """Steps/s of one short training; with ``table`` it is PRLLPPO with the similarity lookup."""
    ppo = replace(PPOConfig(), learning_rate=0.0)
    venv = make_vec_env(env_id, seed=0, wrap=wrap)
    if table is not None:
        model = make_ppo(venv, seed=0, config=ppo, algo=PRLLPPO, prll_alpha=defaults.PRLL_ALPHA, similarity_fn=SimilarityLookup(table))
    else:
        model = make_ppo(venv, seed=0, config=ppo)
    cb = [GuidanceLogger()] if wrap else []
    t = time.perf_counter()
    model.learn(steps, callback=cb)
    return steps / (time.perf_counter() - t)


def bench_retrain(env_id: str, home: Path, rounds: int, steps: int) -> float:
    cfg = retrain.RetrainConfig(home=str(home), method="il+rs", env_id=env_id, timesteps=steps)
    table, _ = retrain.load_labels(cfg, retrain.Artifacts(str(home)))

    wrap = cfg.spec.wrapper(cfg, table)

    ratios = []
    for _ in range(rounds):
        plain = train_steps_per_s(env_id, steps, None)
        guided = train_steps_per_s(env_id, steps, wrap)
        ratios.append(guided / plain)
    return ratios


def bench_prll(env_id: str, home: Path, rounds: int, steps: int) -> list[float]:
    """prll-pr (PRLLPPO: lookup per step in the buffer, extra loss term) against plain PPO."""
    table, _ = retrain.load_labels(retrain.RetrainConfig(home=str(home), method="prll-pr", env_id=env_id,
                                                         timesteps=steps), retrain.Artifacts(str(home)))
    ratios = []
    for _ in range(rounds):
        plain = train_steps_per_s(env_id, steps, None)
        prll = train_steps_per_s(env_id, steps, None, table=table)
        ratios.append(prll / plain)
    return ratios


def guidance_cost_us(env_id: str, table) -> tuple[float, float]:
    """Per-step cost of the guidance code (two lookups: il and rs) and of one env step, in µs.

    Timed on the same observations in one loop: an accounting of the overhead that the
    machine's drift cannot blur, beside the end-to-end ratio.
    """
    env = make_env(env_id)
    d = retrain.RetrainConfig()  # the default weights (pipeline/defaults.py)
    wrap = CriticShaping(ImitationBonus(make_env(env_id), table, 10_000, d.beta, d.alpha, d.beta_schedule, d.beta_final),
                         table, 10_000, d.shaping_gamma)
    obs_list, env_s = [], 0.0
    obs, _ = env.reset(seed=0)
    for i in range(200):
        t = time.perf_counter()
        obs, _, term, trunc, _ = env.step(i % 5)
        env_s += time.perf_counter() - t
        obs_list.append(obs)
        if term or trunc:
            obs, _ = env.reset(seed=i)
    imitation, shaping = wrap.env, wrap
    t = time.perf_counter()
    for obs in obs_list:
        for w in (imitation, shaping):
            key = w.table.captioner.key(obs)
            w.term(key, 1, obs)
    guide_s = time.perf_counter() - t
    return 1e6 * guide_s / len(obs_list), 1e6 * env_s / len(obs_list)


def report(ratios: list[float]) -> str:
    return f"{statistics.median(ratios):.3f}  (median of {len(ratios)} rounds, range {min(ratios):.3f}-{max(ratios):.3f})"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="highway-fast-v0")
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--rollout-episodes", type=int, default=3)
    p.add_argument("--train-steps", type=int, default=256)
    p.add_argument("--hit-timesteps", type=int, default=2048)
    args = p.parse_args()
    torch.set_num_threads(1)
    quiet = lambda m: None  # noqa: E731

    with tempfile.TemporaryDirectory() as tmp:
        home = Path(tmp)
        print(f"bench: small pipeline in {home} ({args.hit_timesteps} training steps)", flush=True)
        rollout.run(rollout.RolloutConfig(home=tmp, env_id=args.env, timesteps=args.hit_timesteps, episodes=40), log=quiet)
        label.run(label.LabelConfig(home=tmp, tasks=["expert", "critic", "suggest"]), log=quiet)
        res = retrain.train(retrain.RetrainConfig(home=tmp, method="il", env_id=args.env,
                                                  timesteps=args.hit_timesteps), log=quiet)
        g = res["card"]["guidance"]
        hit_rate = g["hit_rate"]

        a = bench_rollout(args.env, args.rounds, args.rollout_episodes)
        print(f"(a) rollout stage / bare env+predict loop, steps/s:  {report(a)}  (target >= 0.90)", flush=True)
        b = bench_retrain(args.env, home, args.rounds, args.train_steps)
        print(f"(b) retrain with il+rs guidance / plain SB3 PPO, steps/s:  {report(b)}  (target >= 0.95)", flush=True)
        table, _ = retrain.load_labels(retrain.RetrainConfig(home=tmp, method="il+rs", env_id=args.env), retrain.Artifacts(tmp))
        g_us, env_us = guidance_cost_us(args.env, table)
        print(f"    accounting: guidance code {g_us:.0f} us per step, env step {env_us / 1000:.1f} ms; "
              f"implied ratio {env_us / (env_us + g_us):.4f}", flush=True)
        d = bench_prll(args.env, home, args.rounds, args.train_steps)
        print(f"(d) retrain prll-pr / plain SB3 PPO, steps/s:  {report(d)}  (target >= 0.90)", flush=True)
        print(f"(c) label hit rate during an il retrain:  {100 * hit_rate:.1f}%  over {g['distinct_keys_seen']} "
              f"distinct keys seen, {res['card']['labels_loaded']['expert']} keys labelled  (target >= 90%)")


if __name__ == "__main__":
    main()
