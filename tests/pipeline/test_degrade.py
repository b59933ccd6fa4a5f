"""Teachers of declared quality (noisy, biased) made from the stored rules labels, on a real tiny home."""

from __future__ import annotations

import hashlib
import json
import shutil

import pytest
from cli_runner import llmppo

from labels.teachers import degraded
from labels.vocab import ACTION_NAMES, N_ACTIONS, SLOWER
from pipeline.records import Store
from pipeline.stages import degrade, retrain

FAST = "highway-fast-v0"
QUIET = lambda m: None  # noqa: E731
LABEL_TABLES = ("states", "expert_actions", "critic_scores", "suggestions", "action_similarity", "preferences",
                "teacher_calls", "runs")


def q(home, sql: str, params=None):
    with Store(home / "labels.duckdb", read_only=True) as store:
        return store.con.execute(sql, params or []).fetchall()


def digest(home) -> str:
    """Every row of the label tables and runs, sorted."""
    text = json.dumps({t: sorted(map(repr, q(home, f"SELECT * FROM {t}"))) for t in LABEL_TABLES})
    return hashlib.sha256(text.encode()).hexdigest()


def labels_of(home, teacher: str) -> dict:
    """A teacher's rows of every label table, without created_at."""
    return {t: q(home, f"SELECT * EXCLUDE (created_at, teacher) FROM {t} WHERE teacher = ? ORDER BY ALL", [teacher])
            for t in degrade.TABLES}


def expert(home, teacher: str) -> dict[str, int]:
    return dict(q(home, "SELECT state_key, action FROM expert_actions WHERE teacher = ?", [teacher]))


def critic(home, teacher: str) -> dict[str, list[float]]:
    return dict(q(home, "SELECT state_key, list(score ORDER BY action) FROM critic_scores WHERE teacher = ? "
                        "GROUP BY 1", [teacher]))


def test_noisy_half_agrees_within_bounds_repeats_byte_identically_and_is_a_teacher(labelled_copy, tiny_home, tmp_path):
    home = labelled_copy
    out = degrade.run(str(home), "noisy", "rules", 0.5, log=QUIET)
    assert out["teacher"] == "noisy:rules@0.50" and out["teacher_calls"] == 0
    rules, noisy = expert(home, "rules"), expert(home, "noisy:rules@0.50")
    assert set(noisy) == set(rules) and len(rules) >= 20
    measured = sum(noisy[k] == rules[k] for k in rules) / len(rules)
    assert 0.3 <= measured <= 0.7 and measured == out["agreement"]
    # the critic follows the new choice: it holds the rules' top score, and the row keeps the rules' values
    rules_critic, noisy_critic = critic(home, "rules"), critic(home, "noisy:rules@0.50")
    assert set(noisy_critic) == set(rules_critic)
    for key, row in noisy_critic.items():
        assert row.index(max(row)) == noisy[key] and sorted(row) == sorted(rules_critic[key])
        assert row == degraded.critic_row(rules_critic[key], rules[key], noisy[key])
    # the rows say what they are: the source's prompt version, no teacher call, a runs row with the recipe
    assert q(home, "SELECT DISTINCT prompt_version FROM expert_actions WHERE teacher = 'noisy:rules@0.50'") == [("rules-2",)]
    assert q(home, "SELECT count(*) FROM teacher_calls WHERE teacher LIKE 'noisy:%'") == [(0,)]
    (config, calls), = q(home, "SELECT config, teacher_calls FROM runs WHERE config->>'teacher_name' = 'noisy:rules@0.50'")
    config = json.loads(config)
    assert calls == 0 and config["source"] == "rules" and config["agreement"] == 0.5 and config["seed"] == 0
    assert config["command"] == "llmppo label --teacher noisy --from rules --agreement 0.50"
    # idempotent: a second run writes nothing at all
    before = digest(home)
    assert degrade.run(str(home), "noisy", "rules", 0.5, log=QUIET)["written"] == {"expert_actions": 0, "critic_scores": 0}
    assert digest(home) == before
    # an identical run on another copy of the home gives byte-identical labels; another seed other ones
    other = tmp_path / "other"
    shutil.copytree(tiny_home, other)
    degrade.run(str(other), "noisy", "rules", 0.5, log=QUIET)
    assert labels_of(other, "noisy:rules@0.50") == labels_of(home, "noisy:rules@0.50")
    assert degrade.run(str(other), "noisy", "rules", 0.5, seed=7, log=QUIET)["teacher"] == "noisy:rules@0.50+s7"
    assert expert(other, "noisy:rules@0.50+s7") != noisy
    # retraining reads it like any stored teacher
    table, versions = retrain.load_labels(retrain.RetrainConfig(home=str(home), method="il", env_id=FAST,
                                                                teacher="noisy:rules@0.50"), retrain.Artifacts(str(home)))
    assert table.expert == noisy and versions == {"expert": "rules-2"}


def test_agreement_one_is_the_source_and_zero_disagrees_on_every_key(labelled_copy):
    home = labelled_copy
    degrade.run(str(home), "noisy", "rules", 1.0, log=QUIET)
    degrade.run(str(home), "noisy", "rules", 0.0, log=QUIET)
    assert labels_of(home, "noisy:rules@1.00") == labels_of(home, "rules")
    rules, never = expert(home, "rules"), expert(home, "noisy:rules@0.00")
    assert set(never) == set(rules) and all(never[k] != rules[k] for k in rules)
    assert len(set(never.values())) > 1  # the other action is drawn, not one fixed one


def test_biased_drops_to_the_named_action(labelled_copy):
    home = labelled_copy
    out = degrade.run(str(home), "biased", "rules", 0.5, bias="slower", log=QUIET)
    assert out["teacher"] == "biased:rules:SLOWER@0.50"
    rules, biased = expert(home, "rules"), expert(home, out["teacher"])
    assert set(biased) == set(rules)
    changed = {k for k in rules if biased[k] != rules[k]}
    assert changed and all(biased[k] == SLOWER for k in changed)
    kept = {k for k in rules if degraded.kept(k, 0.5)}
    assert {k for k in rules if k not in kept and rules[k] != SLOWER} == changed  # a rules SLOWER stays SLOWER
    assert out["agreement"] == pytest.approx(1 - len(changed) / len(rules)) and out["agreement"] >= len(kept) / len(rules)
    assert all(row.index(max(row)) == biased[k] for k, row in critic(home, out["teacher"]).items())


def test_suggestions_and_preferences_follow_the_new_choice(labelled_copy):
    """PRLL's rows of a source, made here without the encoder: a rules-paraphrase per key and a similarity
    row whose top is the rules' action; preferences from the rules teacher itself."""
    from labels.teachers.rules import PARAPHRASES
    from pipeline.stages.label import LabelConfig
    from pipeline.stages.label import run as label

    home = labelled_copy
    label(LabelConfig(home=str(home), tasks=["prefer"], preferences=["cautious"]), log=QUIET)
    rules = expert(home, "rules")
    with Store(home / "labels.duckdb") as store, store.transaction():
        for key, a in rules.items():
            for rank, text in enumerate(PARAPHRASES[a][:2]):
                store.con.execute("INSERT INTO suggestions VALUES (?, 'rules', 'rules-2-k2', ?, ?, now())", [key, rank, text])
            for b in range(N_ACTIONS):
                store.con.execute("INSERT INTO action_similarity VALUES (?, 'rules', 'rules-2-k2', ?, ?, 'enc', now())",
                                  [key, b, 0.9 if b == a else 0.1 * b])
    out = degrade.run(str(home), "noisy", "rules", 0.4, log=QUIET)
    noisy = expert(home, out["teacher"])
    texts = dict(q(home, "SELECT state_key, list(text ORDER BY rank) FROM suggestions WHERE teacher = ? GROUP BY 1",
                   [out["teacher"]]))
    sims = dict(q(home, "SELECT state_key, list(similarity ORDER BY action) FROM action_similarity WHERE teacher = ? "
                        "GROUP BY 1", [out["teacher"]]))
    assert set(texts) == set(sims) and len(texts) + out["no_donor"] == len(rules)
    for key, row in sims.items():  # the donor's texts and similarity: both say the new choice
        assert row.index(max(row)) == noisy[key] and texts[key] == PARAPHRASES[noisy[key]][:2]
    source = dict(q(home, "SELECT state_key, list(verdict ORDER BY action) FROM preferences WHERE teacher = 'rules' "
                          "GROUP BY 1"))
    derived = dict(q(home, "SELECT state_key, list(verdict ORDER BY action) FROM preferences WHERE teacher = ? "
                           "GROUP BY 1", [out["teacher"]]))
    assert set(derived) == set(source) and source
    assert all(derived[k] == degraded.verdict_row(source[k], rules[k], noisy[k]) for k in source)
    # PRLL retrains on it under the gate the rules' prefer run was asked in
    table, _ = retrain.load_labels(retrain.RetrainConfig(home=str(home), method="prll", env_id=FAST,
                                                         teacher=out["teacher"]), retrain.Artifacts(str(home)))
    assert table.gate == "critical" and table.preferences


BAD = [
    pytest.param(("--teacher", "noisy", "--from", "rules", "--agreement", "1.5"), "--agreement must be a number in [0, 1]",
                 id="agreement-above-1"),
    pytest.param(("--teacher", "noisy", "--from", "rules", "--agreement", "-0.1"), "in [0, 1]", id="agreement-negative"),
    pytest.param(("--teacher", "noisy", "--from", "rules", "--agreement", "nan"), "in [0, 1]", id="agreement-nan"),
    pytest.param(("--teacher", "noisy", "--from", "rules"), "needs --agreement", id="no-agreement"),
    pytest.param(("--teacher", "noisy", "--agreement", "0.5"), "needs --from", id="no-source"),
    pytest.param(("--teacher", "noisy", "--from", "http:gemma", "--agreement", "0.5"),
                 "teacher 'http:gemma' has no expert or critic labels", id="absent-source"),
    pytest.param(("--teacher", "biased", "--from", "rules", "--bias", "BRAKE", "--agreement", "0.5"),
                 "unknown --bias action 'BRAKE'", id="unknown-bias"),
    pytest.param(("--teacher", "biased", "--from", "rules", "--agreement", "0.5"), "needs --bias", id="biased-no-bias"),
    pytest.param(("--teacher", "noisy", "--from", "rules", "--bias", "SLOWER", "--agreement", "0.5"),
                 "--bias goes with --teacher biased", id="noisy-with-bias"),
    pytest.param(("--agreement", "0.5"), "go with --teacher noisy or biased", id="rules-with-agreement"),
]


@pytest.mark.parametrize("args,message", BAD)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(labelled_copy, args, message):
    before = digest(labelled_copy)
    r = llmppo(labelled_copy, "label", *args)
    assert r.exit_code == 2 and message in r.stderr, (r.exit_code, r.stderr)
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert digest(labelled_copy) == before


def test_the_cli_writes_the_named_teacher(labelled_copy):
    r = llmppo(labelled_copy, "label", "--teacher", "biased", "--from", "rules", "--bias", "SLOWER", "--agreement", "0.5")
    assert r.exit_code == 0, r.stderr
    assert "teacher biased:rules:SLOWER@0.50" in r.stderr and "0 teacher calls" in r.stderr
    assert q(labelled_copy, "SELECT count(*) FROM expert_actions WHERE teacher = 'biased:rules:SLOWER@0.50'")[0][0] > 0


def test_names_and_draws():
    assert degraded.teacher_name("noisy", "http:gemma", 0.333) == "noisy:http:gemma@0.333"
    assert degraded.teacher_name("biased", "rules", 0.2, SLOWER, seed=3) == "biased:rules:SLOWER@0.20+s3"
    assert degraded.bias_action("idle") == ACTION_NAMES.index("IDLE")
    keys = [f"k{i}" for i in range(2000)]
    assert all(degraded.kept(k, 1.0) for k in keys) and not any(degraded.kept(k, 0.0) for k in keys)
    assert 0.45 < sum(degraded.kept(k, 0.5) for k in keys) / len(keys) < 0.55
    assert all(degraded.choose("noisy", k, 2, 0.0) != 2 for k in keys)
    assert degraded.critic_row([0.1, 0.9, 0.9, -1.0, 0.0], 2, 4) == [0.1, 0.9, 0.0, -1.0, 0.9]  # the source's top
    assert degraded.critic_row([0.1, 0.9, 0.5, -1.0, 0.0], 2, 4) == [0.1, 0.0, 0.5, -1.0, 0.9]  # else the first top


@pytest.mark.parametrize("name", ["noisy:rules@0.50", "biased:rules:SLOWER@0.20+s3", "noisy:http:gemma@0.333"])
def test_a_derived_teachers_name_parses_back(name):
    kind, source, agreement, bias, seed = degraded.parse_name(name)
    assert degraded.teacher_name(kind, source, agreement, bias, seed) == name


@pytest.mark.parametrize("name", ["rules", "http:gemma", "shuffled:rules", "noisy:rules@0.5", "noisy:rules@1.50",
                                  "biased:rules:FOO@0.50", "noisy:@0.50", "noisy:rules"])
def test_other_names_are_no_derived_teachers(name):
    assert degraded.parse_name(name) is None  # a second spelling of one teacher would split its labels


def test_derive_named_brings_a_teacher_up_to_date_with_its_sources_new_keys(labelled_copy):
    home = labelled_copy
    first = degrade.derive_named(str(home), "noisy:rules@0.50", log=QUIET)
    assert first["teacher"] == "noisy:rules@0.50" and first["written"]["expert_actions"] > 0
    assert degrade.derive_named(str(home), "noisy:rules@0.50", log=QUIET)["written"]["expert_actions"] == 0
    with pytest.raises(degrade.BadInput, match="no derived teacher"):
        degrade.derive_named(str(home), "rules", log=QUIET)


def test_a_model_clones_the_noisy_teacher(labelled_copy):
    """One tiny training on the derived teacher (bc: no env step), its card naming the teacher and digest."""
    home = labelled_copy
    degrade.run(str(home), "noisy", "rules", 0.5, log=QUIET)
    cfg = retrain.RetrainConfig(home=str(home), method="bc", env_id=FAST, teacher="noisy:rules@0.50", policy_obs="scene")
    out = retrain.train(cfg, log=QUIET)
    table, _ = retrain.load_labels(cfg, retrain.Artifacts(str(home)))
    assert out["card"]["teacher"] == "noisy:rules@0.50" and out["card"]["labels_digest"] == table.digest
    rules = retrain.load_labels(retrain.RetrainConfig(home=str(home), method="bc", env_id=FAST, policy_obs="scene"),
                                retrain.Artifacts(str(home)))[0]
    assert table.digest != rules.digest


def test_a_new_donor_leaves_every_other_keys_donor_as_it_was():
    """Rendezvous hashing: bringing a teacher up to date (more donors) keeps its old keys' suggestions."""
    donors = [f"d{i}" for i in range(20)]
    keys = [f"k{i}" for i in range(200)]
    before = {k: degraded.pick_donor(k, donors, 0.5) for k in keys}
    after = {k: degraded.pick_donor(k, donors + ["d20"], 0.5) for k in keys}
    moved = [k for k in keys if before[k] != after[k]]
    assert all(after[k] == "d20" for k in moved) and len(moved) < 30  # ~1/21 of the keys take the new donor
    assert len(set(before.values())) > 10 and degraded.pick_donor("k0", [], 0.5) is None
