"""llmppo experiment and llmppo report on a real tiny home: grid, resume, curves, report = SQL."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pipeline import defaults
from pipeline.infra.common import BadInput
from pipeline.records import Store
from pipeline.report import markdown as report
from pipeline.report.collect import (
    backbone_systems,
    compare,
    guidance_settings,
    mean_curves,
    plain_of,
    sample_efficiency,
)
from pipeline.report.commands import experiment_commands
from pipeline.report.figures import write_figures
from pipeline.report.summary import headline, verdict
from pipeline.stages import experiment

TINY = dict(env_id="highway-fast-v0", timesteps=256, curve_every=128, curve_episodes=2, eval_episodes=4)


def q(home: Path, sql: str):
    with Store(home / "labels.duckdb", read_only=True) as store:
        return store.query(sql)[1]


@pytest.fixture(scope="module")
def experiment_home(tmp_path_factory, tiny_home):
    """A copy of the tiny home with a finished 6-cell experiment (2 methods x 2 seeds + an alpha sweep)."""
    import shutil

    home = tmp_path_factory.mktemp("exp") / "home"
    shutil.copytree(tiny_home, home)
    cfg = experiment.ExperimentConfig(home=str(home), methods=["baseline", "il"], seeds=[0, 1],
                                      sweeps={"alpha": [0.2, 0.5]}, jobs=2, **TINY)
    result = experiment.run(cfg, log=lambda m: None)
    return home, cfg, result


def test_grid_is_recorded_with_curves_evaluations_and_logs(experiment_home):
    home, cfg, result = experiment_home
    # alpha=0.2 is il's default, so it is the default cell, not a second one
    assert result == {**result, "cells": 6, "ran": 6, "trained": 6, "skipped": 0}
    cells = dict(q(home, "select cell, eval_run_id from experiment_cells where experiment = 'main'"))
    assert sorted(cells) == ["baseline-s0", "baseline-s1", "il-s0", "il-s0-alpha=0.5", "il-s1", "il-s1-alpha=0.5"]
    for cell, run_id in cells.items():
        assert q(home, f"select count(*) from evaluations where run_id = '{run_id}'")[0][0] == 4
        steps = [r[0] for r in q(home, f"select timesteps from learning_curves where cell = '{cell}' order by 1")]
        assert steps == [0, 256], cell  # every 128 steps, on rollout ends (PPO n_steps 256)
    # the sweep cell really trained with the swept value, and differs from the default cell's model
    sha = dict(q(home, "select cell, model_sha256 from experiment_cells"))
    assert sha["il-s0"] != sha["il-s0-alpha=0.5"]
    assert q(home, "select value from experiment_cells where cell = 'il-s0-alpha=0.5'")[0][0] == 0.5
    # SB3's logger wrote the curve as CSV and TensorBoard events
    log_dir = home / "logs" / "exp" / "main" / "il-s0"
    csv_text = (log_dir / "progress.csv").read_text()
    assert "curve/sr" in csv_text.splitlines()[0]
    assert list(log_dir.glob("events.out.tfevents.*"))
    assert q(home, "select sum(teacher_calls) from runs where stage = 'experiment'")[0][0] == 0


def test_a_cell_trains_the_same_weights_in_a_worker_as_in_process(experiment_home, labelled_copy):
    """experiment_home trained its cells in spawned workers (jobs 2); here the same cells run in
    this process (jobs 1): the weights and the learning curves must repeat bit for bit."""
    home, cfg, _ = experiment_home
    here = experiment.ExperimentConfig(home=str(labelled_copy), name=cfg.name, methods=["baseline", "il"], seeds=[0],
                                       jobs=1, **TINY)
    experiment.run(here, log=lambda m: None)

    def weights(h: Path, cell: str) -> str:
        return json.loads((h / "models" / "exp" / cfg.name / f"{cell}.json").read_text())["weights_sha256"]

    def curve(h: Path, cell: str):
        return q(h, f"select timesteps, mean_return, sr from learning_curves where cell = '{cell}' order by timesteps")

    for cell in ("baseline-s0", "il-s0"):
        assert weights(labelled_copy, cell) == weights(home, cell)
        assert curve(labelled_copy, cell) == curve(home, cell) and len(curve(home, cell)) >= 2


def test_second_run_does_nothing(experiment_home):
    home, cfg, _ = experiment_home
    again = experiment.run(cfg, log=lambda m: None)
    assert (again["ran"], again["trained"], again["skipped"]) == (0, 0, 6)


def test_cells_recorded_before_the_gated_count_get_it_from_their_cards(experiment_home, tmp_path):
    import shutil

    src, cfg, _ = experiment_home
    home = tmp_path / "home"
    shutil.copytree(src, home)
    with Store(home / "labels.duckdb") as store:  # as a cell recorded by an older version
        store.con.execute("UPDATE experiment_cells SET label_gated = NULL WHERE cell IN ('il-s0', 'il-s1')")
    card = json.loads((home / "models" / "exp" / "main" / "il-s0.json").read_text())
    card["guidance"]["gated"] = {"imitation": 7}  # what a PRLL card counts; il's card says 0
    (home / "models" / "exp" / "main" / "il-s0.json").write_text(json.dumps(card))
    (home / "models" / "exp" / "main" / "il-s1.json").write_text(json.dumps(
        {k: v for k, v in json.loads((home / "models" / "exp" / "main" / "il-s1.json").read_text()).items()}
        | {"model_sha256": "another model"}))  # a card of another model says nothing about this cell
    again = experiment.run(replace(cfg, home=str(home)), log=lambda m: None)
    assert again["ran"] == 0
    gated = dict(q(home, "select cell, label_gated from experiment_cells where method = 'il' and setting is null"))
    assert gated == {"il-s0": 7, "il-s1": None}
    assert q(home, "select label_gated from experiment_cells where cell = 'baseline-s0'")[0][0] is None


def test_guidance_settings_show_a_grid_mixed_over_defaults():
    """Cells trained under two defaults of beta_final: the row says so, with its count of cells."""
    def cell(method, seed, **training):
        return {"method": method, "seed": seed, "setting": None, "config": {"training": training}}

    il = {"beta": 0.3, "alpha": 0.2, "beta_schedule": "linear"}
    cells = [cell("il", 0, **il, beta_final=0.0), cell("il", 1, **il, beta_final=0.0), cell("il", 2, **il, beta_final=0.5),
             cell("baseline", 0), cell("prll-sac", 0, prll_alpha=0.1, sigma=0.5, preference="cautious-1"),
             {**cell("il", 0, **il, beta_final=1.0), "setting": "beta_final"}]  # a sweep cell is not a default one
    assert guidance_settings(cells) == {
        "il": "beta 0.3, alpha 0.2, beta_schedule linear, beta_final 0 (2 cells) / 0.5 (1 cell)",
        "prll-sac": "prll_alpha 0.1, sigma 0.5, preference cautious-1"}


def test_report_reads_a_store_from_before_the_gated_count(experiment_home, tmp_path):
    """The report opens the store read-only, which does not migrate: a schema-8 store still reports."""
    import shutil

    home = tmp_path / "home"
    shutil.copytree(experiment_home[0], home)
    with Store(home / "labels.duckdb") as store:
        store.con.execute("ALTER TABLE experiment_cells DROP COLUMN label_gated")
        store.con.execute("ALTER TABLE experiment_cells DROP COLUMN env_steps")
        store.con.execute("DELETE FROM schema_migrations WHERE version >= 9")
    result = report.run(report.ReportConfig(home=str(home), out=str(tmp_path / "out")), log=lambda m: None)
    row = next(line for line in result["markdown"].splitlines() if line.startswith("| il | 2 |"))
    assert row.endswith("| not recorded |")


def test_report_numbers_equal_sql_and_figures_exist(experiment_home, tmp_path):
    home, cfg, _ = experiment_home
    out = tmp_path / "reports"
    result = report.run(report.ReportConfig(home=str(home), out=str(out)), log=lambda m: None)
    md = (out / "report.md").read_text()
    for name in ("learning_curves.png", "learning_curves_return.png", "sweeps.png", "sr_vs_speed.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    # per-cell numbers straight from evaluations, with SQL written here (not the report's)
    for cell in ("baseline-s0", "il-s1", "il-s0-alpha=0.5"):
        ret, sr, speed, ss_min, ss_mean = q(home, f"""select avg(e.total_reward), 100 * avg(case when e.crashed then 0
            else 1 end), avg(e.mean_speed), min(e.survival_steps), avg(e.survival_steps)
            from evaluations e join experiment_cells c on e.run_id = c.eval_run_id where c.cell = '{cell}'""")[0]
        assert f"| {cell} | {ret:.2f} | {sr:.1f} | {speed:.2f} | {ss_min} | {ss_mean:.2f} |" in md
    # the headline (ranked by env return) and Table 1: mean and sample std over the two seeds
    lines = md.splitlines()
    for method, label in (("baseline", "PPO baseline"), ("il", "PPO + imitation (il)")):
        per_cell = q(home, f"""select avg(e.total_reward), 100 * avg(case when e.crashed then 0 else 1 end)
            from evaluations e join experiment_cells c on e.run_id = c.eval_run_id
            where c.method = '{method}' and c.setting is null group by c.cell""")
        (ret, ret_std), (sr, sr_std) = [(np.mean(v), np.std(v, ddof=1)) for v in zip(*per_cell)]
        headline, table1 = [line for line in lines if line.startswith(f"| {label} |")][:2]
        assert headline.startswith(f"| {label} | 2 | {ret:.2f} ± {ret_std:.2f} | ")
        # the normalised score: (return - always SLOWER's) / (the rules teacher's - always SLOWER's), same seeds
        (slower,), (teacher,) = (q(home, f"select avg(total_reward) from evaluations where policy = '{p}' "
                                         "and episode < 4")[0] for p in ("ref:always-slower", "teacher:rules"))
        assert f" | {(ret - slower) / (teacher - slower):.2f} | {sr:.1f} ± {sr_std:.1f} |" in headline
        assert f"| {sr:.1f} ± {sr_std:.1f} |" in table1 and "| highway-fast-v0 | 256 |" in table1
    # the reference drivers ran on the same seeds and are in the headline
    for policy, label in (("ref:always-slower", "reference: always SLOWER"),
                          ("teacher:rules", "rules teacher on every state")):
        ret, sr = q(home, f"""select avg(total_reward), 100 * avg(case when crashed then 0 else 1 end)
            from evaluations where policy = '{policy}' and episode < 4""")[0]
        row = next(line for line in lines if line.startswith(f"| *{label}"))
        assert f"| — | {ret:.2f} | | " in row and f" | {sr:.1f} | " in row
    assert [m["method"] for m in result["data"]["methods"]] == sorted(
        ("baseline", "il"), key=lambda m: -next(x["env_return"] for x in result["data"]["methods"] if x["method"] == m))
    assert "| paper: imitation | highway-v0 |" in md and "| 82 |" in md
    assert "llmppo experiment --name main --methods baseline,il --seeds 0,1" in md
    assert result["data"]["retrain_calls"] == 0
    # label coverage: il's exact hit rate over its two default cells is what their model cards counted
    cards = [json.loads((home / "models" / "exp" / "main" / f"il-s{s}.json").read_text())["guidance"] for s in (0, 1)]
    hits, misses = sum(c["hits"]["imitation"] for c in cards), sum(c["misses"]["imitation"] for c in cards)
    # il's terms have no gate: none of its lookups is outside it
    assert f"| il | 2 | {100 * hits / (hits + misses):.1f} | 0.0 | {hits + misses} | 0.0 (2 cells) |" in md
    assert "No labelling rounds in this home" in md
    # the guidance weights the il cells trained with, read from their configs (the defaults)
    assert "Guidance settings, as the cells' configs record them: il: beta 0.3, alpha 0.2, beta_schedule linear, " \
           f"beta_final {defaults.BETA_FINAL:g}." in md
    # the sweep's rows: il at alpha 0.5 (two seeds) with speed and distance beside its return
    per_cell = q(home, """select avg(e.total_reward), 100 * avg(case when e.crashed then 0 else 1 end),
        avg(e.mean_speed), avg(e.distance) from evaluations e join experiment_cells c on e.run_id = c.eval_run_id
        where c.method = 'il' and c.setting = 'alpha' and c.value = 0.5 group by c.cell""")
    (ret, ret_sd), (sr, sr_sd), (speed, speed_sd), (dist, dist_sd) = [(np.mean(v), np.std(v, ddof=1)) for v in zip(*per_cell)]
    assert (f"| alpha | il | 0.5 | {ret:.2f} ± {ret_sd:.2f} | {sr:.1f} ± {sr_sd:.1f} | {speed:.1f} ± {speed_sd:.1f} | "
            f"{dist:.0f} ± {dist_sd:.0f} | 2 |") in lines


def test_readme_section_is_replaced_and_stable(experiment_home, tmp_path):
    home, _, _ = experiment_home
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\nbefore\n\n{report.README_BEGIN}\nold\n{report.README_END}\n\nafter\n")
    cfg = report.ReportConfig(home=str(home), out=str(tmp_path / "reports"), readme=str(readme))
    report.run(cfg, log=lambda m: None)
    first = readme.read_text()
    assert "old" not in first and "before" in first and "after" in first
    assert "| PPO baseline | 2 |" in first and "highway-fast-v0, budget 256 env steps" in first
    assert "reference: always SLOWER" in first
    # the figure links point at the report's folder, relative to the README's own, and the file is there
    link = re.search(r"!\[SR against speed\]\(([^)]+)\)", first).group(1)
    assert link == "reports/sr_vs_speed.png" and (readme.parent / link).exists()
    report.run(cfg, log=lambda m: None)
    assert readme.read_text() == first
    readme.write_text("no markers here\n")
    with pytest.raises(BadInput, match="results markers"):
        report.run(cfg, log=lambda m: None)


def _method_row(m, ret, sr, std=1.0):
    row = {"method": m, "env_id": "highway-fast-v0", "timesteps": 100, "teacher": "rules", "seeds": 3, "episodes": 4,
           "env_return": ret, "sr": sr, "mean_speed": 22.0, "distance": 600.0, "ss_min": 3.0, "ss_mean": 20.0,
           "action_mix": [0.2] * 5}
    return row | {k + "_std": std for k in ("env_return", "sr", "mean_speed", "distance", "ss_min", "ss_mean")}


def test_ablation_figure_from_prll_methods(tmp_path):
    """Figures and the ablation table from stored-shape data (PRLL labels need MiniLM; not here)."""
    methods = [_method_row(m, ret, sr, 5.0) for m, ret, sr in
               (("baseline", 20.0, 40.0), ("prll-pr", 21.0, 60.0), ("prll-rs", 22.0, 70.0), ("prll", 23.0, 80.0))]
    data = {"experiment": "t", "cells": [], "methods": methods, "references": [], "curves": [], "mean_curves": {},
            "sweeps": {}, "teacher_calls": [], "retrain_calls": 0, "run": None, "pipeline": []}
    figures = write_figures(data, tmp_path)
    assert figures == {"sr_speed": "sr_vs_speed.png", "ablation": "prll_ablation.png"}
    md = report.render(data, figures, None)
    assert "| without PR (prll-rs) | 22.00 ± 5.00 | 70.0 ± 5.0 |" in md
    assert "| without RS (prll-pr) | 21.00 ± 5.00 | 60.0 ± 5.0 |" in md


def test_sample_efficiency_and_verdicts():
    curves = [{"method": m, "seed": s, "timesteps": t, "sr": 50.0, "ss_mean": 20.0, "mean_speed": 22.0,
               "mean_return": r, "episodes": 10}
              for m, pts in (("baseline", [5, 12, 20]), ("il", [5, 21, 24]), ("baseline-dqn", [1, 2, 3]),
                             ("prll-dqn", [2, 3, 4])) for s in (0, 1)
              for t, r in zip((0, 100, 200), pts)]
    # each method is measured against its own backbone's baseline (prll-dqn reaches DQN's 3, not PPO's 20)
    assert sample_efficiency(mean_curves(curves)) == {
        "baseline": (20, 200), "il": (20, 100), "baseline-dqn": (3, 200), "prll-dqn": (3, 100)}
    base = _method_row("baseline", 20.0, 70.0, 1.0)
    assert compare(_method_row("il", 23.0, 70.0, 1.0), base, "env_return") == {"gap": 3.0, "spread": 2.0,
                                                                                       "beyond": True}
    # env return is judged by the interval of the IQM difference over seeds (rliable), SR by the spread
    from pipeline.report import stats

    seeds = [19.0, 20.0, 21.0]
    up, same, down = (stats.judge([x + d for x in seeds], seeds) for d in (3.0, 0.0, -5.0))
    better = verdict(_method_row("il", 23.0, 70.0, 1.0), base, up)
    assert better.startswith("**better** on env return (IQM difference 3.00 [") and "P(improvement) 1.00" in better
    assert verdict(_method_row("il", 20.0, 70.0, 1.0), base, same).startswith("not distinguishable")
    assert "SR lower beyond" in verdict(_method_row("il", 20.0, 60.0, 1.0), base, same)
    assert verdict(_method_row("il", 15.0, 70.0, 1.0), base, down).startswith("**worse**")
    assert verdict(_method_row("il", 23.0, 70.0, 1.0), base, None) == "fewer than two seeds: cannot tell"


def test_headline_judges_each_backbone_against_its_own_baseline():
    methods = [_method_row("baseline", 20.0, 70.0), _method_row("prll", 20.5, 70.0),
               _method_row("baseline-dqn", 10.0, 40.0), _method_row("prll-dqn", 15.0, 50.0),
               _method_row("ellm-sac", 18.0, 60.0)]  # no SAC baseline in this grid: not judged
    # three seeds per method around its mean (spread 1): the cells the judgements are made from
    cells = [{"method": m["method"], "seed": i, "setting": None, "env_return": m["env_return"] + d, "config": {"training": {}}}
             for m in methods for i, d in enumerate((-1.0, 0.0, 1.0))]
    data = {"methods": methods, "references": [], "run": None, "cells": cells}
    rows = {line.split(" | ")[0]: line for line in headline(data) if line.startswith("| ")}
    # two methods compared: the verdicts are Holm's (Welch's p on per-seed returns, corrected across the two)
    assert ("**better (survives Holm)** on env return (Welch p 0.004, Holm-adjusted 0.007; IQM difference 5.00 ["
            in rows["| PRLL (regulariser + reward) (DQN)"])
    assert ("no difference at the corrected level on env return (Welch p 0.573, Holm-adjusted 0.573; IQM difference "
            "0.50 [" in rows["| PRLL (regulariser + reward)"])
    assert rows["| ELLM similarity reward (SAC)"].endswith("|  |")
    text = "\n".join(headline(data))
    assert "after Holm's correction across 2 comparisons (family-wise α 0.05), with SR at least the baseline's: " \
           "prll-dqn." in text
    assert "Not judged (no baseline of their backbone in this grid): ellm-sac." in text
    assert "Not driving down the road" not in text  # 600 m at 22 m/s for 20 s: on its way
    data["methods"].append(_method_row("baseline-sac", 23.0, 100.0) | {"distance": -45.0, "mean_speed": 24.7,
                                                                          "ss_mean": 30.0})
    text = "\n".join(headline(data))
    assert "the car turned round or circles" in text and "): baseline-sac (-6%: -45 m at 24.7 m/s)." in text
    assert plain_of("prll-dqn") == "baseline-dqn" and plain_of("prll") == "baseline"
    assert plain_of("not-a-method") is None


def test_bad_experiment_inputs():
    with pytest.raises(BadInput, match="bad sweep"):
        experiment.parse_sweep("temperature=1")
    with pytest.raises(BadInput, match="no method in the grid uses gamma"):
        experiment.ExperimentConfig(methods=["il"], sweeps={"gamma": [0.1]}).validate()
    with pytest.raises(BadInput, match="seeds must be distinct"):
        experiment.ExperimentConfig(seeds=[0, 0]).validate()


def _group_members(pgid: int) -> list[int]:
    """Live processes of a process group (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


@pytest.mark.slow  # ~45 s: make test-slow (CI runs it); resuming is also tested by test_results.py and test_rounds.py
def test_kill_midway_then_rerun_finishes_only_the_rest(labelled_copy):
    """SIGKILL the driver after its first recorded cell: its workers end too; then resume."""
    home = labelled_copy
    cmd = [sys.executable, "-m", "pipeline.cli", "experiment", "--home", str(home), "-m", "baseline,il,rs",
           "--seeds", "0", "--timesteps", "256", "--curve-every", "128", "--curve-episodes", "1",
           "--eval-episodes", "2", "--jobs", "2", "--n-envs", "1", "--env", "highway-fast-v0"]  # 3 cells, 2 at a time
    env = dict(os.environ, MPLCONFIGDIR=str(home / "mpl"))
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True,
                            cwd=Path(__file__).resolve().parents[2])
    deadline = time.time() + 240
    for line in proc.stderr:
        if "recorded" in line or time.time() > deadline:
            break
    os.kill(proc.pid, signal.SIGKILL)  # the driver only, as an OOM kill or `kill -9 <pid>` does
    proc.wait()
    # its spawned workers notice and exit (pipeline/infra/backends.py die_with_parent), not train on unrecorded
    deadline = time.time() + 20
    while _group_members(proc.pid) and time.time() < deadline:
        time.sleep(0.2)
    left = _group_members(proc.pid)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"workers outlived their driver: {left}"
    done_before = dict(q(home, "select cell, model_sha256 from experiment_cells"))
    assert 1 <= len(done_before) < 3  # the third cell starts only after the first is recorded
    again = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=Path(__file__).resolve().parents[2])
    assert again.returncode == 0, again.stderr
    assert f"{len(done_before)} finished, {3 - len(done_before)} to run" in again.stderr
    done_after = dict(q(home, "select cell, model_sha256 from experiment_cells"))
    assert len(done_after) == 3
    assert all(done_after[c] == sha for c, sha in done_before.items())  # finished cells were not redone


def test_writer_waits_while_a_reader_holds_the_store(tmp_path):
    path = tmp_path / "labels.duckdb"
    Store(path).close()
    holder = subprocess.Popen([sys.executable, "-c", "import duckdb, sys, time; c = duckdb.connect(sys.argv[1], read_only=True);"
                               " print('ok', flush=True); time.sleep(1.5)", str(path)], stdout=subprocess.PIPE)
    try:
        assert holder.stdout.readline().strip() == b"ok"
        said = []
        started = time.time()
        with Store(path, wait_s=30, log=said.append) as store:
            assert store.schema_version() > 0
        assert time.time() - started > 0.5 and any("busy" in m for m in said)
    finally:
        holder.kill()
        holder.wait()


def test_grid_over_backbones_runs_each_method_where_it_is_defined():
    cfg = experiment.ExperimentConfig(methods=["baseline", "il", "ellm", "prll"], algos=["ppo", "sac"], seeds=[0])
    cfg.validate()
    cells = {c.name: c for c in experiment.plan(cfg)}
    assert list(cells) == ["baseline-s0", "il-s0", "ellm-s0", "prll-s0", "baseline-sac-s0", "ellm-sac-s0", "prll-sac-s0"]
    sac = cells["prll-sac-s0"]
    assert sac.method == "prll-sac" and sac.retrain.algo == "sac" and sac.retrain.model_name == "exp/main/prll-sac-s0"
    assert sac.retrain.training_config()["algo"] == "sac" and "algo" not in cells["prll-s0"].retrain.training_config()
    with pytest.raises(BadInput, match="cannot train on sac"):
        experiment.ExperimentConfig(methods=["il"], algos=["sac"]).validate()
    with pytest.raises(BadInput, match="algos must be"):
        experiment.ExperimentConfig(algos=["ppo", "a2c"]).validate()


def test_backbone_table_from_prll_systems(tmp_path):
    """PRLL vs ELLM vs plain per backbone, with the spread over seeds (stored-shape data)."""
    rows = [_method_row(m, ret, sr, 1.0) for m, ret, sr in
            (("baseline", 20.0, 40.0), ("ellm", 21.0, 50.0), ("prll", 23.0, 80.0),
             ("baseline-dqn", 18.0, 30.0), ("ellm-dqn", 18.5, 35.0), ("prll-dqn", 22.0, 60.0),
             ("baseline-sac", 10.0, 20.0), ("prll-sac", 10.5, 25.0))]
    data = {"experiment": "t", "cells": [], "methods": rows, "references": [], "curves": [], "mean_curves": {},
            "sweeps": {}, "teacher_calls": [], "retrain_calls": 0, "run": None, "pipeline": []}
    systems = backbone_systems(data)
    assert [(r["algo"], r["system"]) for r in systems] == [
        ("ppo", "plain"), ("ppo", "ELLM"), ("ppo", "PRLL"), ("dqn", "plain"), ("dqn", "ELLM"), ("dqn", "PRLL"),
        ("sac", "plain"), ("sac", "PRLL")]
    md = report.render(data, write_figures(data, tmp_path), None)
    assert "## PRLL's systems per backbone" in md
    assert "| DQN | PRLL | 22.00 ± 1.00 | 60.0 ± 1.0 | 22.00 ± 1.00 | 3 | +4.00 (beyond the spread) |" in md
    assert "| SAC | PRLL | 10.50 ± 1.00 | 25.0 ± 1.0 | 22.00 ± 1.00 | 3 | +0.50 (within the spread) |" in md
    assert "| DQN baseline |" in md  # Table 1 names the backbone too
    assert backbone_systems(data | {"methods": rows[:1] + rows[2:3]}) == []  # PPO-only grids: no table


@pytest.mark.slow
def test_prll_systems_grid_on_three_backbones_end_to_end(labelled_copy, tmp_path):
    """ELLM, PRLL and plain on PPO, DQN and SAC over two seeds, on one label store: trained, evaluated, reported."""
    from pipeline.stages import label

    home = labelled_copy
    label.run(label.LabelConfig(home=str(home), tasks=["suggest", "prefer"]), log=lambda m: None)
    cfg = experiment.ExperimentConfig(home=str(home), name="systems", methods=["baseline", "ellm", "prll"],
                                      algos=["ppo", "dqn", "sac"], seeds=[0, 1], env_id="highway-fast-v0",
                                      timesteps=256, eval_episodes=2, curve_every=128, curve_episodes=1, jobs=1)
    assert experiment.run(cfg, log=lambda m: None)["ran"] == 18
    out = report.run(report.ReportConfig(home=str(home), experiment="systems", out=str(tmp_path / "r")),
                     log=lambda m: None)
    systems = backbone_systems(out["data"])
    assert {(r["algo"], r["system"]) for r in systems} == {(a, s) for a in ("ppo", "dqn", "sac")
                                                           for s in ("plain", "ELLM", "PRLL")}
    assert all(r["row"]["seeds"] == 2 and r["row"]["env_return_std"] is not None for r in systems)
    assert "## PRLL's systems per backbone" in out["markdown"] and "--algos ppo,dqn,sac" in out["markdown"]
    assert out["data"]["retrain_calls"] == 0


def test_experiment_commands_list_every_run_that_added_cells():
    """A grid built up over several commands shows each one; a run a later one covers is left out."""
    base = {"name": "g", "env_id": "highway-v0", "timesteps": 25000, "eval_episodes": 50,
            "curve": {"every": 5000, "episodes": 10}, "references": {"x": "r1"}, "jobs": 2}
    runs = [base | {"methods": ["baseline", "prll"], "seeds": [0, 1, 2, 3, 4], "cells": 10, "ran": 10},
            base | {"methods": ["il", "rs"], "seeds": [0, 1, 2, 3, 4], "references": {"x": "r2"}, "cells": 10,
                    "ran": 0},  # a re-run that found every cell: its row replaced the run that trained them
            base | {"methods": ["ellm"], "seeds": [0, 1], "cells": 2, "ran": 2},
            base | {"methods": ["ellm"], "seeds": [0, 1, 2], "jobs": 1, "cells": 3, "ran": 1},
            base | {"methods": ["il"], "seeds": [0], "timesteps": 10000, "cells": 1, "ran": 1}]  # other settings
    commands = experiment_commands(runs)
    # runs recorded before the policy observation existed drove on Kinematics, and before n_envs on 1 env:
    # neither is the default now
    assert [c.split("--methods ")[1].split(" --env")[0] for c in commands] == [
        f"{m} --policy-obs kinematics --n-envs 1 --seeds {s}" for m, s in
        (("baseline,prll", "0,1,2,3,4"), ("il,rs", "0,1,2,3,4"), ("ellm", "0,1,2"), ("il", "0"))]
    scene = experiment_commands([r | {"policy_obs": "scene", "n_envs": 2} for r in runs])
    assert all("--policy-obs" not in c and "--n-envs" not in c for c in scene) and len(scene) == 4
    assert experiment_commands([]) == []


@pytest.mark.slow  # a grid of 3 cells with curves and its report (~12 s): make test-slow; quality.py and degrade have unit tests
def test_an_agreement_sweep_trains_each_point_on_its_noisy_teacher_and_reports_the_curve(labelled_copy, tmp_path):
    """``--sweep agreement=0.5``: the experiment derives noisy:rules@0.50 itself, the swept cell trains on it (its
    own labels digest, not the rules' table of the same method and keys), and the report draws the quality curve."""
    home = labelled_copy
    cfg = experiment.ExperimentConfig(home=str(home), methods=["baseline", "bc"], seeds=[0], jobs=1,
                                      sweeps={"agreement": [0.5]}, **TINY)
    experiment.run(cfg, log=lambda m: None)
    rows = dict(q(home, "SELECT cell, teacher || ' ' || (config->>'labels_digest') FROM experiment_cells"))
    assert rows["bc-s0"].startswith("rules ") and rows["bc-s0-agreement=0.5"].startswith("noisy:rules@0.50 ")
    assert rows["bc-s0"].split()[1] != rows["bc-s0-agreement=0.5"].split()[1]
    from pipeline.report import quality
    from pipeline.report.collect import collect_for

    data = collect_for(str(home), cfg.name)
    curve = quality.points(data)
    assert [(r["teacher"], r["declared"], r["seeds"]) for r in curve["bc"]] == [("rules", 1.0, 1),
                                                                                ("noisy:rules@0.50", 0.5, 1)]
    assert quality.answer(data).startswith("The teacher-quality curve is pending (a point has 1 seed)")
    out = tmp_path / "report"
    out.mkdir()
    figures = write_figures(data, out)
    assert (out / figures["quality"]).stat().st_size > 0
    with pytest.raises(BadInput, match="an agreement is in"):
        replace(cfg, sweeps={"agreement": [1.5]}).validate()


def test_a_step_run_with_record_false_leaves_no_run_row(labelled_copy):
    """A protocol's baselines-first step (``record=False``) records its cells but no experiment run row, so a
    protocol's only run rows are whole runs with their reference rows (a shadowed name once recorded it anyway)."""
    home = labelled_copy
    cfg = experiment.ExperimentConfig(home=str(home), name="steps", methods=["baseline"], seeds=[0], jobs=1, **TINY)
    experiment.run(cfg, log=lambda m: None, references=lambda *args: {}, record=False)
    assert q(home, "SELECT count(*) FROM experiment_cells WHERE experiment = 'steps'") == [(1,)]
    assert q(home, "SELECT count(*) FROM runs WHERE stage = 'experiment' AND config->>'name' = 'steps'") == [(0,)]
    experiment.run(cfg, log=lambda m: None, references=lambda *args: {})
    assert q(home, "SELECT count(*) FROM runs WHERE stage = 'experiment' AND config->>'name' = 'steps'") == [(1,)]
