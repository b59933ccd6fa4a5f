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
    pytest.param(("retrain", "--method", "dagger"), "unknown method", id="retrain-unknown-method"),
    pytest.param(("rollout", "--timesteps", "-5"), "timesteps must be a positive", id="rollout-negative-timesteps"),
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
]


@pytest.mark.parametrize("args,message", BAD_INPUT)
def test_bad_input_exits_2_and_changes_nothing(labelled_copy, tmp_path, args, message):
    before = counts(labelled_copy)
    r = llmppo(labelled_copy, *(a.replace("{tmp}", str(tmp_path)) for a in args))
    assert r.exit_code == 2 and message in r.stderr, (r.exit_code, r.stderr)
    assert "Traceback" not in r.stderr and r.stdout == ""
    assert counts(labelled_copy) == before


def corrupt_parquet(home: Path) -> None:
    part = next((home / "trajectories").glob("run=*/part-*.parquet"))
    part.write_bytes(b"PAR1 this is not parquet")


def empty(home: Path) -> None:
    shutil.rmtree(home)


@pytest.mark.parametrize("spoil,message", [
    pytest.param(corrupt_parquet, "corrupt Parquet", id="corrupt-parquet"),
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
    finally:
        holder.kill()
        holder.wait()
    assert counts(labelled_copy) == before


@pytest.mark.parametrize("command", COMMANDS)
def test_help_explains_every_command(command):
    r = llmppo(None, command, "--help")
    assert r.exit_code == 0 and "Usage" in r.stdout


@pytest.mark.parametrize("command,option", [
    pytest.param("retrain", "--sim", id="retrain-sim"),
    pytest.param("experiment", "--sweep", id="experiment-sweep"),
])
def test_help_names_the_options(command, option):
    assert option in llmppo(None, command, "--help").stdout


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
