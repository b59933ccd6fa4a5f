"""``--sim envpool`` through the CLI: a guided retrain on EnvPool hits the rollout's labels and records what it
trained on, evaluation stays on the exact core, and every combination EnvPool cannot serve exits 2 (rollout and
rounds on EnvPool: tests/pipeline/test_envpool_rollout.py)."""

from __future__ import annotations

import json
import sys

import pytest
from cli_runner import llmppo

from pipeline.stages import evaluate
from pipeline.stages.experiment import ExperimentConfig, _eval_config, plan
from pipeline.stages.retrain import RetrainConfig
from trainer.envs.factory import make_env

ENV = "highway-fast-v0"  # the tiny home's env (tests/conftest.py)


def _sql(home, query: str) -> list[dict]:
    r = llmppo(home, "sql", query, "--format", "json")
    assert r.exit_code == 0, r.stderr
    return json.loads(r.stdout)


def _counts(home) -> list[dict]:
    return _sql(home, "select (select count(*) from runs) r, (select count(*) from teacher_calls) c, "
                      "(select count(*) from expert_actions) e")


def test_guided_retrain_on_envpool_hits_labels_and_evaluation_stays_exact(labelled_copy, monkeypatch):
    monkeypatch.setenv("LLMPPO_SIM", "envpool")  # the variable, as `make retrain SIM=envpool` passes it
    r = llmppo(labelled_copy, "retrain", "-m", "il", "--env", ENV, "--timesteps", "256")
    assert r.exit_code == 0, r.stderr
    card = json.loads((labelled_copy / "models" / "il.json").read_text())
    assert card["sim"] == "envpool" and card["training"]["sim"] == "envpool"
    assert card["training"]["envpool"] == "1.2.5"
    guidance = card["guidance"]
    assert guidance["steps"] == 256 and "imitation" in guidance["term_means"]  # the term is logged...
    assert guidance["hits"]["imitation"] > 0, guidance  # ...and the rollout's labels (fast core) key EnvPool's states
    # the evaluation ignores the training simulator: LLMPPO_SIM=envpool is refused, the default runs on fast
    r = llmppo(labelled_copy, "evaluate", "--env", ENV, "--episodes", "1", "--policy", "il")
    assert r.exit_code == 2 and "for training only" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    monkeypatch.delenv("LLMPPO_SIM")
    sims = []
    monkeypatch.setattr(evaluate, "make_env", lambda *a, **kw: sims.append(kw["sim"]) or make_env(*a, **kw))
    r = llmppo(labelled_copy, "evaluate", "--env", ENV, "--episodes", "1", "--policy", "il", "--jobs", "1")
    assert r.exit_code == 0, r.stderr
    assert sims and set(sims) == {"fast"}  # the exact core, whatever the model was trained on
    assert _sql(labelled_copy, "select count(*) n from evaluations where policy = 'il'") == [{"n": 1}]
    carrying = _sql(labelled_copy, "select distinct stage from runs where config::VARCHAR like '%envpool%'")
    assert carrying == [{"stage": "retrain"}]  # only the training records it; evaluations have no sim to carry


def test_an_envpool_identity_differs_and_fast_and_stock_identities_stay():
    for method in ("baseline", "il"):
        fast, stock, pool = (RetrainConfig(method=method, sim=s).training_config() for s in ("fast", "stock", "envpool"))
        assert fast == stock and "sim" not in fast and "envpool" not in fast
        assert pool == fast | {"sim": "envpool", "envpool": "1.2.5"}
    assert RetrainConfig(method="bc", sim="envpool").training_config() == RetrainConfig(method="bc").training_config()


def test_an_experiment_on_envpool_trains_there_and_evaluates_on_the_fast_core(tmp_path):
    cfg = ExperimentConfig(home=str(tmp_path), methods=["baseline", "il"], seeds=[0], sim="envpool", env_id=ENV)
    cfg.validate()
    cells = plan(cfg)
    assert {c.retrain.sim for c in cells} == {"envpool"} and {_eval_config(cfg, c).sim for c in cells} == {"fast"}


BAD = [
    pytest.param(("evaluate", "--sim", "envpool"), "for training only", id="evaluate"),
    pytest.param(("retrain", "-m", "baseline", "--algo", "sac", "--sim", "envpool"), "not --algo sac", id="sac"),
    pytest.param(("rounds", "-m", "ellm", "--algo", "sac", "--sim", "envpool"), "not --algo sac", id="rounds-sac"),
]


@pytest.mark.parametrize("args, message", BAD)
def test_what_envpool_cannot_serve_exits_2_and_changes_nothing(labelled_copy, args, message):
    before = _counts(labelled_copy)
    models = sorted((labelled_copy / "models").iterdir())
    r = llmppo(labelled_copy, *args, "--env", ENV)
    assert r.exit_code == 2 and message in r.stderr, (r.exit_code, r.stderr)
    assert "Traceback" not in r.stderr and r.stdout == "" and len(r.stderr.strip().splitlines()) == 1
    assert _counts(labelled_copy) == before and sorted((labelled_copy / "models").iterdir()) == models


@pytest.mark.parametrize("command", [("retrain", "-m", "baseline"), ("rollout",), ("rounds",)],
                         ids=lambda c: c[0])
def test_envpool_missing_or_without_the_port_exits_2_saying_what(tmp_path, monkeypatch, command):
    import envpool

    monkeypatch.setattr(envpool, "list_all_envs", lambda: ["Merge-v0"])
    r = llmppo(tmp_path, *command, "--sim", "envpool", "--env", ENV)
    assert r.exit_code == 2 and "has no HighwayFast-v0 (the port of highway-fast-v0)" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    monkeypatch.setitem(sys.modules, "envpool", None)  # what `import envpool` meets where it is not installed
    r = llmppo(tmp_path, *command, "--sim", "envpool", "--env", ENV)
    assert r.exit_code == 2, r.stderr
    assert r.stderr.strip() == ("error: --sim envpool needs EnvPool, which is not importable here: "
                                ".venv/bin/pip install envpool==1.2.5")
    assert not any(tmp_path.iterdir())
