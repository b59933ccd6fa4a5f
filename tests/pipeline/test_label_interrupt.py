"""Ctrl-C during ``llmppo label --teacher http``: exit 130, one line, nothing received lost, the rerun asks the rest."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from cli_runner import EntryPoint
from click.testing import CliRunner

from pipeline.records import Store

REPO = Path(__file__).resolve().parents[2]
LINE = re.compile(r"label: interrupted: (\d+) of (\d+) teacher calls stored \((\d+) labels\), every answer received "
                  r"is kept; rerun the same command to ask only the (\d+) left")


def rows(home: Path, sql: str):
    with Store(home / "labels.duckdb", read_only=True) as store:
        return store.query(sql)[1]


def stored_calls(home: Path) -> list[tuple[str, str]]:
    """(caption, task) of every http call stored."""
    return rows(home, "select s.caption, c.task from teacher_calls c join states s using (state_key) "
                      "where c.teacher = 'http:test' order by all")


def labels(home: Path, teacher: str):
    return (rows(home, f"select state_key, action from expert_actions where teacher = '{teacher}' order by all"),
            rows(home, f"select state_key, action, score from critic_scores where teacher = '{teacher}' order by all"))


def test_ctrl_c_keeps_what_arrived_says_so_in_one_line_and_the_rerun_asks_only_the_rest(labelled_copy, teacher_server):
    home = labelled_copy
    total = 2 * rows(home, "select count(*) from states")[0][0]  # expert and critic for every state
    teacher_server.latency_s = 0.1
    env = dict(os.environ, LLMPPO_HOME=str(home), PYTHONPATH=str(REPO), LLMPPO_API_KEY="sk-test")
    p = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "label", "--teacher", "http", "--model", "test",
                          "--base-url", teacher_server.base_url, "--concurrency", "2", "--batch-size", "4"],
                         env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while len(teacher_server.completed) < 12 and time.time() < deadline:
        time.sleep(0.01)
    p.send_signal(signal.SIGINT)
    interrupted_at = time.time()
    out, err = p.communicate(timeout=60)

    assert p.returncode == 130, err
    said = [line for line in err.splitlines() if "interrupted" in line]
    assert len(said) == 1 and err.splitlines()[-1] == said[0] and "Traceback" not in err, err
    found = LINE.fullmatch(said[0])
    assert found, said[0]
    stored, planned, labelled, left = map(int, found.groups())
    assert planned == total and 12 <= stored < total and labelled == stored and left == total - stored
    calls = stored_calls(home)
    assert len(calls) == stored == len(set(calls))  # what the line says is what the store holds
    assert rows(home, "select distinct status from teacher_calls where teacher = 'http:test'") == [("ok",)]
    delivered = {(c["caption"], c["task"]) for c in teacher_server.completed if c["time"] < interrupted_at - 0.1}
    assert delivered <= set(calls)  # every answer that had arrived is stored, not only journaled
    assert not list(home.glob("labels.journal*.jsonl"))  # nothing left for the next run to replay
    assert rows(home, "select status from runs where stage = 'label' order by started_at desc limit 1") == [
        ("interrupted",)]

    teacher_server.latency_s = 0.0
    before = len(teacher_server.requests)
    r = CliRunner().invoke(EntryPoint(), ["label", "--teacher", "http", "--model", "test", "--base-url",
                                          teacher_server.base_url], env={"LLMPPO_HOME": str(home)},
                           catch_exceptions=False)
    assert r.exit_code == 0, r.stderr
    asked = [(q["caption"], q["task"]) for q in teacher_server.requests[before:]]
    assert len(asked) == len(set(asked)) == total - stored and not set(asked) & set(calls)  # only the rest
    assert labels(home, "http:test") == labels(home, "rules")
