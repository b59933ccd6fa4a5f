"""Results files: an experiment moves to a fresh home, reports the same and is not re-run."""

import json

from pipeline import experiment, report, results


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
