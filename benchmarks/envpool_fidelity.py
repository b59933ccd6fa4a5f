"""EnvPool's fidelity to the exact core, measured: the same drivers on both, and PPO trained on each (docs/simulator.md "Fidelity").

Part 1, drivers (``fidelity``). Each driver runs ``--episodes`` episodes of highway-v0 (30 policy steps,
trainer/envs/factory.py ``env_config``) on both simulators:

- fast: our exact core, episode i on the validation seed 30000 + i (labels/vocab.py ``VALIDATION``), 50 envs
  stepped as one batch (trainer/eval/metrics.py ``run_episodes``, as evaluation runs);
- envpool: EnvPool's C++ port, one batch of ``--pool-envs`` envs (env i seeded 30000 + i by EnvPool's own
  generator, its successive episodes until each env has done its share), so not the same episodes.

Drivers: the rules teacher on every state (trainer/eval/policies.py ``RulesPolicy``, the captioner of
pipeline/stages/evaluate.py), the rules teacher via its labels (``LabelPolicy``: the expert labels the
project's own rollout and label stages stored in ``--home``; IDLE on a miss, whose share is reported),
always-SLOWER, always-IDLE (``REFERENCE_POLICIES``) and the rollout's baseline PPO (models/baseline.zip of
``--home``, greedy, on the policy observation its card records). Per driver and simulator: env return
(mean, 95% t interval), SR (share not crashed, 95% Wilson interval), mean speed, action mix; per driver the
difference envpool - fast (Welch 95% interval for the return, Newcombe's for SR) and the verdict of the
margin declared below (``MARGIN``).

Part 2, training (``training``). One PPO config (baseline, scene observation, 25000 steps) trained on EnvPool
and on the exact core, seeds 0-4 each, both evaluated on the exact core on 50 validation episodes, through
``llmppo experiment`` (resumable: finished cells are skipped). Per simulator the per-seed mean returns, their
mean and 95% t interval; the Welch difference and its 95% interval.

The decision: EnvPool becomes the default training simulator only if both checks hold.
This script changes no default; it writes the decision into ``--out``.

    nice -n 10 python benchmarks/envpool_fidelity.py --home /tmp/simfid/home --train      # both parts, ~1 h here
    python benchmarks/envpool_fidelity.py --smoke                                          # seconds; means nothing
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy import stats

from labels.vocab import ACTION_NAMES, EPISODE_STEPS, HIGHWAY, IDLE, N_ACTIONS, VALIDATION
from pipeline.infra.common import Artifacts
from pipeline.stages import label as label_stage
from pipeline.stages import rollout as rollout_stage
from pipeline.stages.evaluate import (
    RULES_POLICY,
    EvaluateConfig,
    teacher_labels,
    make_agent,
    model_training,
    policy_env,
)
from trainer.algos.hyperparams import PPOConfig
from trainer.envs.envpool_vec import envpool_version, make_pool
from trainer.envs.factory import env_config, policy_captioner, policy_obs_of, policy_observation
from trainer.eval.metrics import batch_size, run_episodes
from trainer.eval.policies import REFERENCE_POLICIES, LabelPolicy

MARGIN = {
    "return_point": 0.5,
    "return_interval": 1.0,
    "sr_points": 5.0,
}
"""Declared before any measurement. A driver's simulators agree when |mean return envpool - fast| <= 0.5
(2% of the rules teacher's ~25), the 95% Welch interval of that difference lies inside +-1.0, and
|SR envpool - SR fast| <= 5 percentage points. The interval's bound is wider than the point's because at 500
episodes each an always-IDLE driver (return SD ~7) has a half-width of ~0.9 even between identical
simulators: a +-0.5 bound could not be met by any simulator for it."""
CONFIDENCE = 0.95
SEED_BASE = VALIDATION.base
"""The fast core runs validation seeds 30000 + i (no stage reports on them); EnvPool's env i is seeded 30000 + i."""
DRIVERS = ("rules", "rules-via-labels", "always-slower", "always-idle", "baseline-ppo")
TRAIN_SEEDS = "0,1,2,3,4"
TRAIN_TIMESTEPS = 25000
TRAIN_EVAL_EPISODES = 50


# ---------------------------------------------------------------- statistics


def mean_interval(x) -> dict:
    """Mean and its 95% t interval."""
    x = np.asarray(x, dtype=float)
    n, mean = x.size, float(x.mean())
    half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1) * x.std(ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
    return {"mean": mean, "ci95": [mean - half, mean + half], "half_width": half, "sd": float(x.std(ddof=1)) if n > 1
            else float("nan"), "n": int(n)}


def wilson(k: int, n: int) -> tuple[float, float]:
    """95% Wilson score interval of a proportion k / n."""
    z = stats.norm.ppf(0.5 + CONFIDENCE / 2)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(centre - half), float(centre + half)


def welch(x, y) -> dict:
    """mean(x) - mean(y), its Welch standard error, degrees of freedom and 95% t interval."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    vx, vy = x.var(ddof=1) / x.size, y.var(ddof=1) / y.size
    diff, se = float(x.mean() - y.mean()), math.sqrt(vx + vy)
    df = (vx + vy) ** 2 / (vx ** 2 / (x.size - 1) + vy ** 2 / (y.size - 1)) if se > 0 else float("inf")
    half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, df) * se)
    p = float(2 * stats.t.sf(abs(diff) / se, df)) if se > 0 else (1.0 if diff == 0 else 0.0)
    return {"diff": diff, "ci95": [diff - half, diff + half], "se": se, "df": float(df), "p_value": p}


def newcombe(k1: int, n1: int, k2: int, n2: int) -> list[float]:
    """95% interval of p1 - p2 from the two Wilson intervals (Newcombe 1998, method 10)."""
    p1, p2 = k1 / n1, k2 / n2
    (l1, u1), (l2, u2) = wilson(k1, n1), wilson(k2, n2)
    d = p1 - p2
    return [d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2), d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2)]


# ---------------------------------------------------------------- episodes


class Episodes:
    """What a driver did on one simulator, an episode per entry (a plain class: tests load this script
    without registering it as a module, which a dataclass needs)."""

    def __init__(self) -> None:
        self.returns: list[float] = []
        self.crashed: list[bool] = []
        self.speeds: list[float] = []
        self.steps: list[int] = []
        self.counts = np.zeros(N_ACTIONS, dtype=np.int64)

    def add(self, total: float, crashed: bool, mean_speed: float, steps: int, counts) -> None:
        self.returns.append(float(total))
        self.crashed.append(bool(crashed))
        self.speeds.append(float(mean_speed))
        self.steps.append(int(steps))
        self.counts += np.asarray(counts, dtype=np.int64)

    def summary(self) -> dict:
        n, ok = len(self.returns), len(self.crashed) - int(sum(self.crashed))
        lo, hi = wilson(ok, n)
        return {
            "episodes": n,
            "env_return": mean_interval(self.returns),
            "sr": {"share": ok / n, "ci95": [lo, hi], "not_crashed": ok},
            "mean_speed": mean_interval(self.speeds),
            "mean_steps": float(np.mean(self.steps)),
            "action_mix": dict(zip(ACTION_NAMES, (self.counts / max(1, self.counts.sum())).round(4).tolist())),
        }


def fast_episodes(cfg: EvaluateConfig, policy_name: str, agent, episodes: int) -> Episodes:
    """``episodes`` episodes on the exact core, on the validation seeds, as the evaluate stage runs them."""
    envs = [policy_env(cfg, policy_name, agent) for _ in range(batch_size(episodes))]
    results = run_episodes(envs, agent, [VALIDATION.seed(i) for i in range(episodes)])
    for env in envs:
        env.close()
    out = Episodes()
    for r in results:
        out.add(r.total_reward, r.crashed, r.mean_speed, r.survival_steps, r.action_counts)
    return out


def envpool_episodes(agent, policy_obs: str, granularity: str, episodes: int, n_envs: int) -> Episodes:
    """``episodes`` episodes on one EnvPool batch of ``n_envs`` envs (env i seeded SEED_BASE + i): env i runs
    its first ``quota[i]`` episodes; a finished env is reset at once, as trainer/envs/envpool_vec.py does."""
    n_envs = max(1, min(n_envs, episodes))
    captioner = policy_captioner(HIGHWAY, granularity)
    pool = make_pool(HIGHWAY, env_config(HIGHWAY, EPISODE_STEPS), EPISODE_STEPS, n_envs, SEED_BASE)
    ids = np.arange(n_envs, dtype=np.int32)
    quota = [episodes // n_envs + (i < episodes % n_envs) for i in range(n_envs)]
    done_count = [0] * n_envs
    obs = [None] * n_envs
    acc = [None] * n_envs
    out = Episodes()

    def start(o, i):
        obs[i] = o.copy()
        acc[i] = {"total": 0.0, "crashed": False, "speeds": [], "counts": [0] * N_ACTIONS}

    first, info = pool.reset(ids)
    for k, i in enumerate(info["env_id"]):
        start(first[k], int(i))
    while any(d < q for d, q in zip(done_count, quota)):
        actions = np.full(n_envs, IDLE, dtype=np.int32)
        for i in range(n_envs):
            if done_count[i] < quota[i]:
                action, _ = agent.predict(policy_observation(obs[i], policy_obs, captioner), deterministic=True)
                actions[i] = int(action)
                acc[i]["counts"][actions[i]] += 1
        nxt, rewards, terminated, truncated, info = pool.step(actions, ids)
        finished = []
        for k, i in enumerate(info["env_id"]):
            i = int(i)
            crashed = bool(info["crashed"][k])
            if done_count[i] < quota[i]:
                a = acc[i]
                a["total"] += float(rewards[k])
                a["speeds"].append(float(info["speed"][k]))
                a["crashed"] = a["crashed"] or crashed
            obs[i] = nxt[k].copy()
            if terminated[k] or truncated[k] or crashed:  # crashed: terminated as stock highway-env says
                if done_count[i] < quota[i]:
                    a = acc[i]
                    out.add(a["total"], a["crashed"], float(np.mean(a["speeds"])), len(a["speeds"]), a["counts"])
                    done_count[i] += 1
                finished.append(i)
        if finished:
            fresh, info = pool.reset(np.asarray(finished, dtype=np.int32))
            for k, i in enumerate(info["env_id"]):
                start(fresh[k], int(i))
    pool.close()
    return out


# ---------------------------------------------------------------- part 1: drivers


def build_labels(home: str, smoke: bool, log) -> dict:
    """The rules teacher's labels in ``home`` by the project's own stages (their defaults; tiny under smoke)."""
    if smoke:
        rcfg = rollout_stage.RolloutConfig(home=home, timesteps=32, episodes=1, episodes_per_part=1,
                                           ppo=PPOConfig(n_steps=32, batch_size=32, n_epochs=1))
        lcfg = label_stage.LabelConfig(home=home, tasks=["expert"])
    else:
        rcfg, lcfg = rollout_stage.RolloutConfig(home=home), label_stage.LabelConfig(home=home)
    started = time.perf_counter()
    rollout_stage.run(rcfg, log=log)
    label_stage.run(lcfg, log=log)
    return {"rollout": {"timesteps": rcfg.timesteps, "episodes": rcfg.episodes, "policy_obs": rcfg.policy_obs},
            "label": {"teacher": lcfg.teacher, "tasks": list(lcfg.tasks)},
            "seconds": round(time.perf_counter() - started, 1)}


def agents_for(driver: str, cfg: EvaluateConfig, expert: dict[str, int]):
    """(policy name for evaluate's env, agent, policy obs, granularity) of a driver; a fresh agent per call."""
    if driver == "rules":
        return RULES_POLICY, make_agent(cfg, RULES_POLICY), "kinematics", cfg.granularity
    if driver == "rules-via-labels":
        return "teacher:rules", LabelPolicy(cfg.captioner, expert, miss_action=IDLE), "kinematics", cfg.granularity
    if driver in ("always-slower", "always-idle"):
        return "ref:" + driver, REFERENCE_POLICIES[driver](), "kinematics", cfg.granularity
    if driver == "baseline-ppo":
        agent = make_agent(cfg, "baseline")
        policy_obs, granularity = policy_obs_of(model_training(Artifacts(cfg.home), "baseline"))
        return "baseline", agent, policy_obs, granularity
    raise ValueError(driver)


def verdict(fast: Episodes, pool: Episodes) -> dict:
    d_ret = welch(pool.returns, fast.returns)
    k_pool, k_fast = len(pool.crashed) - sum(pool.crashed), len(fast.crashed) - sum(fast.crashed)
    d_sr = 100 * (k_pool / len(pool.crashed) - k_fast / len(fast.crashed))
    sr_ci = [100 * v for v in newcombe(k_pool, len(pool.crashed), k_fast, len(fast.crashed))]
    checks = {
        "return_point": abs(d_ret["diff"]) <= MARGIN["return_point"],
        "return_interval": -MARGIN["return_interval"] <= d_ret["ci95"][0] and d_ret["ci95"][1] <= MARGIN["return_interval"],
        "sr_points": abs(d_sr) <= MARGIN["sr_points"],
    }
    return {"env_return_envpool_minus_fast": d_ret, "sr_points_envpool_minus_fast": {"diff": d_sr, "ci95": sr_ci},
            "mean_speed_envpool_minus_fast": welch(pool.speeds, fast.speeds)["diff"],
            "checks": checks, "holds": all(checks.values())}


def fidelity(home: str, episodes: int, pool_envs: int, drivers: list[str], smoke: bool, log) -> dict:
    labels = build_labels(home, smoke, log)
    cfg = EvaluateConfig(home=home, episodes=episodes, seed_range="validation")
    expert, digest = teacher_labels(cfg, Artifacts(home), "teacher:rules")
    out = {"labels": labels | {"expert_labels": len(expert), "digest": digest}, "drivers": {}}
    for driver in drivers:
        row = {}
        runs = {}
        for sim in ("fast", "envpool"):
            name, agent, policy_obs, granularity = agents_for(driver, cfg, expert)
            started = time.perf_counter()
            if sim == "fast":
                runs[sim] = fast_episodes(cfg, name, agent, episodes)
            else:
                runs[sim] = envpool_episodes(agent, policy_obs, granularity, episodes, pool_envs)
            row[sim] = runs[sim].summary() | {"seconds": round(time.perf_counter() - started, 1)}
            if isinstance(agent, LabelPolicy):
                row[sim]["label_lookups"] = {"hits": agent.hits, "misses": agent.misses,
                                             "miss_share": agent.misses / max(1, agent.hits + agent.misses)}
            if driver == "baseline-ppo":
                row["policy_obs"] = policy_obs
            log(f"{driver:<17} {sim:<8} " + line(row[sim]))
        row["comparison"] = verdict(runs["fast"], runs["envpool"])
        log(f"{driver:<17} envpool - fast: return {row['comparison']['env_return_envpool_minus_fast']['diff']:+.2f} "
            f"{fmt_ci(row['comparison']['env_return_envpool_minus_fast']['ci95'])}, SR "
            f"{row['comparison']['sr_points_envpool_minus_fast']['diff']:+.1f} points; "
            f"margin {'holds' if row['comparison']['holds'] else 'fails'}")
        out["drivers"][driver] = row
    out["holds"] = all(r["comparison"]["holds"] for r in out["drivers"].values())
    return out


def fmt_ci(ci) -> str:
    return f"[{ci[0]:.2f}, {ci[1]:.2f}]"


def line(s: dict) -> str:
    mix = "/".join(f"{100 * v:.0f}" for v in s["action_mix"].values())
    miss = f", miss {100 * s['label_lookups']['miss_share']:.1f}%" if "label_lookups" in s else ""
    return (f"return {s['env_return']['mean']:.2f} {fmt_ci(s['env_return']['ci95'])}, SR {100 * s['sr']['share']:.1f}% "
            f"{fmt_ci([100 * v for v in s['sr']['ci95']])}, speed {s['mean_speed']['mean']:.2f}, mix {mix}{miss} "
            f"({s['episodes']} episodes, {s['seconds']} s)")


# ---------------------------------------------------------------- part 2: training


def train_command(home: str, sim: str, seeds: str, timesteps: int, eval_episodes: int) -> list[str]:
    return ["llmppo", "experiment", "--home", home, "--name", f"simfid-{sim}", "--methods", "baseline",
            "--seeds", seeds, "--timesteps", str(timesteps), "--policy-obs", "scene", "--sim", sim,
            "--eval-seeds", "validation", "--eval-episodes", str(eval_episodes), "--jobs", "1"]


def per_seed_returns(home: str, sim: str) -> dict[int, dict]:
    """Each finished cell's validation evaluation on the exact core: seed -> mean return, SR, episodes."""
    from pipeline.records import Store

    store_path = Artifacts(home).store
    if not store_path.exists():
        return {}
    with Store(store_path, read_only=True) as store:
        rows = store.con.execute(
            "SELECT c.seed, c.model, count(*), avg(e.total_reward), avg(CASE WHEN e.crashed THEN 0 ELSE 1 END) "
            "FROM experiment_cells c JOIN evaluations e ON e.run_id = c.eval_run_id AND e.policy = c.model "
            "WHERE c.experiment = ? GROUP BY c.seed, c.model ORDER BY c.seed", [f"simfid-{sim}"]).fetchall()
    return {int(s): {"model": m, "episodes": int(n), "mean_return": float(r), "sr": float(sr)}
            for s, m, n, r, sr in rows}


def training(prefix: str, seeds: str, timesteps: int, eval_episodes: int, run: bool, log) -> dict:
    out = {"config": {"method": "baseline", "algo": "ppo", "policy_obs": "scene", "timesteps": timesteps,
                      "seeds": seeds, "evaluated_on": "fast (exact core)", "eval_seeds": "validation (30000+i)",
                      "eval_episodes": eval_episodes},
           "commands": {}, "sims": {}}
    for sim in ("envpool", "fast"):
        home = f"{prefix}-{sim}"
        cmd = train_command(home, sim, seeds, timesteps, eval_episodes)
        out["commands"][sim] = "nice -n 10 " + shlex.join(cmd)
        if run:
            started = time.perf_counter()
            subprocess.run(["nice", "-n", "10", *cmd], check=True)
            log(f"training on {sim}: {time.perf_counter() - started:.0f} s")
        cells = per_seed_returns(home, sim)
        entry = {"home": home, "per_seed": {str(s): c for s, c in cells.items()}}
        if len(cells) >= 2:
            entry["mean_return"] = mean_interval([c["mean_return"] for c in cells.values()])
            entry["mean_sr"] = mean_interval([c["sr"] for c in cells.values()])
        out["sims"][sim] = entry
    wanted = len(seeds.split(","))
    complete = all(len(out["sims"][s]["per_seed"]) == wanted for s in ("envpool", "fast"))
    out["incomplete"] = not complete
    if all("mean_return" in out["sims"][s] for s in ("envpool", "fast")):
        x = [c["mean_return"] for c in out["sims"]["envpool"]["per_seed"].values()]
        y = [c["mean_return"] for c in out["sims"]["fast"]["per_seed"].values()]
        d = welch(x, y)
        a, b = out["sims"]["envpool"]["mean_return"]["ci95"], out["sims"]["fast"]["mean_return"]["ci95"]
        checks = {"welch_interval_contains_0": d["ci95"][0] <= 0 <= d["ci95"][1],
                  "intervals_overlap": a[0] <= b[1] and b[0] <= a[1]}
        out["envpool_minus_fast"] = d
        out["checks"] = checks
        out["holds"] = complete and all(checks.values())
        log(f"training: envpool {fmt_ci(a)} mean {out['sims']['envpool']['mean_return']['mean']:.2f}, fast {fmt_ci(b)} "
            f"mean {out['sims']['fast']['mean_return']['mean']:.2f}; envpool - fast {d['diff']:+.2f} {fmt_ci(d['ci95'])}"
            f" ({'agree' if out['holds'] else 'do not agree' if complete else 'incomplete'})")
    return out


# ---------------------------------------------------------------- main


def decide(result: dict) -> dict:
    fid, tr = result.get("fidelity"), result.get("training")
    have = fid is not None and tr is not None and not tr.get("incomplete", True) and "holds" in tr
    if not have:
        return {"default_training_sim": "fast", "complete": False,
                "why": "a check is missing or incomplete, so nothing licenses a change: fast stays the default"}
    both = fid["holds"] and tr["holds"]
    failing = []
    for d, r in fid["drivers"].items():
        c = r["comparison"]
        if not c["holds"]:
            ret = c["env_return_envpool_minus_fast"]
            failing.append(f"{d} (return envpool - fast {ret['diff']:+.2f}, 95% {fmt_ci(ret['ci95'])}, SR "
                           f"{c['sr_points_envpool_minus_fast']['diff']:+.1f} points; fails "
                           f"{', '.join(k for k, ok in c['checks'].items() if not ok)})")
    why = ("both checks hold" if both else
           "; ".join(filter(None, [f"drivers outside the margin: {'; '.join(failing)}" if failing else "",
                                   "the training check fails" if not tr["holds"] else ""])))
    return {"default_training_sim": "envpool" if both else "fast", "complete": True,
            "fidelity_holds": fid["holds"], "training_holds": tr["holds"], "why": why}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=500, help="episodes per driver per simulator")
    parser.add_argument("--pool-envs", type=int, default=50, help="EnvPool envs stepped as one batch")
    parser.add_argument("--drivers", default=",".join(DRIVERS))
    parser.add_argument("--home", default=None, help="scratch home for the labels and the baseline (default: a temp dir)")
    parser.add_argument("--out", default="results/envpool-fidelity.json")
    parser.add_argument("--train", action="store_true", help="run the training check (llmppo experiment, resumable)")
    parser.add_argument("--train-read", action="store_true", help="read the training check's homes, train nothing")
    parser.add_argument("--train-home", default=None, help="prefix of the training homes (<prefix>-envpool, -fast); "
                        "default <home>/train")
    parser.add_argument("--skip-fidelity", action="store_true", help="keep --out's fidelity section, rerun nothing of it")
    parser.add_argument("--smoke", action="store_true", help="tiny budgets, no training check: runs, means nothing")
    args = parser.parse_args(argv)
    log = print
    episodes = 2 if args.smoke else args.episodes
    pool_envs = 2 if args.smoke else args.pool_envs
    drivers = [d for d in args.drivers.split(",") if d]
    with tempfile.TemporaryDirectory(prefix="envpool-fidelity-") as scratch:
        home = args.home or scratch
        out_path = Path(args.out)
        previous = json.loads(out_path.read_text()) if out_path.exists() and args.skip_fidelity else {}
        result = {"script": "benchmarks/envpool_fidelity.py", "argv": sys.argv[1:] if argv is None else argv,
                  "envpool": envpool_version(), "env_id": HIGHWAY, "max_steps": EPISODE_STEPS,
                  "env_config": env_config(HIGHWAY, EPISODE_STEPS), "margin": MARGIN,
                  "margin_rule": MARGIN_RULE, "seeds": {
                      "fast": f"validation seeds {SEED_BASE}+i, i < episodes (labels/vocab.py VALIDATION)",
                      "envpool": f"one batch of {pool_envs} envs, env i seeded {SEED_BASE}+i by EnvPool's own generator, "
                                 "its successive episodes"},
                  "smoke": args.smoke}
        if args.skip_fidelity and "fidelity" in previous:
            result["fidelity"] = previous["fidelity"]
        else:
            started = time.perf_counter()
            result["fidelity"] = fidelity(home, episodes, pool_envs, drivers, args.smoke, log)
            result["fidelity"]["seconds"] = round(time.perf_counter() - started, 1)
            result["fidelity"]["argv"] = result["argv"]
        if not args.smoke and (args.train or args.train_read):
            prefix = args.train_home or str(Path(home) / "train")
            result["training"] = training(prefix, TRAIN_SEEDS, TRAIN_TIMESTEPS, TRAIN_EVAL_EPISODES, args.train, log)
        elif "training" in previous:
            result["training"] = previous["training"]
        result["decision"] = decide(result)
        result["incomplete"] = not result["decision"]["complete"]
        log(f"decision: default training simulator {result['decision']['default_training_sim']} "
            f"({result['decision']['why']})")
        out_path.parent.mkdir(parents=True, exist_ok=True)
        out_path.write_text(json.dumps(result, indent=2) + "\n")
        log(f"wrote {out_path}")
    return 0


MARGIN_RULE = ("per driver: |mean env return envpool - fast| <= return_point, the 95% Welch interval of that "
               "difference inside +-return_interval, and |SR envpool - SR fast| <= sr_points percentage points; "
               "the fidelity check holds when every driver's does. Training check: the 95% Welch interval of the "
               "difference of per-seed mean returns (envpool - fast) contains 0 and the two 95% t intervals overlap.")


if __name__ == "__main__":
    sys.exit(main())
