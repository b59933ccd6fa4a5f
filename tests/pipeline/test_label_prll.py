"""The PRLL label tasks (suggest, prefer) and the offline similarity, on real stores."""

from pathlib import Path

import numpy as np

from labels.caption.scene import ACTION_SENTENCES, parse_caption
from labels.similarity import SentenceEncoder, max_cosine
from labels.teachers.gates import passes
from labels.teachers.http import HttpTeacherConfig
from pipeline.records import Store
from pipeline.stages.label import LabelConfig, run

QUIET = lambda m: None  # noqa: E731


def q(home, sql):
    with Store(Path(home) / "labels.duckdb", read_only=True) as s:
        return s.query(sql)[1]


def test_rules_prll_labels_for_gated_states_only(labelled_copy):
    cfg = LabelConfig(home=str(labelled_copy), tasks=["suggest", "prefer"], preferences=["cautious", "urgent"])
    first = run(cfg, log=QUIET)
    captions = dict(q(labelled_copy, "select state_key, caption from states"))
    gated = {k for k, c in captions.items() if passes("critical", parse_caption(c))}
    assert 0 < len(gated) < len(captions)  # the gate saves calls on this rollout
    assert first["gated_out"]["suggest"] == len(captions) - len(gated)
    assert first["calls"] == 3 * len(gated)  # suggest + two preferences, gated states only
    for table in ("suggestions", "action_similarity", "preferences"):
        keys = {r[0] for r in q(labelled_copy, f"select distinct state_key from {table}")}
        assert keys == gated, table
    assert q(labelled_copy, "select count(*) from suggestions")[0][0] == 3 * len(gated)  # k = 3
    assert q(labelled_copy, "select count(distinct preference) from preferences")[0][0] == 2
    n = q(labelled_copy, "select count(*) from teacher_calls")[0][0]
    again = run(cfg, log=QUIET)
    assert again["calls"] == 0 and q(labelled_copy, "select count(*) from teacher_calls")[0][0] == n

    # the stored similarities equal a direct computation with the same model
    encoder = SentenceEncoder()
    actions = encoder.encode(ACTION_SENTENCES)
    stored = q(labelled_copy, "select state_key, list(similarity order by action) from action_similarity group by 1")
    for key, sims in stored[:10]:
        texts = [r[0] for r in q(labelled_copy, f"select text from suggestions where state_key = '{key}' order by rank")]
        assert np.allclose(sims, max_cosine(actions, encoder.encode(texts)), atol=1e-5)
    # each distinct sentence was embedded once
    sentences = {r[0] for r in q(labelled_copy, "select distinct text from suggestions")} | set(ACTION_SENTENCES)
    assert q(labelled_copy, "select count(*) from sentence_embeddings")[0][0] == len(sentences)


def test_http_prll_labels_equal_rules(labelled_copy, teacher_server):
    tasks = ["suggest", "prefer"]
    run(LabelConfig(home=str(labelled_copy), tasks=tasks), log=QUIET)
    http = HttpTeacherConfig(base_url=teacher_server.base_url, model="test", concurrency=4)
    summary = run(LabelConfig(home=str(labelled_copy), teacher="http", tasks=tasks, http=http), log=QUIET)
    assert summary["calls"] == len(teacher_server.requests) > 0 and summary["failed"] == 0

    def table(sql, teacher):
        return q(labelled_copy, sql.format(t=teacher))

    sugg = "select state_key, rank, text from suggestions where teacher = '{t}' order by 1, 2"
    pref = "select state_key, preference, action, verdict from preferences where teacher = '{t}' order by 1, 2, 3"
    sim = "select state_key, action, similarity from action_similarity where teacher = '{t}' order by 1, 2"
    assert table(sugg, "http:test") == table(sugg, "rules")
    assert table(pref, "http:test") == table(pref, "rules")
    assert table(sim, "http:test") == table(sim, "rules")
    assert q(labelled_copy, "select distinct prompt_version from suggestions where teacher = 'http:test'") == [
        ("suggest-1-k3",)]


def test_label_plan_is_the_union_of_what_each_method_needs():
    from pipeline.methods import label_plan

    assert label_plan(["il", "rs", "ellm", "prll"]) == (["expert", "critic", "suggest", "prefer"], ["suggest"])
    assert label_plan(["prll"]) == (["suggest", "prefer"], [])  # PRLL's tasks inside its gate only
    assert label_plan(["ellm"]) == (["suggest"], ["suggest"])
    assert label_plan(["bc", "il", "baseline"]) == (["expert"], [])


def test_label_for_ellm_and_prll_asks_suggestions_everywhere_and_preferences_in_the_gate(labelled_copy):
    """One suggest call per state (ELLM needs them all, PRLL's gated ones are among them), preferences only
    inside the gate; each call row says the gate it was asked under; ELLM trains with no gated lookup,
    PRLL with its gate; the report counts each method's calls."""
    from pipeline.report import collect, queries, tables
    from pipeline.stages import retrain

    home = str(labelled_copy)
    env = "highway-fast-v0"
    prll_only = run(LabelConfig(home=home, for_methods=["prll"]), log=QUIET)
    prll_digest = retrain.load_labels(retrain.RetrainConfig(home=home, method="prll", env_id=env),
                                      retrain.Artifacts(home))[0].digest
    second = run(LabelConfig(home=home, for_methods=["ellm", "prll"]), log=QUIET)
    captions = dict(q(home, "select state_key, caption from states"))
    gated = {k for k, c in captions.items() if passes("critical", parse_caption(c))}
    assert 0 < len(gated) < len(captions)
    # PRLL's labels came first; ELLM adds only the suggestions outside the gate, and PRLL's table is unchanged
    assert prll_only["calls"] == 2 * len(gated) and second["calls"] == len(captions) - len(gated)
    assert retrain.load_labels(retrain.RetrainConfig(home=home, method="prll", env_id=env),
                               retrain.Artifacts(home))[0].digest == prll_digest
    first = {"calls": prll_only["calls"] + second["calls"], "gated_out": prll_only["gated_out"]}
    suggested = {r[0] for r in q(home, "select distinct state_key from suggestions")}
    preferred = {r[0] for r in q(home, "select distinct state_key from preferences")}
    assert suggested == set(captions) and preferred == gated
    assert first["calls"] == len(captions) + len(gated)
    assert first["gated_out"] == {"suggest": len(captions) - len(gated), "prefer:cautious-1": len(captions) - len(gated)}
    by_gate = dict(q(home, "select task || '@' || coalesce(gate, '-'), count(*) from teacher_calls "
                           "where task <> 'expert' and task <> 'critic' group by 1"))
    assert by_gate == {"suggest@critical": len(gated), "suggest@all": len(captions) - len(gated),
                       "prefer:cautious-1@critical": len(gated)}
    assert q(home, "select count(*) from teacher_calls where task in ('expert', 'critic') and gate is not null")[0][0] == 0
    assert run(LabelConfig(home=home, for_methods=["ellm", "prll"]), log=QUIET)["calls"] == 0

    ellm = retrain.train(retrain.RetrainConfig(home=home, method="ellm", env_id=env, timesteps=128), progress=False,
                         log=QUIET)["card"]["guidance"]
    assert sum(ellm["gated"].values()) == 0 and ellm["hits"]["ellm"] > 0  # misses: states the rollout never saw
    prll = retrain.train(retrain.RetrainConfig(home=home, method="prll", env_id=env, timesteps=128), progress=False,
                         log=QUIET)["card"]["guidance"]
    assert prll["gated"]["prll_reg"] > 0 and prll["gated"]["preference"] > 0  # its gate, although labels exist

    data = {"methods": [{"method": "ellm", "teacher": "rules"}, {"method": "prll", "teacher": "rules"},
                        {"method": "il", "teacher": "rules"}]}
    with Store(Path(home) / "labels.duckdb", read_only=True) as store:
        from pipeline.report.queries import TEACHER_SQL, TEACHER_STATES_SQL

        data |= {"teacher_calls": queries.fetch_rows(store, TEACHER_SQL),
                 "prll_task_calls": queries.fetch_rows(store, TEACHER_STATES_SQL), "label_gates": {"rules": "critical"}}
    cost = {r["method"]: r for r in collect.teacher_cost(data)}
    n_expert = q(home, "select count(*) from teacher_calls where task = 'expert'")[0][0]
    assert cost["ellm"]["calls"] == len(captions) and cost["prll"]["calls"] == 2 * len(gated)
    assert cost["il"]["calls"] == n_expert and cost["prll"]["tasks"] == "suggest (critical), prefer (critical)"
    assert tables.prll_against_ellm(list(cost.values())) == [
        "", f"PRLL asks {len(captions) / (2 * len(gated)):.1f}x fewer calls than ELLM on PPO "
            f"({2 * len(gated)} against {len(captions)})."]
