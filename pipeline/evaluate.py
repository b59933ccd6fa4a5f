"""Stage 4, evaluate: every policy on the same fixed seeds, the paper's metrics, Table 1.

Policies: the PPO models under ``models/`` (baseline, il, rs, ...) and the rules teacher
followed directly. Each (policy, model bytes, protocol) gets a run id; its episodes are
stored in ``evaluations`` and never recomputed, so re-running only prints the table.
"""

from __future__ import annotations

import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

from labels.captioner import Captioner, CaptionerConfig
from labels.store import LabelStore
from pipeline.common import check_env_and_sim, Artifacts, BadInput, check_positive, config_hash, file_sha256
from trainer.env import DEFAULT_ENV, DEFAULT_SIM, EPISODE_STEPS, lanes_count, make_env
from trainer.metrics import run_episode

EVAL_SEED_BASE = 10_000  # episode i is seeded EVAL_SEED_BASE + i for every policy
RULES_POLICY = "rules-teacher"
PAPER_TABLE1 = {  # LLM-PPO Driver, Table 1 (highway-v0): SR %, SS_mean, SS_min
    "baseline": (70.0, 25.16, 2),
    "rs": (76.0, 27.22, 6),
    "il": (82.0, 27.85, 8),
}
POLICY_LABELS = {
    "baseline": "PPO baseline",
    "il": "PPO + imitation (il)",
    "rs": "PPO + reward shaping (rs)",
    "il+rs": "PPO + imitation + shaping",
    "prll-pr": "PRLL policy regulariser",
    "prll-rs": "PRLL preference reward",
    "prll": "PRLL (regulariser + reward)",
    RULES_POLICY: "rules teacher as a policy",
}


@dataclass
class EvaluateConfig:
    """Settings of the evaluate stage."""

    home: str = "artifacts"
    env_id: str = DEFAULT_ENV
    episodes: int = 50
    """Evaluation episodes per policy, seeded 10000 + i (the same list for every policy)."""
    max_steps: int = EPISODE_STEPS
    policies: list[str] = field(default_factory=list)
    """Policies to evaluate: model names under models/ and/or rules-teacher; default: all."""
    granularity: str = "coarse"
    """Captioner granularity the rules-teacher policy reads."""
    sim: str = DEFAULT_SIM
    """Simulator: fast (exact fast core, the default) or stock (highway-env's own code).
    Both give the same trajectories, so the choice is not part of any run's identity."""

    def validate(self) -> None:
        check_env_and_sim(self.env_id, self.sim)
        check_positive("episodes", self.episodes)
        check_positive("max_steps", self.max_steps)


ORDER = ["baseline", "rs", "il", "il+rs", "prll-pr", "prll-rs", "prll", RULES_POLICY]


def discover_policies(cfg: EvaluateConfig, art: Artifacts) -> list[str]:
    if cfg.policies:
        for p in cfg.policies:
            if p != RULES_POLICY and not art.model(p).exists():
                raise BadInput(f"no model {art.model(p)}; train it with `llmppo retrain` or drop it from --policy")
        return list(cfg.policies)
    found = sorted(p.stem for p in art.models.glob("*.zip")) if art.models.exists() else []
    return sorted(found, key=lambda p: (ORDER.index(p) if p in ORDER else len(ORDER), p)) + [RULES_POLICY]


def eval_run_id(cfg: EvaluateConfig, art: Artifacts, policy: str) -> str:
    identity = file_sha256(art.model(policy)) if policy != RULES_POLICY else f"rules:{cfg.granularity}"
    return "eval-" + config_hash({"policy": policy, "identity": identity, "env": cfg.env_id,
                                  "episodes": cfg.episodes, "max_steps": cfg.max_steps, "seed_base": EVAL_SEED_BASE})


def evaluate_policy(cfg: EvaluateConfig, policy: str, run_id: str) -> list[dict]:
    """Run ``cfg.episodes`` deterministic episodes of one policy; return evaluation rows."""
    import torch

    torch.set_num_threads(1)
    art = Artifacts(cfg.home)
    if policy == RULES_POLICY:
        from trainer.policies import RulesPolicy

        agent = RulesPolicy(Captioner(CaptionerConfig(lanes_count(cfg.env_id), cfg.granularity)))
    else:
        from stable_baselines3 import PPO

        agent = PPO.load(str(art.model(policy)), device="cpu")
    env = make_env(cfg.env_id, cfg.max_steps, sim=cfg.sim)
    rows = []
    for i in range(cfg.episodes):
        r = run_episode(env, agent, seed=EVAL_SEED_BASE + i, episode=i)
        rows.append({"run_id": run_id, "policy": policy, "episode": r.episode, "seed": r.seed,
                     "survival_steps": r.survival_steps, "crashed": r.crashed, "mean_speed": r.mean_speed,
                     "total_reward": r.total_reward, "env_id": cfg.env_id, "max_steps": cfg.max_steps})
    env.close()
    return rows


def _worker(args):
    return evaluate_policy(*args)


def format_table(rows: list[dict], env_id: str, max_steps: int) -> str:
    """The paper's Table 1 shape: one row per policy, SS_min, SS_mean, SR%, plus mean speed."""
    lines = [
        f"Evaluation on {env_id}, episodes of at most {max_steps} steps, same seeds for every policy",
        f"{'policy':<30} {'episodes':>8} {'SS_min':>7} {'SS_mean':>8} {'SR%':>6} {'speed m/s':>9} {'return':>7}"
        f"   paper SR% / SS_mean / SS_min",
    ]
    for r in rows:
        paper = PAPER_TABLE1.get(r["policy"])
        paper_txt = f"   {paper[0]:.0f} / {paper[1]:.2f} / {paper[2]}" if paper else ""
        lines.append(
            f"{POLICY_LABELS.get(r['policy'], r['policy']):<30} {r['episodes']:>8} {r['ss_min']:>7} "
            f"{r['ss_mean']:>8.2f} {r['sr']:>6.1f} {r['mean_speed']:>9.2f} {r['mean_return']:>7.2f}{paper_txt}"
        )
    lines.append("(paper: LLM-PPO Driver Table 1, highway-v0; SR% = episodes without a crash)")
    return "\n".join(lines)


def run(cfg: EvaluateConfig, jobs: int = 1, log=print) -> dict:
    cfg.validate()
    art = Artifacts(cfg.home)
    policies = discover_policies(cfg, art)
    run_ids = {p: eval_run_id(cfg, art, p) for p in policies}
    with LabelStore(art.store) as store:
        todo = [p for p in policies if not store.has_evaluation(run_ids[p], p, cfg.episodes)]
    started = time.time()
    if todo:
        log(f"evaluate: {len(todo)} of {len(policies)} policies x {cfg.episodes} episodes on {cfg.env_id}")
        args = [(cfg, p, run_ids[p]) for p in todo]
        if jobs > 1 and len(todo) > 1:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=ctx) as pool:
                results = list(pool.map(_worker, args))
        else:
            results = [_worker(a) for a in args]
        with LabelStore(art.store) as store:
            for rows in results:
                store.add_evaluations(rows)
    else:
        log("evaluate: every policy already evaluated with this protocol; printing the stored results")
    with LabelStore(art.store) as store:
        summary = {r["policy"]: r for r in store.evaluation_summary(list(run_ids.values()))}
    rows = [summary[p] for p in policies if p in summary]
    table = format_table(rows, cfg.env_id, cfg.max_steps)
    return {"rows": rows, "run_ids": run_ids, "table": table, "seconds": round(time.time() - started, 1)}
