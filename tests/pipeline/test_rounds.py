"""Labelling rounds on a real tiny home: only new keys are asked, a killed round resumes, a re-run costs 0 calls."""

from __future__ import annotations

import json

import pytest

from pipeline.infra.common import Artifacts, BadInput
from pipeline.records import Store
from pipeline.report import tables as report
from pipeline.report.queries import ROUNDS_SQL
from pipeline.stages import rounds
from pipeline.stages.retrain import RetrainConfig, describe, train

TINY = dict(env_id="highway-fast-v0", timesteps=256, episodes=2, policy_obs="kinematics")  # the series' names


def q(home, sql):
    with Store(home / "labels.duckdb", read_only=True) as store:
        return store.query(sql)[1]


def test_rounds_label_only_new_keys_resume_and_cost_nothing_again(labelled_copy, monkeypatch):
    home = labelled_copy
    art = Artifacts(home)
    calls_before = q(home, "SELECT count(*) FROM teacher_calls")[0][0]
    base_keys = rounds.keys_before(rounds.trajectory_runs(art), "il-coarse-s0", 1)

    # a round killed after training and rolling out, while labelling: nothing recorded
    real_label = rounds._label

    def killed(cfg, log):
        raise KeyboardInterrupt

    monkeypatch.setattr(rounds, "_label", killed)
    with pytest.raises(KeyboardInterrupt):
        rounds.run(rounds.RoundsConfig(home=str(home), rounds=2, **TINY), log=lambda m: None)
    assert q(home, "SELECT count(*) FROM rounds")[0][0] == 0
    card_path = art.model_card("rounds/il-coarse-s0/r1")
    trained_at = json.loads(card_path.read_text())["started_at"]

    monkeypatch.setattr(rounds, "_label", real_label)
    logs = []
    rows = rounds.run(rounds.RoundsConfig(home=str(home), rounds=2, **TINY), log=logs.append)
    assert [r["round"] for r in rows] == [1, 2]
    assert json.loads(card_path.read_text())["started_at"] == trained_at  # the resumed round reused its model
    r1, r2 = rows
    # round 1 trains on round 0's labels only; round 2 on rounds 0 and 1
    assert r1["labelled_keys"] == len(base_keys)
    assert r2["labelled_keys"] == len(base_keys) + r1["new_keys"]
    assert r1["new_keys"] > 0 and r1["teacher_calls"] == r1["new_keys"]  # il asks one task per new key
    assert r2["teacher_calls"] == r2["new_keys"]
    # the learner's own states are what round 1 labels: round 2's training misses fewer of them
    assert rounds.hit_rate(r2) > rounds.hit_rate(r1)
    # every key was asked once over all rounds
    assert q(home, "SELECT count(*) FROM (SELECT state_key FROM teacher_calls WHERE task = 'expert' "
                   "GROUP BY state_key HAVING count(*) > 1)")[0][0] == 0
    calls = q(home, "SELECT count(*) FROM teacher_calls")[0][0]
    assert calls == calls_before + r1["teacher_calls"] + r2["teacher_calls"]
    stored = q(home, "SELECT round, new_keys, teacher_calls, train_hits, train_misses FROM rounds ORDER BY round")
    assert stored == [(r["round"], r["new_keys"], r["teacher_calls"], r["train_hits"], r["train_misses"]) for r in rows]

    # each round rolled out episodes r * 1000 + i of the rollout seeds: no two rounds share a seed
    import pyarrow.parquet as pq

    from labels.vocab import ROLLOUT, ROUND_EPISODES

    for run in rounds.trajectory_runs(art):
        if run["meta"].get("kind") == "rollout":
            t = pq.read_table(art.trajectories / f"run={run['run_id']}").to_pydict()
            first = run["meta"]["round"] * ROUND_EPISODES
            assert set(zip(t["episode"], t["seed"])) == {(first + i, ROLLOUT.seed(first + i)) for i in range(2)}
    # a second run: every round is recorded, so no training and no teacher call
    r2_card = art.model_card("rounds/il-coarse-s0/r2").read_text()
    again = rounds.run(rounds.RoundsConfig(home=str(home), rounds=2, **TINY), log=logs.append)
    # the recorded rows come back as they were computed, field for field (the store adds only created_at)
    assert len(again) == len(rows) and [{k: a[k] for k in r} for a, r in zip(again, rows)] == rows
    assert q(home, "SELECT count(*) FROM teacher_calls")[0][0] == calls
    assert art.model_card("rounds/il-coarse-s0/r2").read_text() == r2_card
    assert any("round 1 is recorded; skipped" in m for m in logs)
    # the report's rounds table reads the same rows
    with Store(home / "labels.duckdb", read_only=True) as store:
        names, table_rows = store.query(ROUNDS_SQL)
    md = "\n".join(report.rounds_table([dict(zip(names, r)) for r in table_rows]))
    assert (f"| il-coarse-s0 | 1 | coarse | none | {r1['labelled_keys']} | {100 * rounds.hit_rate(r1):.1f} | 0.0 | "
            f"{r1['train_keys_seen']} | {r1['rollout_keys']} | {r1['new_keys']} | {r1['teacher_calls']} |") in md


def test_on_miss_nearest_fills_every_miss_and_counts_it_apart(labelled_copy):
    cfg = RetrainConfig(home=str(labelled_copy), method="il", env_id="highway-fast-v0", timesteps=256,
                        on_miss="nearest", name="il-nearest")
    card = train(cfg, log=lambda m: None, progress=False)["card"]
    g = card["guidance"]
    assert g["misses"].get("imitation", 0) == 0 and g["nearest"]["imitation"] > 0
    assert g["hits"]["imitation"] + g["nearest"]["imitation"] == 256
    assert card["training"]["on_miss"] == "nearest"  # part of the model's identity; "none" is left out
    plain = RetrainConfig(home=str(labelled_copy), method="il", env_id="highway-fast-v0", timesteps=256)
    assert "on_miss" not in plain.training_config()
    assert "nearest" in describe({"card": card, "skipped": False})


def test_rounds_refuse_bad_input(labelled_copy):
    with pytest.raises(BadInput, match="uses no labels"):
        rounds.RoundsConfig(home=str(labelled_copy), method="baseline").validate()
    with pytest.raises(BadInput, match="rounds 0"):
        rounds.RoundsConfig(home=str(labelled_copy), rounds=10).validate()
    with pytest.raises(BadInput, match="at most 1000"):
        rounds.RoundsConfig(home=str(labelled_copy), episodes=1001).validate()
    with pytest.raises(BadInput, match="teacher"):
        rounds.RoundsConfig(home=str(labelled_copy), teacher="oracle").validate()
    with pytest.raises(BadInput, match="miss policy"):
        rounds.RoundsConfig(home=str(labelled_copy), on_miss="guess").validate()


def test_keys_before_takes_round_0_and_this_configs_earlier_rounds_only():
    runs = [{"meta": {}, "keys": {"a"}},  # the rollout stage's run: round 0
            {"meta": {"round": 1, "series": "s", "config_id": "X"}, "keys": {"b"}},
            {"meta": {"round": 1, "series": "s", "config_id": "Y"}, "keys": {"c"}},  # the series with other settings
            {"meta": {"round": 2, "series": "s", "config_id": "X"}, "keys": {"d"}},  # this round and later
            {"meta": {"round": 1, "series": "t", "config_id": "X"}, "keys": {"e"}}]  # another series
    assert rounds.keys_before(runs, "s", 2, "X") == {"a", "b"}
    assert rounds.keys_before(runs, "s", 1, "X") == {"a"}


def test_rounds_on_sac_label_the_continuous_learners_own_states(labelled_copy):
    """rounds --algo sac (issue 16): SAC's retraining, its misses (the regulariser's too) and its rollout."""
    import pyarrow.parquet as pq

    from pipeline.stages import label

    home = labelled_copy
    label.run(label.LabelConfig(home=str(home), tasks=["suggest", "prefer"]), log=lambda m: None)
    art = Artifacts(home)
    cfg = rounds.RoundsConfig(home=str(home), rounds=1, method="prll", algo="sac", **TINY)
    assert cfg.series == "prll-sac-coarse-s0" and cfg.identity()["algo"] == "sac"
    assert "algo" not in rounds.RoundsConfig(home=str(home), **TINY).identity()  # PPO's recorded rounds stay valid
    (row,) = rounds.run(cfg, log=lambda m: None)
    card = json.loads(art.model_card("rounds/prll-sac-coarse-s0/r1").read_text())
    assert card["training"]["algo"] == "sac"
    g = card["guidance"]  # outside the critical gate PRLL has no label by design: "gated", not a miss
    assert g["gated"]["prll_reg"] > 0 and g["gated"]["preference"] > 0
    # the round's row is the card's lookups; the preference wrapper looks up once per env step
    assert (row["train_hits"], row["train_misses"]) == (sum(g["hits"].values()), sum(g["misses"].values()))
    assert g["hits"]["preference"] + g["misses"]["preference"] + g["gated"]["preference"] == \
        card["training"]["timesteps"]
    assert row["new_keys"] > 0 and row["train_misses"] > 0
    runs = {r["run_id"]: r for r in rounds.trajectory_runs(art) if r["meta"].get("series") == cfg.series}
    kinds = {r["meta"]["kind"]: r for r in runs.values()}
    assert set(kinds) == {"rollout", "training-misses"}
    actions = pq.read_table(art.trajectories / f"run={kinds['rollout']['run_id']}").column("action").to_pylist()
    assert actions and set(actions) <= set(range(5))  # the meta-actions SAC's continuous actions read as
    # every key SAC's training missed is labelled now, for every task prll uses
    missed = kinds["training-misses"]["keys"]
    assert missed and q(home, "SELECT count(DISTINCT state_key) FROM suggestions WHERE list_contains(?, state_key)"
                        .replace("?", str(sorted(missed))))[0][0] == len(missed)


def test_rounds_keep_the_gate_of_the_labels_they_extend(labelled_copy):
    """After `label --gate all`, a round asks its new keys under `all` too, not under the default gate."""
    from labels.caption.scene import parse_caption
    from labels.teachers.gates import passes
    from pipeline.stages import label

    home = labelled_copy
    label.run(label.LabelConfig(home=str(home), tasks=["expert", "critic", "prefer"], gate="all"), log=lambda m: None)
    before = {k for (k,) in q(home, "SELECT DISTINCT state_key FROM preferences")}
    rounds.run(rounds.RoundsConfig(home=str(home), method="prll-rs", rounds=1, **TINY), log=lambda m: None)
    new = dict(q(home, "SELECT s.state_key, s.caption FROM states s WHERE s.state_key NOT IN "
                       f"(SELECT unnest([{', '.join(repr(k) for k in before)}]))"))
    preferred = {k for (k,) in q(home, "SELECT DISTINCT state_key FROM preferences")}
    outside = [k for k, caption in new.items() if not passes("critical", parse_caption(caption))]
    assert outside, "the round found no state outside the critical gate: the test would prove nothing"
    assert set(new) <= preferred  # every new key, the non-critical ones included, has its verdicts


def test_a_rollout_longer_than_a_round_would_share_round_1s_seeds(labelled_copy):
    from pipeline.stages.rollout import RolloutConfig

    with pytest.raises(BadInput, match="would share its seeds"):
        RolloutConfig(home=str(labelled_copy), episodes=1001).validate()
    RolloutConfig(home=str(labelled_copy), episodes=1000).validate()


def test_rounds_on_a_noisy_teacher_ask_its_source_and_derive_it_again(labelled_copy):
    """DAgger with a teacher of declared quality: the new keys are asked of the rules (the source), and the noisy
    teacher then covers them too, with its deterministic choice; a second run asks and writes nothing."""
    from labels.teachers import degraded

    home = labelled_copy
    cfg = rounds.RoundsConfig(home=str(home), rounds=1, method="bc", teacher="noisy:rules@0.50", **TINY)
    rows = rounds.run(cfg, log=lambda m: None)
    assert rows[0]["new_keys"] > 0 and rows[0]["teacher_calls"] == rows[0]["new_keys"]  # the rules' calls
    rules = dict(q(home, "SELECT state_key, action FROM expert_actions WHERE teacher = 'rules'"))
    noisy = dict(q(home, "SELECT state_key, action FROM expert_actions WHERE teacher = 'noisy:rules@0.50'"))
    assert set(noisy) == set(rules)  # the round's new keys included
    assert all(noisy[k] == degraded.choose("noisy", k, rules[k], 0.5) for k in rules)
    assert 0.2 < sum(noisy[k] == rules[k] for k in rules) / len(rules) < 0.8
    assert q(home, "SELECT count(*) FROM teacher_calls WHERE teacher LIKE 'noisy:%'") == [(0,)]
    calls = q(home, "SELECT count(*) FROM teacher_calls")[0][0]
    again = rounds.run(cfg, log=lambda m: None)[0]
    assert {k: v for k, v in again.items() if k != "created_at"} == rows[0]
    assert q(home, "SELECT count(*) FROM teacher_calls")[0][0] == calls
    with pytest.raises(BadInput, match="unknown teacher"):
        rounds.RoundsConfig(home=str(home), teacher="noisy:shuffled:rules@0.50", **TINY).validate()
