"""Behaviour check for refactors: the same config must train the same weights and evaluate alike.

Runs the CLI only (``python -m pipeline.cli``), so it works unchanged across moves of the
modules behind it: a tiny rollout and rules labels on highway-fast-v0, then il, rs, prll-pr,
bc and bc+ppo at 512 steps, then an evaluation. Writes a JSON of every model's parameter
digests (tensor by tensor, from the zip's ``policy.pth``), its card's training identity and
labels digest, the stored states and label rows, and every evaluation row. Run it before and
after a change (``--root`` runs another checkout's CLI) and compare the two files:

    .venv/bin/python benchmarks/weights_check.py --root ../before-checkout --out /tmp/before.json
    .venv/bin/python benchmarks/weights_check.py --out /tmp/after.json --compare /tmp/before.json

Exit code 1 when ``--compare`` finds any difference.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ENV = "highway-fast-v0"
METHODS = ("il", "rs", "prll-pr", "bc", "bc+ppo")
STEPS = 512


def cli(root: Path, home: Path, *args: str) -> None:
    env = dict(os.environ, LLMPPO_HOME=str(home), MPLCONFIGDIR=str(home / "mpl"), PYTHONPATH=str(root))
    subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=root, env=env, check=True,
                   stdout=subprocess.DEVNULL)


def parameter_digests(model: Path) -> dict[str, str]:
    import torch

    with zipfile.ZipFile(model) as archive:
        state = torch.load(io.BytesIO(archive.read("policy.pth")), map_location="cpu", weights_only=True)
    return {name: hashlib.sha256(tensor.numpy().tobytes()).hexdigest()[:16] for name, tensor in state.items()}


def stored_rows(store: Path) -> dict[str, list]:
    """The rows a refactor must not change: states (caption, features) and every label table."""
    import duckdb

    queries = {
        "states": "SELECT state_key, captioner, caption, features::VARCHAR FROM states ORDER BY ALL",
        "expert_actions": "SELECT state_key, teacher, prompt_version, action FROM expert_actions ORDER BY ALL",
        "critic_scores": "SELECT state_key, teacher, prompt_version, action, score FROM critic_scores ORDER BY ALL",
        "suggestions": "SELECT state_key, teacher, prompt_version, rank, text FROM suggestions ORDER BY ALL",
        "preferences": "SELECT * EXCLUDE (created_at) FROM preferences ORDER BY ALL",
        "action_similarity": "SELECT state_key, teacher, action, round(similarity, 12) FROM action_similarity ORDER BY ALL",
    }
    con = duckdb.connect(str(store), read_only=True)
    try:
        return {name: [list(r) for r in con.execute(sql).fetchall()] for name, sql in queries.items()}
    finally:
        con.close()


def card_identity(card: Path) -> dict:
    c = json.loads(card.read_text())
    return {"training": c.get("training"), "labels_digest": c.get("labels_digest")}


def evaluation_rows(store: Path) -> list[list]:
    import duckdb

    con = duckdb.connect(str(store), read_only=True)
    try:
        columns = [c for (c,) in con.execute(
            "SELECT column_name FROM information_schema.columns WHERE table_name = 'evaluations' "
            "AND column_name NOT IN ('run_id', 'created_at', 'wall_seconds') ORDER BY ordinal_position").fetchall()]
        rows = con.execute(f"SELECT {', '.join(columns)} FROM evaluations ORDER BY policy, episode").fetchall()
    finally:
        con.close()
    return [columns] + [[round(v, 12) if isinstance(v, float) else v for v in row] for row in rows]


def run(root: Path, home: Path) -> dict:
    cli(root, home, "rollout", "--env", ENV, "--timesteps", "256", "--episodes", "4")
    cli(root, home, "label", "--tasks", "expert,critic,suggest,prefer")
    for method in METHODS:
        cli(root, home, "retrain", "-m", method, "--env", ENV, "--timesteps", str(STEPS))
    cli(root, home, "evaluate", "--env", ENV, "--episodes", "4")
    models = sorted((home / "models").rglob("*.zip"))
    return {"models": {str(m.relative_to(home / "models")): parameter_digests(m) for m in models},
            "cards": {str(m.relative_to(home / "models")): card_identity(m.with_suffix(".json")) for m in models},
            "stored": stored_rows(home / "labels.duckdb"),
            "evaluations": evaluation_rows(home / "labels.duckdb")}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--compare", type=Path, help="an earlier --out to compare with")
    parser.add_argument("--root", type=Path, default=ROOT, help="the checkout whose CLI runs (default: this one)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        result = run(args.root.resolve(), Path(tmp) / "home")
    args.out.write_text(json.dumps(result, indent=1, sort_keys=True))
    print(f"weights_check: {len(result['models'])} models, {len(result['evaluations']) - 1} evaluation rows -> {args.out}")
    if not args.compare:
        return 0
    before = json.loads(args.compare.read_text())
    problems = [f"model {m}: differs" for m in sorted(set(before["models"]) | set(result["models"]))
                if before["models"].get(m) != result["models"].get(m)]
    problems += [f"card {m}: training identity or labels digest differs" for m in sorted(result["cards"])
                 if before.get("cards", {}).get(m) != result["cards"][m]]
    problems += [f"stored {t} rows differ" for t in result["stored"] if before.get("stored", {}).get(t) != result["stored"][t]]
    if before["evaluations"] != result["evaluations"]:
        problems.append("evaluation rows differ")
    for p in problems:
        print("weights_check:", p)
    print("weights_check: identical" if not problems else f"weights_check: {len(problems)} differences")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
