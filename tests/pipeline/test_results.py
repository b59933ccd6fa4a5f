"""Results files: an experiment moves to a fresh home, reports the same and is not re-run."""

import json
from pathlib import Path

from pipeline.infra import results_io as results
from pipeline.report import collect as report
from pipeline.stages import experiment


def test_export_import_roundtrip_and_resume(labelled_copy, tmp_path):
    home = str(labelled_copy)
    cfg = experiment.ExperimentConfig(home=home, name="r", methods=["baseline"], seeds=[0], env_id="highway-fast-v0",
                                      timesteps=64, eval_episodes=2, curve_every=64, curve_episodes=1, jobs=1)
    experiment.run(cfg, log=lambda m: None)
    path = tmp_path / "r.json"
    counts = results.export(results.ResultsConfig(home=home, experiment="r", path=str(path)), log=lambda m: None)
    assert counts["experiment_cells"] == 1 and counts["evaluations"] == 2 + 4 * 2  # the cell and 4 references
    assert json.loads(path.read_text())["format"] == "llmppo-results-1"

    fresh = tmp_path / "fresh"
    added = results.import_(results.ResultsConfig(home=str(fresh), path=str(path)), log=lambda m: None)
    assert added["experiment_cells"] == 1
    again = results.import_(results.ResultsConfig(home=str(fresh), path=str(path)), log=lambda m: None)
    assert set(again.values()) == {0}  # nothing twice

    a = report.collect_for(home, "r")
    b = report.collect_for(str(fresh), "r")
    assert a["methods"] == b["methods"] and a["references"] == b["references"]

    # an imported cell is finished where the labels are the same: the experiment runs nothing
    import shutil

    shutil.rmtree(labelled_copy / "models" / "exp")
    assert experiment.run(cfg, log=lambda m: None)["ran"] == 0


def test_an_llm_teachers_labels_travel_with_the_results_and_report_the_same(labelled_copy, teacher_server, tmp_path):
    """A fresh clone cannot ask the server again: the http teacher's labels and calls come with the file."""
    from labels.teachers.http import HttpTeacherConfig
    from pipeline.records import Store
    from pipeline.report.llm import LLM_HEADING, llm_lines
    from pipeline.stages import label

    home = str(labelled_copy)
    http = HttpTeacherConfig(base_url=teacher_server.base_url, model="test", concurrency=4)
    label.run(label.LabelConfig(home=home, teacher="http", tasks=["expert"], http=http), log=lambda m: None)
    cfg = experiment.ExperimentConfig(home=home, name="llm", methods=["bc"], seeds=[0], env_id="highway-fast-v0",
                                      timesteps=64, eval_episodes=2, curve_every=64, curve_episodes=1, jobs=1,
                                      teacher="http:test")
    experiment.run(cfg, log=lambda m: None)
    path = tmp_path / "llm.json"
    results.export(results.ResultsConfig(home=home, experiment="llm", path=str(path)), log=lambda m: None)
    moved = json.loads(path.read_text())["teacher_labels"]
    with Store(labelled_copy / "labels.duckdb", read_only=True) as s:
        n_states = s.query("select count(*) from states")[1][0][0]
    assert len(moved["expert_actions"]) == len(moved["teacher_calls"]) == len(moved["states"]) == n_states
    assert {r["teacher"] for r in moved["expert_actions"]} == {"http:test"}  # never the rules' (remade by label)

    fresh = tmp_path / "fresh"
    added = results.import_(results.ResultsConfig(home=str(fresh), path=str(path)), log=lambda m: None)
    assert added["expert_actions"] == added["states"] == n_states
    a, b = report.collect_for(home, "llm"), report.collect_for(str(fresh), "llm")
    assert a["llm"][0]["throughput"] == b["llm"][0]["throughput"]
    line = "llmppo label --teacher http --model test --prompts chat --tasks expert"
    assert line in a["pipeline"] and a["pipeline"] == b["pipeline"]  # the README's commands, the same on a fresh clone
    [t] = a["llm"]
    assert t["teacher"] == "http:test" and [r["calls"] for r in t["throughput"]] == [n_states]
    [agreement] = t["agreement"]
    overall = agreement["rows"][0]
    assert agreement["prompt_version"] == "expert-1"
    assert (overall["slot"], overall["states"], overall["agreement"]) == ("all states", n_states, 100.0)  # it answers as the rules
    assert sum(r["states"] for r in agreement["rows"] if r["slot"] == "speed") == n_states
    assert b["llm"][0]["agreement"][0]["rows"] == []  # no rules labels in the fresh home until `llmppo label`
    # an experiment on the rules' labels in the same home follows the http teacher among its references
    # (evaluate follows every teacher in the store): its rows travel, the teacher's labels and section do not
    plain = experiment.ExperimentConfig(home=home, name="plain", methods=["bc"], seeds=[0], env_id="highway-fast-v0",
                                        timesteps=64, eval_episodes=2, curve_every=64, curve_episodes=1, jobs=1)
    experiment.run(plain, log=lambda m: None)
    followed = report.collect_for(home, "plain")
    assert any(r["policy"] == "teacher:http:test" for r in followed["references"]) and followed["llm"] == []
    results.export(results.ResultsConfig(home=home, experiment="plain", path=str(tmp_path / "plain.json")),
                   log=lambda m: None)
    assert not json.loads((tmp_path / "plain.json").read_text()).get("teacher_labels")
    assert "run `llmppo label`" in "\n".join(llm_lines(b["llm"]))
    text = "\n".join(llm_lines(a["llm"]))
    assert text.startswith(LLM_HEADING) and "| all states | all | %d | 100.0 |" % n_states in text
    assert all(r.get("prompt") is None for r in moved["teacher_calls"])  # rebuilt from the version, not shipped


def test_results_files_are_one_row_per_line_plain_json_and_small_enough_to_track(tmp_path):
    """A grid's thousands of evaluation rows, indented, would pass the 2 MiB a tracked file may have."""
    from pipeline.infra.results_io import read_results, results_bytes

    data = {"format": "llmppo-results-1", "evaluations": [{"b": 1, "a": [1, 2]}, {"a": None}],
            "runs": [{"b": 1, "a": 2}], "x": {"k": 1}}
    text = results_bytes(data)
    # the evaluations (thousands of rows) as columns and one value list per line; other tables a row dict per line
    assert text.decode().splitlines()[1:7] == ['"evaluations": {"columns": ["a","b"], "rows": [', '[[1,2],1],',
                                               '[null,null]', ']},', '"format": "llmppo-results-1",', '"runs": [']
    path = tmp_path / "r.json"
    path.write_bytes(text)
    assert read_results(path) == data | {"evaluations": [{"a": [1, 2], "b": 1}, {"a": None, "b": None}]}
    old = tmp_path / "old.json"  # a file from before the columnar form reads as it was written
    old.write_text(json.dumps(data))
    assert read_results(old) == data
    for path in sorted((Path(__file__).resolve().parents[2] / "results").glob("*.json")):
        assert path.stat().st_size <= 2 * 1024 * 1024, path.name
