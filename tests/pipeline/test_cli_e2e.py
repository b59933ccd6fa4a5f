"""A tiny end-to-end run through the real CLI (subprocesses, real exit codes)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def llmppo(home, *args, check=True):
    env = dict(os.environ, LLMPPO_HOME=str(home), PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True, env=env, cwd=REPO)
    if check and proc.returncode != 0:
        raise AssertionError(f"llmppo {' '.join(args)} exited {proc.returncode}:\n{proc.stderr}")
    return proc


def sql(home, query):
    out = llmppo(home, "sql", query, "--format", "json").stdout
    return json.loads(out)


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    return tmp_path_factory.mktemp("e2e")


def test_end_to_end(home):
    r = llmppo(home, "rollout", "--timesteps", "256", "--episodes", "3")
    assert "wrote 1 parts" in r.stderr
    assert len(list((home / "trajectories").glob("run=*/part-*.parquet"))) == 1

    first = llmppo(home, "label")
    calls = sql(home, "select count(*) as n from teacher_calls")[0]["n"]
    keys = sql(home, "select count(distinct state_key) as n from trajectories")[0]["n"]
    assert calls == 2 * keys > 0  # expert + critic, once per distinct key
    assert f"{calls} teacher calls" in first.stderr

    again = llmppo(home, "label")
    assert "0 teacher calls" in again.stderr
    assert sql(home, "select count(*) as n from teacher_calls")[0]["n"] == calls

    r = llmppo(home, "retrain", "--method", "il", "--method", "rs", "--timesteps", "256")
    assert "label hit rate" in r.stderr and "distinct state keys" in r.stderr
    assert sql(home, "select count(*) as n from teacher_calls")[0]["n"] == calls  # no teacher in retraining
    card = json.loads((home / "models" / "il.json").read_text())
    g = card["guidance"]
    assert g["lookups"] == 256 and sum(g["hits"].values()) + sum(g["misses"].values()) == 256
    assert card["labels_digest"] and card["teacher"] == "rules" and card["versions"]["highway-env"] == "1.12.1"

    r = llmppo(home, "retrain", "--method", "baseline", "--timesteps", "256")
    assert "baseline: up to date" in r.stderr  # the rollout's baseline is reused, not retrained

    r = llmppo(home, "evaluate", "--episodes", "2")
    table = r.stdout
    for row in ("PPO baseline", "PPO + imitation (il)", "PPO + reward shaping (rs)", "rules teacher as a policy"):
        assert row in table
    n = sql(home, "select count(*) as n from evaluations")[0]["n"]
    assert n == 8
    again = llmppo(home, "evaluate", "--episodes", "2")
    assert "already evaluated" in again.stderr and again.stdout == table
    assert sql(home, "select count(*) as n from evaluations")[0]["n"] == 8

    out = llmppo(home, "sql", "select count(*) from states").stdout
    assert str(keys) in out
    bad = llmppo(home, "sql", "drop table states", check=False)
    assert bad.returncode == 2 and "read-only" in bad.stderr and "Traceback" not in bad.stderr
    assert sql(home, "select count(*) as n from states")[0]["n"] == keys


def test_bad_inputs_exit_2_and_change_nothing(home, tmp_path):
    if not (home / "labels.duckdb").exists():
        pytest.skip("needs the end-to-end run")
    before = sql(home, "select (select count(*) from teacher_calls) c, (select count(*) from expert_actions) e")

    r = llmppo(home, "retrain", "--method", "dagger", check=False)
    assert r.returncode == 2 and "unknown method" in r.stderr
    r = llmppo(home, "rollout", "--timesteps", "-5", check=False)
    assert r.returncode == 2 and "timesteps must be a positive" in r.stderr
    r = llmppo(home, "evaluate", "--sim", "turbo", check=False)
    assert r.returncode == 2 and "unknown simulator" in r.stderr
    r = llmppo(home, "experiment", "--sweep", "alpha=x", check=False)
    assert r.returncode == 2 and "values must be numbers" in r.stderr
    r = llmppo(home, "experiment", "--seeds", "0,a", check=False)
    assert r.returncode == 2 and "bad --seeds" in r.stderr
    r = llmppo(home, "report", "--experiment", "nothing-here", "--out", str(tmp_path / "r"), check=False)
    assert r.returncode == 2 and "no finished cells" in r.stderr

    corrupt = tmp_path / "corrupt"
    shutil.copytree(home, corrupt)
    part = next((corrupt / "trajectories").glob("run=*/part-*.parquet"))
    part.write_bytes(b"PAR1 this is not parquet")
    r = llmppo(corrupt, "label", check=False)
    assert r.returncode == 2 and "corrupt Parquet" in r.stderr and "Traceback" not in r.stderr

    empty = tmp_path / "empty"
    r = llmppo(empty, "label", check=False)
    assert r.returncode == 2 and "no trajectories" in r.stderr

    holder = subprocess.Popen([sys.executable, "-c", "import duckdb, sys, time; c = duckdb.connect(sys.argv[1]);"
                               " print('ok', flush=True); time.sleep(60)", str(home / "labels.duckdb")],
                              stdout=subprocess.PIPE)
    try:
        assert holder.stdout.readline().strip() == b"ok"
        r = llmppo(home, "label", check=False)
        assert r.returncode == 2 and "store is busy" in r.stderr
    finally:
        holder.kill()
        holder.wait()
    assert sql(home, "select (select count(*) from teacher_calls) c, (select count(*) from expert_actions) e") == before


def test_prll_through_the_cli(home):
    if not (home / "labels.duckdb").exists():
        pytest.skip("needs the end-to-end run")
    llmppo(home, "label", "--tasks", "suggest,prefer")
    calls = sql(home, "select count(*) as n from teacher_calls")[0]["n"]
    r = llmppo(home, "retrain", "-m", "prll", "--timesteps", "256")
    assert "prll_reg" in r.stderr and "preference" in r.stderr
    assert sql(home, "select count(*) as n from teacher_calls")[0]["n"] == calls  # zero teacher calls in retraining
    card = json.loads((home / "models" / "prll.json").read_text())
    assert card["labels_loaded"]["similarity"] > 0 and card["prompt_versions"]["suggest"] == "rules-1-k3"
    r = llmppo(home, "evaluate", "--episodes", "2", "--policy", "prll", "--policy", "baseline")
    assert "PRLL (regulariser + reward)" in r.stdout and "PPO baseline" in r.stdout


def test_help_explains_every_command(home):
    for cmd in ("rollout", "label", "retrain", "evaluate", "experiment", "report", "sql"):
        r = llmppo(home, cmd, "--help")
        assert r.returncode == 0 and "Usage" in r.stdout
    assert "--sim" in llmppo(home, "retrain", "--help").stdout
    assert "--sweep" in llmppo(home, "experiment", "--help").stdout
