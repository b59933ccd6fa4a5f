"""Protocol files: every field checked and named, the held-out test range and protocol seeds guarded."""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import pytest

from labels import vocab
from pipeline.infra.common import BadInput
from pipeline.protocols import load
from pipeline.stages import experiment
from pipeline.stages.protocol import ProtocolRunConfig, check_unchanged, experiment_config, seed_groups
from pipeline.stages.rollout import RolloutConfig, identity_config
from tests.cli_runner import llmppo

REPO = Path(__file__).resolve().parents[2]
COMMITTED = sorted((REPO / "protocols").glob("*.toml"))

VALID = """
name = "{name}"
methods = ["baseline", "il"]
seeds = [100, 101]
env = "highway-fast-v0"
sim = "fast"
policy_obs = "scene"

[budgets]
timesteps = 256
rollout_episodes = 2
dagger_rounds = 1
dagger_episodes = 1

[evaluation]
seeds = "test"
episodes = 2
curve_episodes = 1
curve_points = 1
planner_episodes = 0

[statistics]
metric = "env_return"
correction = "holm"
alpha = 0.05
compare = ["each-vs-baseline", "best-vs-teacher"]
"""


def write(tmp_path: Path, text: str, name: str = "tiny") -> Path:
    tmp_path.mkdir(parents=True, exist_ok=True)
    path = tmp_path / f"{name}.toml"
    path.write_text(text.replace("{name}", name))
    return path


def test_a_valid_protocol_loads_with_its_digest(tmp_path):
    p = load(write(tmp_path, VALID))
    assert (p.methods, p.seeds, p.eval_episodes, p.correction) == (("baseline", "il"), (100, 101), 2, "holm")
    assert p.identity() == {"name": "tiny", "file": p.file, "sha256": p.digest(), "seeds": [100, 101]}
    # the digest is of the content: a comment does not change it, a budget does
    assert load(write(tmp_path, "# note\n" + VALID)).digest() == p.digest()
    assert load(write(tmp_path, VALID.replace("timesteps = 256", "timesteps = 512"))).digest() != p.digest()


@pytest.mark.parametrize("path", COMMITTED, ids=lambda p: p.stem)
def test_committed_protocols_load(path):
    p = load(path)
    # what issue 39 asks of the headline protocol; issue 40's curve and attempts above the teacher ask 5 per cell
    assert len(p.seeds) >= (10 if p.name == "heldout-transfer" else 5) and p.eval_episodes >= 50


def test_fields_added_later_leave_a_protocols_digest_as_it_was():
    """heldout-transfer was declared before ``agreements`` and ``placed`` existed: its digest is the recorded one."""
    p = load(REPO / "protocols" / "heldout-transfer.toml")
    runs = json.loads((REPO / "results" / "heldout-transfer.json").read_text())["runs"]
    recorded = {json.loads(r["config"])["protocol"]["sha256"] for r in runs
                if r["stage"] == "experiment" and "protocol" in json.loads(r["config"])}
    assert recorded == {p.digest()}


def test_an_agreement_sweep_is_declared_and_checked(tmp_path):
    p = load(write(tmp_path, VALID.replace('policy_obs = "scene"', 'policy_obs = "scene"\nagreements = [0.8, 0.2]')))
    assert p.agreements == (0.8, 0.2) and p.digest() != load(write(tmp_path / "plain", VALID)).digest()
    from pipeline.stages.protocol import ProtocolRunConfig, derived_teachers, experiment_config

    assert derived_teachers(p) == ["noisy:rules@0.80", "noisy:rules@0.20"]
    cells = experiment.plan(experiment_config(p, ProtocolRunConfig(file=p.file, home=str(tmp_path / "h"))))
    swept = {c.name: c.retrain.teacher for c in cells if c.setting}
    assert swept == {"il-s100-agreement=0.8": "noisy:rules@0.80", "il-s101-agreement=0.8": "noisy:rules@0.80",
                     "il-s100-agreement=0.2": "noisy:rules@0.20", "il-s101-agreement=0.2": "noisy:rules@0.20"}


def test_per_seed_draws_give_each_training_seed_its_own_noisy_teacher(tmp_path):
    from pipeline.stages.protocol import ProtocolRunConfig, derived_teachers, draws, experiment_config

    one = load(write(tmp_path, VALID.replace('policy_obs = "scene"', 'policy_obs = "scene"\nagreements = [0.5]')))
    p = load(write(tmp_path / "per", VALID.replace('policy_obs = "scene"', 'policy_obs = "scene"\nagreements = [0.5]\n'
                                                                          'teacher_draws = "per-seed"')))
    assert one.digest() != p.digest()  # the draws are part of what was declared
    assert draws(p) == {0.5: {100: "noisy:rules@0.50+s100", 101: "noisy:rules@0.50+s101"}}
    assert derived_teachers(one) == ["noisy:rules@0.50"]
    cells = experiment.plan(experiment_config(p, ProtocolRunConfig(file=p.file, home=str(tmp_path / "h"))))
    assert {c.name: c.retrain.teacher for c in cells if c.setting} == {"il-s100-agreement=0.5": "noisy:rules@0.50+s100",
                                                                       "il-s101-agreement=0.5": "noisy:rules@0.50+s101"}


@pytest.mark.parametrize("line, field", [
    ('teacher_draws = "many"', "teacher_draws"),
    ('teacher_draws = "per-seed"', "teacher_draws"),  # draws of no sweep
    ("agreements = [1.5]", "agreements"),
    ("agreements = [1.0]", "agreements"),  # the teacher itself: every protocol's default cells
    ("agreements = [0.5, 0.5]", "agreements"),
    ('agreements = ["half"]', "agreements"),
    ('placed = ["http:gemma"]', "placed"),  # placed on a curve that is not declared
    ('agreements = [0.5]\nplaced = ["rules"]', "placed"),
])
def test_bad_sweep_fields_are_named(tmp_path, line, field):
    path = write(tmp_path, VALID.replace('policy_obs = "scene"', f'policy_obs = "scene"\n{line}'))
    with pytest.raises(BadInput, match=rf"^protocol field {re.escape(field)}:"):
        load(path)


def test_a_placed_teacher_without_labels_exits_2_and_writes_nothing(tmp_path):
    home = tmp_path / "home"
    path = write(tmp_path, VALID.replace('policy_obs = "scene"', 'policy_obs = "scene"\nagreements = [0.5]\n'
                                                                   'placed = ["http:gemma-3-270m"]'))
    result = llmppo(home, "experiment", "--protocol", str(path), "--results", str(tmp_path / "results"))
    assert result.exit_code == 2, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "'http:gemma-3-270m' has no expert labels" in result.stderr
    assert not home.exists() and not (tmp_path / "results").exists()


@pytest.mark.parametrize("edit, field", [
    (('"baseline", "il"', '"baseline", "telepathy"'), "methods"),
    (('["baseline", "il"]', '["il"]'), "methods"),
    (("[100, 101]", "[100, 100]"), "seeds"),
    (("[100, 101]", "[0, 1]"), "seeds"),  # a selection grid's seeds
    (("[100, 101]", "[100]"), "seeds"),
    (('seeds = "test"', 'seeds = "evaluation"'), "evaluation.seeds"),
    (("timesteps = 256\n", ""), "budgets.timesteps"),
    (("curve_points = 1\n", "curve_points = 1\ncolour = 1\n"), "evaluation.colour"),
    (('correction = "holm"', 'correction = "none"'), "statistics.correction"),
    (("alpha = 0.05", "alpha = 0.01"), "statistics.alpha"),
    (("compare = [\"each-vs-baseline\", \"best-vs-teacher\"]", "compare = [\"each-vs-baseline\"]"), "statistics.compare"),
    (("planner_episodes = 0", "planner_episodes = 5"), "evaluation.planner_episodes"),
    (('sim = "fast"', 'sim = "warp"'), "sim"),
    (("rollout_episodes = 2", 'rollout_episodes = "2"'), "budgets.rollout_episodes"),
    (('name = "{name}"', 'name = "other"'), "name"),
])
def test_bad_fields_are_named(tmp_path, edit, field):
    path = write(tmp_path, VALID.replace(*edit))
    with pytest.raises(BadInput, match=rf"^protocol field {re.escape(field)}:"):
        load(path)


def test_bad_files_exit_2_with_one_line_and_write_nothing(tmp_path):
    home = tmp_path / "home"
    path = write(tmp_path, VALID.replace('"il"', '"telepathy"'))
    result = llmppo(home, "experiment", "--protocol", str(path), "--results", str(tmp_path / "results"))
    assert result.exit_code == 2
    assert len(result.stderr.strip().splitlines()) == 1 and "protocol field methods" in result.stderr
    assert not home.exists() and not (tmp_path / "results").exists()
    # the grid belongs to the file: an option that would change it is refused
    result = llmppo(home, "experiment", "--protocol", str(write(tmp_path, VALID)), "--seeds", "0,1")
    assert result.exit_code == 2 and "drop --seeds" in result.stderr and not home.exists()
    result = llmppo(home, "experiment", "--protocol", str(tmp_path / "none.toml"))
    assert result.exit_code == 2 and "no protocol file" in result.stderr


def test_only_a_protocol_uses_the_test_range_and_the_protocol_seeds(tmp_path):
    base = experiment.ExperimentConfig(home=str(tmp_path), methods=["baseline"], seeds=[0])
    with pytest.raises(BadInput, match="held out for declared protocols"):
        experiment.ExperimentConfig(**{**base.__dict__, "eval_seeds": "test"}).validate()
    with pytest.raises(BadInput, match="protocol's training seeds"):
        experiment.ExperimentConfig(**{**base.__dict__, "seeds": [0, 105]}).validate()
    result = llmppo(tmp_path / "h", "experiment", "--eval-seeds", "test", "-m", "baseline")
    assert result.exit_code == 2 and "held out" in result.stderr and not (tmp_path / "h").exists()


def test_a_protocol_with_results_under_another_digest_is_refused(tmp_path):
    p = load(write(tmp_path, VALID))
    results = tmp_path / "results"
    results.mkdir()
    run = {"stage": "experiment", "config": json.dumps({"name": "tiny", "protocol": p.identity() | {"sha256": "0" * 64}})}
    (results / "tiny.json").write_text(json.dumps({"runs": [run]}))
    cfg = ProtocolRunConfig(file=p.file, home=str(tmp_path / "home"), results=str(results))
    with pytest.raises(BadInput, match="a changed protocol needs a new name"):
        check_unchanged(p, cfg)
    (results / "tiny.json").write_text(json.dumps({"runs": [run | {"config": json.dumps({"name": "tiny"})}]}))
    with pytest.raises(BadInput, match="run without a protocol"):
        check_unchanged(p, cfg)
    (results / "tiny.json").write_text(json.dumps({"runs": [run | {"config": json.dumps({"name": "tiny", "protocol": p.identity()})}]}))
    check_unchanged(p, cfg)  # the same protocol: resumes


def test_each_protocol_seed_rolls_out_on_its_own_seed_range():
    ranges = [vocab.data_range(s) for s in vocab.PROTOCOL_SEEDS]
    spans = sorted((r.base, r.base + r.size) for r in [*ranges, vocab.EVALUATION, vocab.ROLLOUT, vocab.VALIDATION,
                                                      vocab.CURVE, vocab.TEST])
    assert all(a_end <= b_start for (_, a_end), (b_start, _) in zip(spans, spans[1:]))
    assert RolloutConfig(data_seed=103).seeds.seed(0) == vocab.DATA_BASE + 3 * 10_000
    assert RolloutConfig().seeds == vocab.ROLLOUT
    # a rollout without a data seed keeps the identity (and so the run id) it always had
    assert "data_seed" not in identity_config(RolloutConfig())
    assert identity_config(RolloutConfig(data_seed=100))["data_seed"] == 100
    with pytest.raises(BadInput, match="not a protocol seed"):
        RolloutConfig(data_seed=7).validate()


@pytest.mark.parametrize("name, jobs, groups", [
    ("above-teacher-long", 2, [[100, 101], [102, 103], [104]]),  # one method cell a seed: two seeds keep 2 jobs busy
    ("above-teacher-long", 1, [[100], [101], [102], [103], [104]]),
    ("above-teacher-long", 3, [[100, 101, 102], [103, 104]]),
    ("quality-rs", 2, [[100], [101], [102], [103], [104]]),  # rs and four noisy teachers: five cells a seed
    ("above-teacher-dagger", 2, [[100], [101], [102], [103], [104]]),
])
def test_seeds_run_together_only_where_one_seed_leaves_jobs_idle(name, jobs, groups):
    p = load(REPO / "protocols" / f"{name}.toml")
    ecfg = experiment_config(p, ProtocolRunConfig(file=str(p.file), jobs=jobs))
    assert seed_groups(ecfg) == groups


def test_the_toml_and_the_fields_table_agree():
    raw = tomllib.loads(VALID.replace("{name}", "tiny"))
    from pipeline.protocols import FIELDS, OPTIONAL

    assert set(raw) | set(OPTIONAL) == set(FIELDS[""])
    for table in ("budgets", "evaluation", "statistics"):
        assert set(raw[table]) == set(FIELDS[table])


def _rows(home: Path, sql: str):
    from pipeline.records import Store

    with Store(home / "labels.duckdb", read_only=True) as store:
        return store.query(sql)[1]


@pytest.fixture(scope="module")
def protocol_run(tmp_path_factory):
    """A tiny protocol run to the end: 2 seeds x baseline and il, each seed with its own data."""
    from pipeline.stages import protocol

    root = tmp_path_factory.mktemp("protocol")
    path = write(root, VALID)
    cfg = protocol.ProtocolRunConfig(file=str(path), home=str(root / "home"), results=str(root / "results"), jobs=2)
    first = protocol.run(cfg, log=lambda m: None)
    return root, cfg, first


@pytest.mark.slow  # ~1 min: a whole protocol, tiny
def test_each_seed_trains_on_its_own_rollout_and_labels(protocol_run):
    root, cfg, first = protocol_run
    home = Path(cfg.home)
    cells = {c: json.loads(conf) for c, conf in _rows(home, "SELECT cell, config FROM experiment_cells")}
    assert sorted(cells) == ["baseline-s100", "baseline-s101", "il-s100", "il-s101"]
    digests = {c: cells[c]["labels_digest"] for c in ("il-s100", "il-s101")}
    assert None not in digests.values() and len(set(digests.values())) == 2
    # each seed rolled out its own baseline on its own seeds
    seeds = dict(_rows(home, "SELECT DISTINCT data_seed, min(seed) FROM (SELECT CAST(json_extract_string("
                             "config, '$.data_seed') AS INT) AS data_seed, "
                             "CAST(json_extract_string(config, '$.seed') AS INT) AS seed FROM runs "
                             "WHERE stage = 'rollout') GROUP BY data_seed"))
    assert seeds == {100: 100, 101: 101}


@pytest.mark.slow  # ~1 min: a whole protocol, tiny
def test_every_evaluation_is_on_the_test_range_with_the_reference_rows(protocol_run):
    root, cfg, first = protocol_run
    home = Path(cfg.home)
    low, high = _rows(home, "SELECT min(seed), max(seed) FROM evaluations")[0]
    assert vocab.TEST.base <= low <= high < vocab.TEST.base + vocab.TEST.size
    config = json.loads(_rows(home, "SELECT config FROM runs WHERE stage = 'experiment' ORDER BY finished_at DESC LIMIT 1")[0][0])
    refs = config["references"]
    assert config["protocol"]["name"] == "tiny" and config["own_data"] is True
    assert {"ref:always-slower", "ref:always-idle", "teacher:rules"} <= set(refs)
    per_seed = [v for v in refs.values() if isinstance(v, list)]
    assert len(per_seed) == 1 and len(set(per_seed[0])) == 2  # the teacher via each seed's own labels
    results = json.loads((root / "results" / "tiny.json").read_text())
    assert len(results["experiment_cells"]) == 4


@pytest.mark.slow  # ~1 min: a whole protocol, tiny
def test_a_second_run_trains_nothing(protocol_run):
    from pipeline.stages import protocol

    root, cfg, first = protocol_run
    again = protocol.run(cfg, log=lambda m: None)
    assert (again["ran"], again["trained"]) == (0, 0)


def test_a_partial_protocol_says_how_many_declared_seeds_are_done(tmp_path):
    from pipeline.report.summary import protocol_lines

    p = load(write(tmp_path, VALID))
    data = {"experiment": "tiny", "run": {"eval_seeds": "test", "protocol": p.identity()},
            "methods": [{"seeds": 2}, {"seeds": 1}]}
    assert "Partial: 1 of the 2 declared training seeds" in " ".join(protocol_lines(data))
    # no verdict while seeds are missing: reading verdicts as seeds arrive is optional stopping
    from pipeline.report.collect import pending_text

    assert pending_text(data) == "pending (1 of 2 declared seeds)"
    # a run row from before the identity listed its seeds: the file (with the recorded digest) says
    data["run"]["protocol"] = {k: v for k, v in p.identity().items() if k != "seeds"}
    assert "Partial: 1 of the 2" in " ".join(protocol_lines(data))
    data["methods"] = [{"seeds": 2}, {"seeds": 2}]
    assert "Partial" not in " ".join(protocol_lines(data))


@pytest.mark.slow  # ~1 min: a whole tiny quality protocol
def test_a_quality_protocol_with_per_seed_draws_runs_to_its_curve(tmp_path):
    """Noisy teachers of each seed's own draw: each seed's cells (dagger's rounds included) train on its draw, the
    run row measures each seed against its draw, the noisy teacher's reference row is over both seeds' draws, and
    a second run trains and derives nothing new."""
    from pipeline.report import quality
    from pipeline.report.collect import collect_for
    from pipeline.stages import protocol

    text = VALID.replace('methods = ["baseline", "il"]', 'methods = ["baseline", "bc", "dagger"]').replace(
        'policy_obs = "scene"', 'policy_obs = "scene"\nagreements = [0.5]\nteacher_draws = "per-seed"')
    path = write(tmp_path, text)
    cfg = protocol.ProtocolRunConfig(file=str(path), home=str(tmp_path / "home"), results=str(tmp_path / "results"), jobs=2)
    protocol.run(cfg, log=lambda m: None)
    home = Path(cfg.home)
    teachers = dict(_rows(home, "SELECT cell, teacher FROM experiment_cells WHERE setting = 'agreement'"))
    assert teachers == {"bc-s100-agreement=0.5": "noisy:rules@0.50+s100", "bc-s101-agreement=0.5": "noisy:rules@0.50+s101",
                        "dagger-s100-agreement=0.5": "noisy:rules@0.50+s100",
                        "dagger-s101-agreement=0.5": "noisy:rules@0.50+s101"}
    config = json.loads(_rows(home, "SELECT config FROM runs WHERE stage = 'experiment' ORDER BY finished_at DESC LIMIT 1")[0][0])
    q = config["teacher_quality"]["noisy:rules@0.50"]
    assert set(q["per_seed"]) == {"100", "101"} and q["draws"] == "per-seed" and 0.0 < q["measured"] < 1.0
    assert len(set(config["references"]["teacher:noisy:rules@0.50"])) == 2 and config["teacher_draws"] == "per-seed"
    data = collect_for(str(home), "tiny")
    assert [r["declared"] for r in quality.points(data)["bc"]] == [1.0, 0.5]
    assert any("a noisy teacher of its own draw" in line for line in quality.lines(data, {}))
    again = protocol.run(cfg, log=lambda m: None)
    assert (again["ran"], again["trained"]) == (0, 0)


def with_settings(text: str) -> str:
    return VALID.replace('policy_obs = "scene"', f'policy_obs = "scene"\n\n[settings]\n{text}\n')


def test_settings_are_every_cells_and_part_of_the_digest(tmp_path):
    from pipeline.stages.protocol import experiment_config

    plain = load(write(tmp_path, VALID))
    p = load(write(tmp_path, with_settings('beta = 0.5\nextractor = "attention"')))
    assert p.settings == (("beta", 0.5), ("extractor", "attention")) and p.digest() != plain.digest()
    cells = experiment.plan(experiment_config(p, ProtocolRunConfig(file=p.file, home=str(tmp_path / "h"))))
    assert {(c.method, c.retrain.beta, c.retrain.ppo.extractor) for c in cells} == {("baseline", 0.5, "attention"),
                                                                                  ("il", 0.5, "attention")}
    # a setting is part of the identity of the cells whose method uses it only; the extractor of every PPO cell
    ids = {c.method: c.retrain.training_config() for c in cells}
    assert "beta" not in ids["baseline"] and ids["il"]["beta"] == 0.5
    assert ids["baseline"]["ppo"]["extractor"] == ids["il"]["ppo"]["extractor"] == "attention"


@pytest.mark.parametrize("line, field", [
    ("colour = 1", "settings.colour"),
    ('beta = "high"', "settings.beta"),
    ("extractor = 1", "settings.extractor"),
    ('extractor = "cnn"', "settings.extractor"),
    ("kick_final = true", "settings.kick_final"),
])
def test_bad_settings_are_named(tmp_path, line, field):
    with pytest.raises(BadInput, match=rf"^protocol field {re.escape(field)}:"):
        load(write(tmp_path, with_settings(line)))


def test_a_setting_out_of_range_exits_2_and_writes_nothing(tmp_path):
    home = tmp_path / "home"
    path = write(tmp_path, with_settings("beta_final = 2.0"))
    result = llmppo(home, "experiment", "--protocol", str(path), "--results", str(tmp_path / "results"))
    assert result.exit_code == 2, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "beta_final must be in [0, 1]" in result.stderr
    assert not home.exists() and not (tmp_path / "results").exists()


def test_dagger_with_the_attention_extractor_is_refused(tmp_path):
    """dagger's rounds clone with the MLP: their aggregate cloned by another policy would not be DAgger."""
    from pipeline.stages.protocol import experiment_config

    text = with_settings('extractor = "attention"').replace('["baseline", "il"]', '["baseline", "dagger+ppo"]')
    p = load(write(tmp_path, text))
    with pytest.raises(BadInput, match="dagger\\+ppo's labelling rounds clone with the MLP"):
        experiment_config(p, ProtocolRunConfig(file=p.file, home=str(tmp_path / "h"))).validate()
