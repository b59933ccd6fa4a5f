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

Every env is built with ``--policy-obs`` (the stages' default), so each policy predicts on
the observation it was trained on. ``--smoke`` runs every part at tiny budgets (its ratios
mean nothing; tests/test_benchmarks.py runs it so the script cannot rot).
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
import torch  # noqa: E402

from labels.caption.scene import Captioner, CaptionerConfig  # noqa: E402
from labels.store.connection import part_name  # noqa: E402
from labels.vocab import DEFAULT_POLICY_OBS, N_ACTIONS, POLICY_OBSERVATIONS, ROLLOUT  # noqa: E402
from pipeline import defaults, trajectories  # noqa: E402
from pipeline.stages import label, retrain, rollout  # noqa: E402
from trainer.algos.hyperparams import PPOConfig  # noqa: E402
from trainer.algos.ppo import make_ppo  # noqa: E402
from trainer.algos.prll_ppo import PRLLPPO, SimilarityLookup  # noqa: E402
from trainer.envs.factory import lanes_count, make_env, make_vec_env  # noqa: E402
from trainer.eval.callbacks import GuidanceLogger  # noqa: E402
from trainer.guidance.wrappers import CriticShaping, ImitationBonus  # noqa: E402

SMOKE = {"rounds": 1, "rollout_episodes": 1, "train_steps": 16, "hit_timesteps": 32, "hit_episodes": 2, "cost_steps": 20}
"""``--smoke``: the budgets of a run that only checks the script works (overriding the budget flags)."""


def ppo_config(steps: int, **changes) -> PPOConfig:
    """The default PPO, with a rollout no longer than ``steps`` (a run shorter than one rollout
    would collect a whole one anyway); at the default budgets it is ``PPOConfig()`` itself."""
    base = PPOConfig()
    return replace(base, n_steps=min(base.n_steps, steps), batch_size=min(base.batch_size, steps), **changes)


def bare_loop(model, env_id: str, episodes: range, policy_obs: str) -> int:
    env = make_env(env_id, policy_obs=policy_obs)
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
    pq.write_table(trajectories.part_table(cols, {"bench": True}), out / part_name(episodes.start))
    return len(cols["step"])


def bench_rollout(env_id: str, rounds: int, episodes: int, policy_obs: str) -> list[float]:
    cfg = rollout.RolloutConfig(env_id=env_id, episodes=episodes, policy_obs=policy_obs)
    venv = make_vec_env(env_id, seed=0, policy_obs=policy_obs)
    model = make_ppo(venv, seed=0)
    ratios = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            eps = range(r * episodes, (r + 1) * episodes)
            model.set_random_seed(rollout.part_seed(cfg.seed, eps.start))  # the same actions as the stage
            t = time.perf_counter()
            n_bare = bare_loop(model, env_id, eps, policy_obs)
            t_bare = time.perf_counter() - t
            t = time.perf_counter()
            n_stage = rollout_stage(model, cfg, eps, Path(tmp))
            t_stage = time.perf_counter() - t
            ratios.append((n_stage / t_stage) / (n_bare / t_bare))
    return ratios


def train_steps_per_s(env_id: str, steps: int, wrap, policy_obs: str, table=None) -> float:
    """Steps/s of one short training; with ``table`` it is PRLLPPO with the similarity lookup."""
    ppo = ppo_config(steps, learning_rate=0.0)
    venv = make_vec_env(env_id, seed=0, wrap=wrap, policy_obs=policy_obs)
    if table is not None:
        model = make_ppo(venv, seed=0, config=ppo, algo=PRLLPPO, prll_alpha=defaults.PRLL_ALPHA, similarity_fn=SimilarityLookup(table))
    else:
        model = make_ppo(venv, seed=0, config=ppo)
    cb = [GuidanceLogger()] if wrap else []
    t = time.perf_counter()
    model.learn(steps, callback=cb)
    return model.num_timesteps / (time.perf_counter() - t)  # PPO steps whole rollouts


def bench_retrain(env_id: str, home: Path, rounds: int, steps: int, policy_obs: str) -> list[float]:
    cfg = retrain.RetrainConfig(home=str(home), method="il+rs", env_id=env_id, timesteps=steps, policy_obs=policy_obs)
    table, _ = retrain.load_labels(cfg, retrain.Artifacts(str(home)))

    wrap = cfg.spec.wrapper(cfg, table)

    ratios = []
    for _ in range(rounds):
        plain = train_steps_per_s(env_id, steps, None, policy_obs)
        guided = train_steps_per_s(env_id, steps, wrap, policy_obs)
        ratios.append(guided / plain)
    return ratios


def bench_prll(env_id: str, home: Path, rounds: int, steps: int, policy_obs: str) -> list[float]:
    """prll-pr (PRLLPPO: lookup per step in the buffer, extra loss term) against plain PPO."""
    table, _ = retrain.load_labels(retrain.RetrainConfig(home=str(home), method="prll-pr", env_id=env_id,
                                                         timesteps=steps, policy_obs=policy_obs),
                                   retrain.Artifacts(str(home)))
    ratios = []
    for _ in range(rounds):
        plain = train_steps_per_s(env_id, steps, None, policy_obs)
        prll = train_steps_per_s(env_id, steps, None, policy_obs, table=table)
        ratios.append(prll / plain)
    return ratios


def guidance_cost_us(env_id: str, table, steps: int = 200) -> tuple[float, float]:
    """Per-step cost of the guidance code (two lookups: il and rs) and of one env step, in µs.

    Timed on the same observations in one loop: an accounting of the overhead that the
    machine's drift cannot blur, beside the end-to-end ratio. The env is the Kinematics one:
    the guidance wrappers sit inside the scene observation and read Kinematics either way.
    """
    env = make_env(env_id)
    d = retrain.RetrainConfig()  # the default weights (pipeline/defaults.py)
    wrap = CriticShaping(ImitationBonus(make_env(env_id), table, 10_000, d.beta, d.alpha, d.beta_schedule, d.beta_final),
                         table, 10_000, d.shaping_gamma)
    obs_list, env_s = [], 0.0
    obs, _ = env.reset(seed=0)
    for i in range(steps):
        t = time.perf_counter()
        obs, _, term, trunc, _ = env.step(i % N_ACTIONS)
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


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="highway-fast-v0")
    p.add_argument("--policy-obs", default=DEFAULT_POLICY_OBS, choices=POLICY_OBSERVATIONS,
                   help=f"what every policy here sees (default {DEFAULT_POLICY_OBS}, the stages' default)")
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--rollout-episodes", type=int, default=3)
    p.add_argument("--train-steps", type=int, default=256)
    p.add_argument("--hit-timesteps", type=int, default=2048)
    p.add_argument("--hit-episodes", type=int, default=40, help="episodes rolled out and labelled for (c)")
    p.add_argument("--cost-steps", type=int, default=200, help="env steps of the guidance accounting")
    p.add_argument("--smoke", action="store_true", help=f"tiny budgets, overriding the flags above: {SMOKE}")
    args = p.parse_args(argv)
    if args.smoke:
        vars(args).update(SMOKE)
    torch.set_num_threads(1)
    quiet = lambda m: None  # noqa: E731
    env, obs = args.env, args.policy_obs

    with tempfile.TemporaryDirectory() as tmp:
        home = Path(tmp)
        print(f"bench: small pipeline in {home} ({args.hit_timesteps} training steps, policy observation {obs})",
              flush=True)
        hit_ppo = ppo_config(args.hit_timesteps)
        rollout.run(rollout.RolloutConfig(home=tmp, env_id=env, timesteps=args.hit_timesteps, episodes=args.hit_episodes,
                                          policy_obs=obs, ppo=hit_ppo), log=quiet)
        label.run(label.LabelConfig(home=tmp, tasks=["expert", "critic", "suggest"]), log=quiet)
        res = retrain.train(retrain.RetrainConfig(home=tmp, method="il", env_id=env, timesteps=args.hit_timesteps,
                                                  policy_obs=obs, ppo=hit_ppo), log=quiet)
        g = res["card"]["guidance"]
        hit_rate = g["hit_rate"]

        a = bench_rollout(env, args.rounds, args.rollout_episodes, obs)
        print(f"(a) rollout stage / bare env+predict loop, steps/s:  {report(a)}  (target >= 0.90)", flush=True)
        b = bench_retrain(env, home, args.rounds, args.train_steps, obs)
        print(f"(b) retrain with il+rs guidance / plain SB3 PPO, steps/s:  {report(b)}  (target >= 0.95)", flush=True)
        table, _ = retrain.load_labels(retrain.RetrainConfig(home=tmp, method="il+rs", env_id=env), retrain.Artifacts(tmp))
        g_us, env_us = guidance_cost_us(env, table, args.cost_steps)
        print(f"    accounting: guidance code {g_us:.0f} us per step, env step {env_us / 1000:.1f} ms; "
              f"implied ratio {env_us / (env_us + g_us):.4f}", flush=True)
        d = bench_prll(env, home, args.rounds, args.train_steps, obs)
        print(f"(d) retrain prll-pr / plain SB3 PPO, steps/s:  {report(d)}  (target >= 0.90)", flush=True)
        print(f"(c) label hit rate during an il retrain:  {100 * hit_rate:.1f}%  over {g['distinct_keys_seen']} "
              f"distinct keys seen, {res['card']['labels_loaded']['expert']} keys labelled  (target >= 90%)")


if __name__ == "__main__":
    main()
