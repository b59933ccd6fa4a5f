"""The CLI in-process: bad usage, bad input, exit codes and --help in milliseconds.

Every call goes through ``pipeline.cli.run``, the console entry point itself
(tests/cli_runner.py), so the exit codes are the ones a user sees. One subprocess test
checks that the installed ``llmppo`` script works at all; tests/pipeline/test_cli_e2e.py
runs the real pipeline.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from cli_runner import llmppo

COMMANDS = ("rollout", "label", "retrain", "evaluate", "experiment", "report", "sql")


def counts(home: Path) -> list[dict]:
    r = llmppo(home, "sql", "select (select count(*) from teacher_calls) c, (select count(*) from expert_actions) e, "
               "(select count(*) from runs) r", "--format", "json")
    assert r.exit_code == 0, r.stderr
    return json.loads(r.stdout)


# Bad usage and bad input on a labelled home: exit 2, a one-line message, no traceback, nothing stored.
BAD_INPUT = [
    pytest.param(("retrain", "--method", "ppo-max"), "unknown method", id="retrain-unknown-method"),
    pytest.param(("rollout", "--timesteps", "-5"), "timesteps must be a positive", id="rollout-negative-timesteps"),
    pytest.param(("label", "--for", "il,ppo-max"), "unknown method 'ppo-max'", id="label-for-unknown-method"),
    pytest.param(("label", "--for", "baseline"), "read no labels", id="label-for-a-method-without-labels"),
    pytest.param(("retrain", "-m", "ellm", "--ellm-threshold", "1.5"), "ellm_threshold is a cosine",
                 id="retrain-ellm-threshold-out-of-range"),
    pytest.param(("evaluate", "--sim", "turbo"), "unknown simulator", id="evaluate-unknown-sim"),
    pytest.param(("experiment", "--sweep", "alpha=x"), "values must be numbers", id="experiment-sweep-not-numbers"),
    pytest.param(("experiment", "--seeds", "0,a"), "bad --seeds", id="experiment-bad-seeds"),
    pytest.param(("report", "--experiment", "nothing-here", "--out", "{tmp}/r"), "no finished cells",
                 id="report-unknown-experiment"),
    pytest.param(("sql", "drop table states"), "read-only", id="sql-writing-statement"),
    pytest.param(("sql", "select 1", "--format", "xml"), "unknown format", id="sql-unknown-format"),
    # Usage errors found by the parser itself (typer 0.29 raises its vendored click's classes).
    pytest.param(("retrain", "--timesteps", "many"), "valid integer", id="retrain-timesteps-not-a-number"),
    pytest.param(("retrain", "--no-such-option"), "No such option", id="retrain-unknown-option"),
    pytest.param(("sql",), "Missing argument 'query'", id="sql-no-query"),
    pytest.param(("frobnicate",), "No such command", id="unknown-command"),
    pytest.param(("evaluate", "--episodes", "2.5"), "valid integer", id="evaluate-episodes-not-an-integer"),
    # bad values (issue 12): non-finite weights, negative seeds, paths out of models/, bounds
    pytest.param(("retrain", "-m", "rs", "--shaping-gamma", "nan"), "finite", id="retrain-gamma-nan"),
    pytest.param(("retrain", "-m", "il", "--beta", "inf"), "finite", id="retrain-beta-inf"),
    pytest.param(("retrain", "-m", "il", "--alpha", "-inf"), "finite", id="retrain-alpha-minus-inf"),
    pytest.param(("experiment", "--sweep", "gamma=0.1,nan"), "finite", id="experiment-sweep-nan"),
    pytest.param(("rollout", "--seed", "-1"), "seed must be a non-negative", id="rollout-negative-seed"),
    pytest.param(("retrain", "-m", "il", "--name", "../../outside"), "bad model name", id="retrain-name-escapes"),
    pytest.param(("retrain", "-m", "il", "--name", "/tmp/abs"), "bad model name", id="retrain-name-absolute"),
    pytest.param(("evaluate", "--jobs", "0"), "jobs must be a positive", id="evaluate-jobs-0"),
    pytest.param(("retrain", "--jobs", "0"), "jobs must be a positive", id="retrain-jobs-0"),
    pytest.param(("rollout", "--max-steps", "100000"), "at most 1000", id="rollout-max-steps-unbounded"),
    pytest.param(("evaluate", "--eval-seeds", "final"), "unknown seed range", id="evaluate-unknown-seed-range"),
    pytest.param(("evaluate", "--eval-seeds", "test"), "held out for declared protocols", id="evaluate-test-seeds"),
    pytest.param(("sql", "selec 1"), "SQL error", id="sql-syntax-error"),
    pytest.param(("sql", "select * from no_such_table"), "SQL error", id="sql-unknown-table"),
    pytest.param(("results", "import", "{tmp}/missing.json"), "no results file", id="results-import-missing"),
    pytest.param(("experiment", "--backend", "spark"), "unknown backend 'spark'; use local or ray", id="experiment-unknown-backend"),
    pytest.param(("evaluate", "--backend", "spark"), "unknown backend", id="evaluate-unknown-backend"),
    pytest.param(("experiment", "--ray-address", "auto"), "needs --backend ray", id="experiment-address-without-ray"),
    pytest.param(("retrain", "-m", "il", "--n-envs", "0"), "--n-envs must be at least 1, got 0", id="retrain-n-envs-0"),
    pytest.param(("retrain", "-m", "il", "--n-envs", "-2"), "--n-envs must be at least 1", id="retrain-n-envs-negative"),
    pytest.param(("retrain", "-m", "il", "--n-envs", "3"), "must divide PPO's n_steps (256)", id="retrain-n-envs-3"),
    pytest.param(("experiment", "--algos", "dqn,ppo", "--n-envs", "3"), "must divide PPO's n_steps (256)",
                 id="experiment-n-envs-3-with-ppo"),
    pytest.param(("experiment", "--n-envs", "0"), "--n-envs must be at least 1", id="experiment-n-envs-0"),
    pytest.param(("rollout", "--n-envs", "0"), "--n-envs must be at least 1", id="rollout-n-envs-0"),
]


@pytest.mark.parametrize("args,message", BAD_INPUT)
def test_bad_input_exits_2_and_changes_nothing(labelled_copy, tmp_path, args, message):
    before = counts(labelled_copy)
    r = llmppo(labelled_copy, *(a.replace("{tmp}", str(tmp_path)) for a in args))
    assert r.exit_code == 2 and message in r.stderr, (r.exit_code, r.stderr)
    assert "Traceback" not in r.stderr and r.stdout == "" and len(r.stderr.strip().splitlines()) == 1
    assert counts(labelled_copy) == before


@pytest.mark.parametrize("command", ["experiment", "evaluate"])
def test_backend_ray_without_ray_installed_says_how_to_install_it(tmp_path, monkeypatch, command):
    monkeypatch.setitem(sys.modules, "ray", None)  # what `import ray` meets where the extra is missing
    r = llmppo(tmp_path, command, "--backend", "ray", "--env", "highway-fast-v0")
    assert r.exit_code == 2, r.stderr
    assert r.stderr.strip() == "error: --backend ray needs Ray, which is not installed: pip install 'llm-ppo-driver[ray]'"
    assert not (tmp_path / "labels.duckdb").exists()


def test_debug_adds_the_traceback_and_keeps_the_code(labelled_copy):
    r = llmppo(labelled_copy, "--debug", "retrain", "-m", "rs", "--shaping-gamma", "nan")
    assert r.exit_code == 2 and "Traceback" in r.stderr and r.stderr.strip().endswith("got nan")


HOSTILE_SQL = [
    pytest.param("copy (select 1) to '{home}/trajectories/evil.parquet'", id="copy-into-the-home"),
    pytest.param("copy states to '{tmp}/out.csv'", id="copy-out"),
    pytest.param("select * from read_csv('/etc/passwd')", id="read-csv-outside"),
    pytest.param("select * from read_text('/etc/hostname')", id="read-text-outside"),
    # (DuckDB lets a connection read its own database file; anything else in the home is refused)
    pytest.param("select * from read_blob('{home}/models/baseline.json')", id="read-blob-in-the-home"),
    pytest.param("select * from glob('/etc/*')", id="glob"),
    pytest.param("select * from read_parquet('https://example.com/x.parquet')", id="remote-url"),
    pytest.param("attach '{tmp}/other.duckdb' as o", id="attach"),
    pytest.param("set enable_external_access = true", id="set-external-access"),
    pytest.param("install httpfs", id="install-extension"),
    pytest.param("load httpfs", id="load-extension"),
    pytest.param("export database '{tmp}/dump'", id="export-database"),
    pytest.param("select * from query('copy (select 1) to ''{tmp}/q.csv''')", id="query-wrapping-copy"),
    pytest.param("with x as (select 1) select * from read_csv('{home}/../outside.csv')", id="cte-read-outside"),
    pytest.param("create table t as select 1", id="create"),
    pytest.param("select 1; drop table states", id="two-statements"),
    pytest.param("pragma enable_external_access", id="pragma"),
]


@pytest.mark.parametrize("query", HOSTILE_SQL)
def test_hostile_sql_is_refused_and_touches_nothing(labelled_copy, tmp_path, query):
    home, out = labelled_copy, tmp_path / "out"
    out.mkdir()
    (home.parent / "outside.csv").write_text("a\n1\n")
    before = sorted((p.relative_to(home), p.stat().st_size) for p in home.rglob("*") if p.is_file())
    r = llmppo(home, "sql", query.format(home=home, tmp=out))
    assert r.exit_code == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr
    after = sorted((p.relative_to(home), p.stat().st_size) for p in home.rglob("*") if p.is_file())
    assert after == before and list(out.iterdir()) == []


def test_trajectories_follow_a_moved_or_copied_home(labelled_copy, tmp_path):
    """The view is registered at open time: a copy reads its own Parquet, not the original's."""
    copy = tmp_path / "copy"
    shutil.copytree(labelled_copy, copy)
    shutil.rmtree(labelled_copy / "trajectories")
    r = llmppo(copy, "sql", "select count(*) from trajectories", "--format", "csv")
    assert r.exit_code == 0 and int(r.stdout.splitlines()[1]) > 0, r.stderr
    moved = tmp_path / "moved"
    copy.rename(moved)
    assert llmppo(moved, "sql", "select count(*) from trajectories", "--format", "csv").stdout == r.stdout


def foreign_store(home: Path) -> None:
    import duckdb

    home.mkdir(parents=True, exist_ok=True)
    con = duckdb.connect(str(home / "labels.duckdb"))
    con.execute("create table customers (id int)")
    con.close()


@pytest.mark.parametrize("command", [("label",), ("sql", "select 1"), ("evaluate", "--episodes", "1")],
                         ids=["label", "sql", "evaluate"])
def test_a_foreign_duckdb_file_is_refused_never_migrated(tmp_path, command):
    import duckdb

    home = tmp_path / "home"
    foreign_store(home)
    r = llmppo(home, *command)
    assert r.exit_code == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    if command[0] != "label":  # label stops earlier: the home has no trajectories
        assert "another program" in r.stderr
    con = duckdb.connect(str(home / "labels.duckdb"), read_only=True)
    assert [t[0] for t in con.execute("show tables").fetchall()] == ["customers"]
    con.close()


def test_a_home_that_is_a_file_is_bad_input(tmp_path):
    home = tmp_path / "home"
    home.write_text("not a folder")
    r = llmppo(home, "evaluate", "--episodes", "1")
    assert r.exit_code == 2 and "is a file" in r.stderr, r.stderr


def test_a_changed_baseline_zip_is_not_reused(labelled_copy):
    model = labelled_copy / "models" / "baseline.zip"
    model.write_bytes(model.read_bytes() + b"tampered")
    r = llmppo(labelled_copy, "rollout", "--env", "highway-fast-v0", "--timesteps", "256", "--episodes", "4")
    assert r.exit_code == 2 and "does not match the sha256" in r.stderr, r.stderr


def corrupt_parquet(home: Path) -> None:
    part = next((home / "trajectories").glob("run=*/part-*.parquet"))
    part.write_bytes(b"PAR1 this is not parquet")


def obs_of_the_wrong_type(home: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    part = next((home / "trajectories").glob("run=*/part-*.parquet"))
    table = pq.read_table(part)
    obs = pa.array([[str(x) for x in o] for o in table.column("obs").to_pylist()], pa.list_(pa.string()))
    pq.write_table(table.set_column(table.schema.get_field_index("obs"), "obs", obs), part)


def empty(home: Path) -> None:
    shutil.rmtree(home)


@pytest.mark.parametrize("spoil,message", [
    pytest.param(corrupt_parquet, "corrupt Parquet", id="corrupt-parquet"),
    pytest.param(obs_of_the_wrong_type, "columns of the wrong type (obs is list<element: string>", id="obs-wrong-type"),
    pytest.param(empty, "no trajectories", id="no-trajectories"),
])
def test_bad_artifacts_exit_2(labelled_copy, spoil, message):
    spoil(labelled_copy)
    r = llmppo(labelled_copy, "label")
    assert r.exit_code == 2 and message in r.stderr and "Traceback" not in r.stderr, (r.exit_code, r.stderr)


def test_a_second_writer_gets_store_is_busy(labelled_copy):
    before = counts(labelled_copy)
    # DuckDB's file lock is per process (connections in one process share the database),
    # so the first writer must be another process.
    holder = subprocess.Popen([sys.executable, "-c", "import duckdb, sys, time; c = duckdb.connect(sys.argv[1]);"
                               " print('ok', flush=True); time.sleep(60)", str(labelled_copy / "labels.duckdb")],
                              stdout=subprocess.PIPE)
    try:
        assert holder.stdout.readline().strip() == b"ok"
        r = llmppo(labelled_copy, "label")
        assert r.exit_code == 2 and "store is busy" in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert "rerun when it has finished, or set LLMPPO_STORE_WAIT=<seconds> to wait for it" in r.stderr  # the remedy
    finally:
        holder.kill()
        holder.wait()
    assert counts(labelled_copy) == before


def test_ctrl_c_exits_130_with_one_line(tmp_path, monkeypatch):
    """A Ctrl-C in a command (Typer turns it into exit code 130): one line, no traceback."""
    from pipeline.infra import results_io

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(results_io, "export", interrupted)
    r = llmppo(tmp_path, "results", "export", "--out", str(tmp_path / "r.json"))
    assert r.exit_code == 130 and r.stderr == "interrupted\n", r.stderr


def _commands(group, prefix=()):
    """Every leaf command of the CLI, with its path (``("results", "export")``)."""
    import click

    for name, command in group.commands.items():
        if isinstance(command, click.Group):
            yield from _commands(command, (*prefix, name))
        else:
            yield (*prefix, name), command


def test_every_option_of_every_command_is_explained_in_its_help():
    """--help is the manual: each command says what it does, and each of its options appears with its own help."""
    import typer

    from pipeline import cli

    unexplained = []
    for path, command in _commands(typer.main.get_command(cli.app)):
        shown = llmppo(None, *path, "--help")
        assert shown.exit_code == 0 and (command.help or "").split("\n")[0].strip()[:40] in shown.stdout, path
        for param in command.params:
            if getattr(param, "opts", None) and param.opts[0].startswith("--") and param.name != "help":
                if not param.help or param.opts[0] not in shown.stdout:
                    unexplained.append(f"{' '.join(path)} {param.opts[0]}")
    assert not unexplained, f"options without help: {unexplained}"


def test_top_level_help_lists_the_commands():
    r = llmppo(None, "--help")
    assert r.exit_code == 0 and all(c in r.stdout for c in COMMANDS)


def test_installed_entry_point_runs():
    """The console script from pyproject.toml, in its own process: help works, bad usage exits 2."""
    script = Path(sys.executable).with_name("llmppo")
    exe = [str(script)] if script.exists() else [shutil.which("llmppo") or pytest.fail("no llmppo script installed")]
    r = subprocess.run([*exe, "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "Usage" in r.stdout and "retrain" in r.stdout
    r = subprocess.run([*exe, "sql", "select 1", "--format", "xml"], capture_output=True, text=True)
    assert r.returncode == 2 and "unknown format" in r.stderr and "Traceback" not in r.stderr
