"""The pipeline end to end through the real CLI; each test builds its own home.

test_end_to_end runs rollout -> label -> retrain -> evaluate in subprocesses (the real
process boundary and exit codes); the re-runs that must repeat no work, and the reads, run
in-process. Validation, exit codes and --help are tested in-process in tests/pipeline/test_cli.py.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from cli_runner import llmppo as llmppo_here

REPO = Path(__file__).resolve().parents[2]
ENV = "highway-fast-v0"


def llmppo(home, *args, check=True):
    # the fast env through LLMPPO_ENV, as a user would set it: these tests check the pipeline, not driving
    env = dict(os.environ, LLMPPO_HOME=str(home), LLMPPO_ENV=ENV, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True, env=env, cwd=REPO)
    if check and proc.returncode != 0:
        raise AssertionError(f"llmppo {' '.join(args)} exited {proc.returncode}:\n{proc.stderr}")
    return proc


def here(home, *args):
    """``llmppo ARGS`` in this process, exit code 0 asserted."""
    r = llmppo_here(home, *args)
    assert r.exit_code == 0, f"llmppo {' '.join(args)} exited {r.exit_code}:\n{r.stderr}"
    return r


def sql(home, query):
    """Checks read the store in-process: the same ``llmppo sql``, without a process start each."""
    r = llmppo_here(home, "sql", query, "--format", "json")
    assert r.exit_code == 0, r.stderr
    return json.loads(r.stdout)


def test_end_to_end(tmp_path):
    home = tmp_path
    r = llmppo(home, "rollout", "--timesteps", "256", "--episodes", "3")
    assert "wrote 1 parts" in r.stderr
    assert len(list((home / "trajectories").glob("run=*/part-*.parquet"))) == 1

    first = llmppo(home, "label")
    calls = sql(home, "select count(*) as n from teacher_calls")[0]["n"]
    keys = sql(home, "select count(distinct state_key) as n from trajectories")[0]["n"]
    assert calls == 2 * keys > 0  # expert + critic, once per distinct key
    assert f"{calls} teacher calls" in first.stderr

    again = here(home, "label")
    assert "0 teacher calls" in again.stderr
    assert sql(home, "select count(*) as n from teacher_calls")[0]["n"] == calls

    r = llmppo(home, "retrain", "--method", "il", "--method", "rs", "--timesteps", "256")
    assert "label hit rate" in r.stderr and "distinct state keys" in r.stderr
    assert sql(home, "select count(*) as n from teacher_calls")[0]["n"] == calls  # no teacher in retraining
    card = json.loads((home / "models" / "il.json").read_text())
    g = card["guidance"]
    assert g["lookups"] == 256 and sum(g["hits"].values()) + sum(g["misses"].values()) == 256
    assert card["labels_digest"] and card["teacher"] == "rules" and card["versions"]["highway-env"] == "1.12.1"

    r = here(home, "retrain", "--method", "baseline", "--timesteps", "256", "--env", ENV)
    assert "baseline: up to date" in r.stderr  # the rollout's baseline is reused, not retrained

    r = llmppo(home, "evaluate", "--episodes", "2")
    table = r.stdout
    for row in ("PPO baseline", "PPO + imitation (il)", "PPO + reward shaping (rs)", "rules teacher on every state",
                "rules teacher via its labels",
                "reference: always SLOWER"):
        assert row in table
    per_policy = sql(home, "select policy, count(*) as n from evaluations group by policy")
    assert {"baseline", "il", "rs", "teacher:rules"} <= {p["policy"] for p in per_policy}
    assert all(p["n"] == 2 for p in per_policy)  # every policy on the same 2 seeds
    n = sum(p["n"] for p in per_policy)
    again = here(home, "evaluate", "--episodes", "2", "--env", ENV)
    assert "already evaluated" in again.stderr and again.stdout == table
    assert sql(home, "select count(*) as n from evaluations")[0]["n"] == n

    out = here(home, "sql", "select count(*) from states").stdout
    assert str(keys) in out


@pytest.mark.slow  # ~15 s: make test-slow (CI runs it); tests/pipeline/test_label_prll.py covers PRLL in-process
def test_prll_through_the_cli(labelled_copy):
    """PRLL's tasks, training and evaluation through the CLI, in-process, on a private labelled home."""
    home = labelled_copy

    def ok(*args):
        r = llmppo_here(home, *args)
        assert r.exit_code == 0, f"llmppo {' '.join(args)} exited {r.exit_code}:\n{r.stderr}"
        return r

    def calls():
        return json.loads(ok("sql", "select count(*) as n from teacher_calls", "--format", "json").stdout)[0]["n"]

    ok("label", "--tasks", "suggest,prefer")
    before = calls()
    r = ok("retrain", "-m", "prll", "--timesteps", "256", "--env", ENV)
    assert "prll_reg" in r.stderr and "preference" in r.stderr
    assert calls() == before  # zero teacher calls in retraining
    card = json.loads((home / "models" / "prll.json").read_text())
    stored = json.loads(ok("sql", "select distinct prompt_version as v from suggestions", "--format", "json").stdout)
    assert card["labels_loaded"]["similarity"] > 0 and [{"v": card["prompt_versions"]["suggest"]}] == stored
    assert card["prompt_versions"]["suggest"].endswith("-k3")  # the default k
    r = ok("evaluate", "--episodes", "2", "--policy", "prll", "--policy", "baseline", "--env", ENV)
    assert "PRLL (regulariser + reward)" in r.stdout and "PPO baseline" in r.stdout

    # PRLL's own systems (issue 16) on the same labels: ELLM, PRLL on DQN and on SAC, zero teacher calls
    for args in (("-m", "ellm"), ("-m", "prll", "--algo", "dqn"), ("-m", "prll", "--algo", "sac")):
        r = ok("retrain", *args, "--timesteps", "128", "--env", ENV)  # training itself: tests/trainer/test_prll_*.py
    assert "prll_reg" in r.stderr and "preference" in r.stderr
    assert calls() == before
    cards = {n: json.loads((home / "models" / f"{n}.json").read_text()) for n in ("ellm", "prll-dqn", "prll-sac")}
    assert cards["ellm"]["guidance"]["hits"]["ellm"] > 0 and "algo" not in cards["ellm"]["training"]
    assert cards["prll-dqn"]["training"]["algo"] == "dqn" and cards["prll-sac"]["training"]["algo"] == "sac"
    r = ok("evaluate", "--episodes", "2", "--policy", "ellm", "--policy", "prll-dqn", "--policy", "prll-sac",
           "--env", ENV)
    for row in ("ELLM similarity reward", "PRLL (regulariser + reward) (DQN)", "PRLL (regulariser + reward) (SAC)"):
        assert row in r.stdout
    bad = llmppo_here(home, "retrain", "-m", "il", "--algo", "sac", "--timesteps", "256", "--env", ENV)
    assert bad.exit_code == 2 and "cannot train on sac" in bad.stderr
