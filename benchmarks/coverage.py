"""Label coverage: the hit rate of retraining before and after labelling rounds, coarse and fine.

For each granularity, in its own home under ``--root``: roll out the baseline (reused from
``--baseline-from`` when given, so every home labels the same policy's states), label
expert and critic with the rules teacher, run ``llmppo rounds`` (il, the defaults), then
retrain il on every round's labels with held-out training seeds (``--holdout-seeds``, not
the rounds' seed 0), with ``--on-miss none`` and ``nearest``. Prints the rounds table (what
``llmppo report`` shows) and the held-out hit rates, and writes them to ``--out`` as JSON.

``--method prll --algo sac`` measures PRLL's labels on a SAC learner's own states:
the rounds retrain SAC, and PRLL's lookups outside its critical-step gate are reported as a
share of their own ("gated"), not as misses.

Every stage is resumable and idempotent, so a second run recomputes nothing and reprints.
At the defaults (highway-v0, 10000 steps) it takes about an hour on 2 cores.

    python benchmarks/coverage.py --root /tmp/coverage --baseline-from artifacts
    python benchmarks/coverage.py --root /tmp/coverage-sac --baseline-from artifacts --granularity coarse \
        --method prll --algo sac --timesteps 5000
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from labels.table import MISS_POLICIES  # noqa: E402
from labels.vocab import GRANULARITIES  # noqa: E402
from pipeline import defaults  # noqa: E402
from pipeline.infra.common import Artifacts  # noqa: E402
from pipeline.records import Store  # noqa: E402
from pipeline.report import tables as report  # noqa: E402
from pipeline.report.queries import ROUNDS_SQL  # noqa: E402
from pipeline.stages import label, retrain, rollout, rounds  # noqa: E402


def hit_rates(card: dict) -> tuple[float, float]:
    g = card["guidance"]
    hits, near, miss = (sum((g.get(k) or {}).values()) for k in ("hits", "nearest", "misses"))
    total = max(hits + near + miss, 1)
    return 100 * hits / total, 100 * near / total


def gated_share(g: dict) -> float:
    """PRLL's lookups outside its critical gate, as a share of all lookups of every term."""
    counts = {k: sum((g.get(k) or {}).values()) for k in ("hits", "nearest", "misses", "gated")}
    return counts["gated"] / max(sum(counts.values()), 1)


def measure(home: Path, granularity: str, args, log) -> dict:
    art = Artifacts(home)
    if args.baseline_from and not art.model("baseline").exists():
        src = Artifacts(args.baseline_from)
        art.models.mkdir(parents=True, exist_ok=True)
        for path in (src.model("baseline"), src.model_card("baseline")):
            shutil.copy2(path, art.models / path.name)
    rollout.run(rollout.RolloutConfig(home=str(home), env_id=args.env, timesteps=args.timesteps,
                                      granularity=granularity), log=log)  # the baseline (PPO) is round 0
    tasks = retrain.RetrainConfig(home=str(home), method=args.method, algo=args.algo).label_tasks
    label.run(label.LabelConfig(home=str(home), tasks=sorted({"expert", "critic", *tasks})), log=log)
    rows = rounds.run(rounds.RoundsConfig(home=str(home), rounds=args.rounds, env_id=args.env, method=args.method,
                                          algo=args.algo, timesteps=args.timesteps, granularity=granularity), log=log)
    holdout = []
    for seed in args.holdout_seeds:
        for on_miss in MISS_POLICIES:
            cfg = retrain.RetrainConfig(home=str(home), method=args.method, algo=args.algo, env_id=args.env,
                                        timesteps=args.timesteps, seed=seed, granularity=granularity,
                                        on_miss=on_miss, name=f"coverage/{args.method}-{args.algo}-s{seed}-{on_miss}")
            card = retrain.train(cfg, log=log, progress=False)["card"]
            exact, near = hit_rates(card)
            g = card["guidance"]
            holdout.append({"seed": seed, "on_miss": on_miss, "exact": exact, "nearest": near,
                            "keys_seen": g["distinct_keys_seen"],
                            "gated_share": gated_share(g)})
    with Store(art.store, read_only=True) as store:
        names, table = store.query(ROUNDS_SQL)
    return {"granularity": granularity, "rounds": [dict(zip(names, r)) for r in table], "holdout": holdout,
            "teacher_calls_per_round": [r["teacher_calls"] for r in rows]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=Path("/tmp/llmppo-coverage"))
    p.add_argument("--baseline-from", default=None, help="A home whose models/baseline.zip (and card) to reuse.")
    p.add_argument("--env", default=rollout.RolloutConfig.env_id)
    p.add_argument("--timesteps", type=int, default=defaults.TIMESTEPS)
    p.add_argument("--rounds", type=int, default=defaults.ROUNDS)
    p.add_argument("--granularity", nargs="+", default=list(GRANULARITIES))
    p.add_argument("--holdout-seeds", type=int, nargs="+", default=[1])
    p.add_argument("--method", default="il", help="The guided method of the rounds (il; prll for PRLL's labels).")
    p.add_argument("--algo", default="ppo", help="Its backbone (ppo, dqn, sac): rounds label that learner's states.")
    p.add_argument("--out", type=Path, default=None, help="Write the figures as JSON here.")
    args = p.parse_args()
    results = []
    for g in args.granularity:
        results.append(measure(args.root / g, g, args, log=lambda m: print(m, file=sys.stderr)))
    print(f"label coverage on {args.env}, {args.timesteps} steps per training, {args.method} on {args.algo}, "
          "rules teacher\n")
    print("\n".join(report.rounds_table([r for res in results for r in res["rounds"]])))
    print(f"\nheld-out training seeds on every round's labels ({args.method} on {args.algo}; PRLL's lookups outside "
          "its critical gate are neither hits nor misses, their share of lookups is 'gated %'):\n")
    print("| granularity | seed | on miss | exact hit rate % | nearest % | keys seen | gated % |\n"
          "|---|---|---|---|---|---|---|")
    for res in results:
        for h in res["holdout"]:
            print(f"| {res['granularity']} | {h['seed']} | {h['on_miss']} | {h['exact']:.1f} | {h['nearest']:.1f} | "
                  f"{h['keys_seen']} | {100 * h['gated_share']:.1f} |")
    if args.out:
        args.out.write_text(json.dumps({"env": args.env, "timesteps": args.timesteps, "method": args.method,
                                        "algo": args.algo, "results": results},
                                       indent=1, default=str) + "\n")


if __name__ == "__main__":
    main()
