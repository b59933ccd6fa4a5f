"""Training on N envs against 1, on the validation seeds: is N a setting that learns as well?

For every cell of the experiment that trained on N envs (``--n-envs N --eval-seeds validation``),
the store is searched for a cell of any experiment with the same config apart from
``training.n_envs`` (the same method, seed, budget, labels, observation and evaluation seeds), and
the two are compared per method with the report's statistics (pipeline/report/stats.py, rliable):
the IQM of the env return at each N, the IQM difference N - 1 with its 95% stratified bootstrap
interval, and P(N > 1). A cell with no 1-env twin is listed, not compared.

    .venv/bin/python benchmarks/select_n_envs.py --experiment select-nenvs2 [--home artifacts]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import cards, defaults  # noqa: E402
from pipeline.infra.common import Artifacts  # noqa: E402
from pipeline.records import Store  # noqa: E402
from pipeline.report import stats  # noqa: E402

CELLS = """SELECT c.experiment, c.cell, c.method, c.seed, c.config, avg(e.total_reward) AS env_return,
       100 * avg(CASE WHEN e.crashed THEN 0 ELSE 1 END) AS sr
FROM experiment_cells c JOIN evaluations e ON e.run_id = c.eval_run_id AND e.policy = c.model
GROUP BY ALL ORDER BY c.experiment, c.cell"""


def twin_key(config: str) -> str:
    """A cell's config without the envs it trained on (absent means 1)."""
    c = json.loads(config)
    c["training"].pop("n_envs", None)
    return json.dumps(c, sort_keys=True)


def pairs(rows: list[dict], experiment: str) -> tuple[dict[str, list[tuple[dict, dict]]], list[dict]]:
    """Method -> [(1-env cell, N-env cell)] in seed order, and the N-env cells without a twin. Where
    several experiments hold the same 1-env training (an adopted model), the first by name is its twin."""
    ones = {}
    for r in rows:
        if cards.recorded(json.loads(r["config"])["training"], "n_envs") == 1:
            ones.setdefault(twin_key(r["config"]), r)
    found: dict[str, list[tuple[dict, dict]]] = {}
    alone = []
    for r in sorted((r for r in rows if r["experiment"] == experiment), key=lambda r: (r["method"], r["seed"])):
        twin = ones.get(twin_key(r["config"]))
        if twin is None:
            alone.append(r)
        else:
            found.setdefault(r["method"], []).append((twin, r))
    return found, alone


def table(found: dict[str, list[tuple[dict, dict]]], n: int) -> list[str]:
    lines = [f"| method | seeds | n_envs 1 | n_envs {n} | IQM difference {n} - 1 [95% CI] | P({n} > 1) [95% CI] |",
             "|---|---|---|---|---|---|"]
    for method, cells in found.items():
        one = [round(a["env_return"], 9) for a, _ in cells]
        many = [round(b["env_return"], 9) for _, b in cells]
        j = stats.judge(many, one)

        def side(k):
            xs = [c[k]["env_return"] for c in cells]
            srs = [c[k]["sr"] for c in cells]
            std = statistics.stdev(xs) if len(xs) > 1 else 0.0
            return f"{statistics.mean(xs):.2f} ± {std:.2f} (SR {statistics.mean(srs):.1f}%; " + ", ".join(f"{x:.2f}" for x in xs) + ")"

        diff = f"{j.difference.point:.2f} [{j.difference.low:.2f}, {j.difference.high:.2f}]" if j else "n/a"
        p = f"{j.improvement.point:.2f} [{j.improvement.low:.2f}, {j.improvement.high:.2f}]" if j else "n/a"
        lines.append(f"| {method} | {len(cells)} | {side(0)} | {side(1)} | {diff} | {p} |")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiment", required=True, help="the experiment of the N-env cells")
    parser.add_argument("--home", default=defaults.HOME)
    args = parser.parse_args()
    with Store(Artifacts(args.home).store, read_only=True) as store:
        columns, values = store.query(CELLS)
    rows = [dict(zip(columns, v)) for v in values]
    found, alone = pairs(rows, args.experiment)
    ns = {cards.recorded(json.loads(b["config"])["training"], "n_envs") for cells in found.values() for _, b in cells}
    if len(ns) != 1:
        print(f"error: {args.experiment} has cells at n_envs {sorted(ns) or 'none'} with 1-env twins; want one N",
              file=sys.stderr)
        return 2
    print("\n".join(table(found, ns.pop())))
    for method, cells in found.items():
        print(f"{method}: the 1-env twins are " + ", ".join(f"{a['experiment']}/{a['cell']}" for a, _ in cells))
    for r in alone:
        print(f"no 1-env twin for {r['cell']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
