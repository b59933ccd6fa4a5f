"""Reference rows of evaluate: the planner on request, the rules teacher via its labels beside the rules on
every state (with the miss share), the normaliser that says which one it is, and the held-out test range."""

import json

import pytest

from labels.store import labels_digest
from pipeline.infra.common import Artifacts, BadInput
from pipeline.records import Store
from pipeline.stages import evaluate

ENV = "highway-fast-v0"  # bookkeeping, not driving


def test_the_test_range_is_refused_without_a_protocol(tmp_path):
    cfg = evaluate.EvaluateConfig(home=str(tmp_path), env_id=ENV, episodes=1, seed_range="test")
    with pytest.raises(BadInput) as err:
        evaluate.run(cfg, log=lambda m: None)
    message = str(err.value)
    assert "\n" not in message and "50000+i" in message and "held out for declared protocols" in message
    assert "validation or evaluation" in message and "llmppo experiment --protocol FILE" in message
    assert not (tmp_path / "labels.duckdb").exists()  # nothing written
    declared = evaluate.EvaluateConfig(home=str(tmp_path), env_id=ENV, episodes=1, seed_range="test", protocol="p")
    declared.validate()
    assert declared.seeds.seed(0) == 50_000
    evaluate.EvaluateConfig(seed_range="validation").validate()


def test_the_planner_is_known_on_request_only_and_cached(tmp_path):
    art = Artifacts(str(tmp_path))
    cfg = evaluate.EvaluateConfig(home=str(tmp_path), env_id=ENV, episodes=1, max_steps=2)
    assert evaluate.PLANNER_POLICY == "ref:planner" and evaluate.PLANNER_POLICY not in evaluate.REFERENCES
    assert evaluate.PLANNER_POLICY not in evaluate.discover_policies(cfg, art)
    assert evaluate.policy_label("ref:planner") == "reference: 4-step look-ahead planner"
    asked = evaluate.EvaluateConfig(home=str(tmp_path), env_id=ENV, episodes=1, max_steps=2, policies=["ref:planner"])
    run_id = evaluate.eval_run_id(asked, art, "ref:planner")
    assert run_id == evaluate.eval_run_id(cfg, art, "ref:planner") != evaluate.eval_run_id(cfg, art, "ref:always-idle")
    out = evaluate.run(asked, log=lambda m: None)
    assert [r["policy"] for r in out["rows"]] == ["ref:planner"] and out["run_ids"]["ref:planner"] == run_id
    row = out["rows"][0]
    assert row["episodes"] == 1 and row["miss_share"] is None and "reference: 4-step look-ahead planner" in out["table"]
    log = []
    evaluate.run(asked, log=log.append)
    assert any("already evaluated" in m for m in log)


def test_the_rules_teacher_via_its_labels_beside_the_rules_on_every_state(labelled_copy):
    art = Artifacts(str(labelled_copy))
    cfg = evaluate.EvaluateConfig(home=str(labelled_copy), env_id=ENV, episodes=2, max_steps=10)
    policies = evaluate.discover_policies(cfg, art)
    assert evaluate.RULES_POLICY in policies and evaluate.RULES_VIA_LABELS == "teacher:rules@labels"
    assert evaluate.RULES_VIA_LABELS in policies and evaluate.PLANNER_POLICY not in policies
    out = evaluate.run(cfg, log=lambda m: None)
    by = {r["policy"]: r for r in out["rows"]}
    with Store(labelled_copy / "labels.duckdb", read_only=True) as store:
        _, rows = store.query("SELECT policy, sum(label_misses), sum(survival_steps), count(label_misses) "
                              "FROM evaluations GROUP BY policy")
    sql = {p: (misses, steps, n) for p, misses, steps, n in rows}
    misses, steps, n = sql[evaluate.RULES_VIA_LABELS]
    assert n == 2 and by[evaluate.RULES_VIA_LABELS]["miss_share"] == pytest.approx(misses / steps)
    assert sql[evaluate.RULES_POLICY][2] == 0 and by[evaluate.RULES_POLICY]["miss_share"] is None
    assert by["ref:always-idle"]["miss_share"] is None
    table = out["table"]
    assert "rules teacher via its labels" in table and "rules teacher on every state" in table
    assert "1 = the rules teacher via its labels)" in table
    floor, top = evaluate.anchors(out["rows"])
    assert top == by[evaluate.RULES_VIA_LABELS]["mean_return"] and floor == by["ref:always-slower"]["mean_return"]


def test_a_subset_of_the_labels_is_its_own_run(labelled_copy):
    art = Artifacts(str(labelled_copy))
    cfg = evaluate.EvaluateConfig(home=str(labelled_copy), env_id=ENV, episodes=1, max_steps=4)
    p = evaluate.RULES_VIA_LABELS
    full, digest = evaluate.teacher_labels(cfg, art, p)
    assert digest == labels_digest(full, {}) and len(full) > 2
    keys = sorted(full)
    half_a = {k: full[k] for k in keys[::2]}
    half_b = {k: full[k] for k in keys[1::2]}
    ids = {evaluate.eval_run_id(cfg, art, p, expert) for expert in (half_a, half_b, full)}
    assert len(ids) == 3 and evaluate.eval_run_id(cfg, art, p, full) == evaluate.eval_run_id(cfg, art, p)
    with pytest.raises(ValueError, match="follows no labels"):
        evaluate.eval_run_id(cfg, art, evaluate.RULES_POLICY, half_a)
    run_id = evaluate.eval_run_id(cfg, art, p, {})
    (row,) = evaluate.evaluate_policy(cfg, p, run_id, {})  # no labels at all: every step misses and idles
    assert row["run_id"] == run_id and row["label_misses"] == row["survival_steps"] == row["n_idle"]


def test_the_normaliser_says_which_rules_teacher_is_its_one():
    def row(policy, ret):
        return {"policy": policy, "mean_return": ret, "sr": 100.0, "mean_speed": 20.0, "distance": 1.0, "ss_min": 1,
                "ss_mean": 1.0, "action_mix": [0.2] * 5, "episodes": 1}
    rows = [row("ref:always-slower", 10.0), row("teacher:rules", 20.0)]
    assert evaluate.anchors(rows) == (10.0, 20.0)
    assert "1 = the rules teacher on every state)" in evaluate.format_table(rows, ENV, 30)
    rows.append(row("teacher:rules@labels", 15.0) | {"miss_share": 0.25})
    assert evaluate.anchors(rows) == (10.0, 15.0)
    table = evaluate.format_table(rows, ENV, 30)
    assert "1 = the rules teacher via its labels)" in table and " 25.0 " in table
    assert evaluate.normalised_score(20.0, *evaluate.anchors(rows)) == pytest.approx(2.0)


def test_results_files_carry_label_misses_and_old_ones_still_import(tmp_path):
    rows = [{"run_id": "eval-x", "policy": "teacher:rules@labels", "episode": e, "seed": 10_000 + e,
             "survival_steps": 10, "crashed": False, "mean_speed": 20.0, "total_reward": 5.0, "env_id": ENV,
             "max_steps": 10, "distance": 100.0, "label_misses": e} for e in range(2)]
    with Store(tmp_path / "a.duckdb") as store:
        store.add_evaluations(rows)
        store.con.execute("INSERT INTO runs VALUES ('experiment-x', 'experiment', ?, now(), now(), 'ok', 0)",
                          [json.dumps({"name": "x", "references": {"teacher:rules@labels": "eval-x"}})])
        data = json.loads(json.dumps(store.export_experiment("x"), default=str))
        assert store.evaluation_summary(["eval-x"])[0]["miss_share"] == pytest.approx(1 / 20)
    assert [r["label_misses"] for r in data["evaluations"]] == [0, 1]
    with Store(tmp_path / "b.duckdb") as store:
        store.import_experiment(data)
        assert store.evaluation_summary(["eval-x"])[0]["miss_share"] == pytest.approx(1 / 20)
    old = data | {"evaluations": [{k: v for k, v in r.items() if k != "label_misses"} for r in data["evaluations"]]}
    with Store(tmp_path / "c.duckdb") as store:
        assert store.import_experiment(old)["evaluations"] == 2
        assert store.con.execute("SELECT count(label_misses) FROM evaluations").fetchall() == [(0,)]
        assert store.evaluation_summary(["eval-x"])[0]["miss_share"] is None
