"""Several processes on one home: an open of the store waits (bounded) while another process holds it.

DuckDB locks the file per process, so every holder here is a process of its own: a writer keeps
readers out and readers keep a writer out.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from cli_runner import llmppo

from labels.store import StoreBusyError
from labels.store.connection import STAGE_WAIT_S, WAIT_ENV, stage_wait_s, waiting
from labels.store.errors import BadSettingError
from pipeline.records import Store

REPO = Path(__file__).resolve().parents[2]


class Holder:
    """Another process holding ``path`` (read-write, or read-only) until ``release``."""

    def __init__(self, path: Path, read_only: bool = False) -> None:
        code = ("import duckdb, sys; c = duckdb.connect(sys.argv[1], read_only=sys.argv[2] == '1'); "
                "print('ok', flush=True); sys.stdin.readline(); c.close()")
        self.proc = subprocess.Popen([sys.executable, "-c", code, str(path), "1" if read_only else "0"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout.readline().strip() == "ok"

    def release(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.write("\n")
            self.proc.stdin.flush()
            self.proc.wait(timeout=30)

    def release_after(self, seconds: float) -> None:
        threading.Timer(seconds, self.release).start()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.proc.kill()
        self.proc.wait()


@pytest.fixture
def path(tmp_path) -> Path:
    p = tmp_path / "labels.duckdb"
    Store(p).close()
    return p


@pytest.mark.parametrize("holder_reads,we_read", [(False, False), (False, True), (True, False)],
                         ids=["writer-then-writer", "writer-then-reader", "reader-then-writer"])
def test_an_open_waits_for_the_other_process_then_succeeds(path, holder_reads, we_read):
    said = []
    with Holder(path, read_only=holder_reads) as holder:
        holder.release_after(0.8)
        started = time.monotonic()
        with Store(path, read_only=we_read, wait_s=30, log=said.append) as store:
            assert store.schema_version() > 0
        waited = time.monotonic() - started
    assert 0.7 < waited < 10, waited
    assert len(said) == 1 and said[0].startswith("store is busy: another process (PID ") and \
        said[0].endswith("; waiting for it, at most 30 s"), said


def test_the_wait_is_bounded_and_no_wait_refuses_at_once(path, monkeypatch):
    monkeypatch.delenv(WAIT_ENV, raising=False)
    with Holder(path):
        started = time.monotonic()
        with pytest.raises(StoreBusyError) as bounded:
            Store(path, wait_s=0.6, log=lambda m: None)
        waited = time.monotonic() - started
        started = time.monotonic()
        with pytest.raises(StoreBusyError) as at_once:
            Store(path, read_only=True)  # names no wait; LLMPPO_STORE_WAIT unset: none
        refused_in = time.monotonic() - started
    assert 0.6 <= waited < 5, waited
    assert f"still held {path} after 0.6 s of waiting; rerun when it has finished, or set {WAIT_ENV}=<seconds> " \
           "to wait longer" in str(bounded.value)
    assert refused_in < 0.5, refused_in
    assert str(at_once.value).startswith("store is busy: another process (PID ")
    assert str(at_once.value).endswith(f"holds {path}; rerun when it has finished, or set {WAIT_ENV}=<seconds> "
                                       "to wait for it")


def test_waiting_is_the_default_inside_and_reaches_workers_through_the_environment(path, monkeypatch):
    monkeypatch.delenv(WAIT_ENV, raising=False)
    said = []
    with Holder(path) as holder:
        with waiting(20, said.append) as seconds:
            assert seconds == 20 and os.environ[WAIT_ENV] == "20"  # what a spawned worker inherits
            holder.release_after(0.5)
            Store(path).close()  # names no wait of its own: waits as `waiting` says
    assert WAIT_ENV not in os.environ
    assert said and "at most 20 s" in said[0]
    monkeypatch.setenv(WAIT_ENV, "3.5")  # the user's setting wins over a stage's default
    with waiting(120) as seconds:
        assert seconds == 3.5
    assert os.environ[WAIT_ENV] == "3.5"
    monkeypatch.setenv(WAIT_ENV, "soon")
    with pytest.raises(BadSettingError, match=f"{WAIT_ENV} must be a number of seconds >= 0, got 'soon'"):
        Store(path)


def test_a_stage_waits_as_long_as_the_user_says(monkeypatch):
    monkeypatch.delenv(WAIT_ENV, raising=False)
    assert stage_wait_s() == STAGE_WAIT_S
    monkeypatch.setenv(WAIT_ENV, "900")  # an hour-long protocol beside `make readme`: its records wait 900 s
    assert stage_wait_s() == 900
    with waiting(STAGE_WAIT_S):
        assert stage_wait_s() == 900


def test_a_bad_wait_setting_is_bad_input(path, monkeypatch):
    monkeypatch.setenv(WAIT_ENV, "-1")
    r = llmppo(path.parent, "sql", "select 1")
    assert r.exit_code == 2 and r.stderr.startswith(f"error: {WAIT_ENV} must be a number"), r.stderr


@pytest.mark.slow  # three experiment processes at once: 18 s on 2 idle cores, up to a minute on busy ones
def test_experiments_started_together_on_one_home_all_finish(labelled_copy):
    home = labelled_copy
    env = dict(os.environ, MPLCONFIGDIR=str(home / "mpl"), PYTHONPATH=str(REPO))
    env.pop(WAIT_ENV, None)
    names = ["one", "two", "three"]
    procs = {name: subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", "experiment", "--home", str(home), "--name", name, "-m", "il",
         "--seeds", "0", "--timesteps", "64", "--eval-episodes", "1", "--curve-episodes", "1", "--jobs", "1",
         "--env", "highway-fast-v0"], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env, cwd=REPO)
        for name in names}
    errs = {name: p.communicate(timeout=600)[1] for name, p in procs.items()}
    assert all(p.returncode == 0 for p in procs.values()), {n: (p.returncode, errs[n][-2000:]) for n, p in procs.items()}
    with Store(home / "labels.duckdb", read_only=True) as store:
        cells = store.query("select experiment, cell from experiment_cells order by 1, 2")[1]
        runs = store.query("select count(*) from runs where stage = 'experiment' and status = 'ok'")[1]
    assert cells == sorted((n, "il-s0") for n in names)
    assert runs == [(3,)]
