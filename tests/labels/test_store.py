import subprocess
import sys
import time

import pytest

from labels.store import LabelStore, ReadOnlyQueryError, StoreBusyError, StoreError
from labels.store.schema import MIGRATIONS
from labels.teachers.base import AnswerError, LabelRequest, TeacherAnswer


def answers(keys, task="expert", value=1, ok=True):
    if task == "critic" and value == 1:
        value = [0.1, 0.2, 0.3, 0.4, 0.5]
    return [TeacherAnswer(LabelRequest(k, f"caption {k}", task), ok=ok, value=value if ok else None,
                          prompt=f"caption {k}", response="{}", error=None if ok else "boom", prompt_version="p1")
            for k in keys]


def test_fresh_label_store_has_the_label_tables_only(tmp_path):
    with LabelStore(tmp_path / "s.duckdb") as store:
        assert store.schema_version() == MIGRATIONS[-1][0]
        names = {r[0] for r in store.con.execute("SELECT table_name FROM information_schema.tables").fetchall()}
    assert names == {"states", "expert_actions", "critic_scores", "teacher_calls", "suggestions", "action_similarity",
                     "preferences", "sentence_embeddings", "schema_migrations"}


def test_reopen_applies_nothing(tmp_path):
    with LabelStore(tmp_path / "s.duckdb") as s:
        assert s.migrate() == []
    with LabelStore(tmp_path / "s.duckdb") as s:
        assert s.migrate() == []
        assert s.con.execute("SELECT count(*) FROM schema_migrations").fetchall()[0][0] == len(MIGRATIONS)


def test_newer_schema_is_refused(tmp_path):
    with LabelStore(tmp_path / "s.duckdb") as s:
        s.con.execute("INSERT INTO schema_migrations VALUES (999, 'future', now())")
    with pytest.raises(StoreError, match="newer"):
        LabelStore(tmp_path / "s.duckdb")


def test_upserts_are_idempotent(store):
    store.add_states([("a", "cap", "caption a", {"x": 1}), ("b", "cap", "caption b", {})])
    store.add_states([("a", "cap", "changed", {})])
    assert store.con.execute("SELECT caption FROM states WHERE state_key = 'a'").fetchall()[0][0] == "caption a"
    store.add_answers("rules", "rules", answers(["a", "b"]) + answers(["a"], "critic"))
    store.add_answers("rules", "rules", answers(["a", "b"], value=3))
    assert store.load_expert("rules", "p1") == {"a": 1, "b": 1}  # first answer kept
    assert list(store.load_critic("rules", "p1")["a"]) == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])
    assert store.teacher_call_count() == 5  # every call is recorded, answered or not
    assert store.load_expert("rules", "p2") == {}


def test_failed_answers_are_calls_not_labels(store):
    store.add_answers("rules", "rules", answers(["a"], ok=False))
    assert store.load_expert("rules", "p1") == {}
    row = store.con.execute("SELECT status, error, attempts FROM teacher_calls").fetchall()[0]
    assert row == ("failed", "boom", 1)


def test_bad_batch_is_rolled_back_whole(store):
    bad = answers(["a"]) + answers(["b"], value=9)  # not one of the five actions
    with pytest.raises(AnswerError):
        store.add_answers("rules", "rules", bad)
    assert store.teacher_call_count() == 0 and store.load_expert("rules", "p1") == {}


def test_read_only_query(tmp_path):
    with LabelStore(tmp_path / "s.duckdb") as s:
        s.add_states([("a", "cap", "caption a", {})])
    with LabelStore(tmp_path / "s.duckdb", read_only=True) as s:
        assert s.query("select count(*) as n from states") == (["n"], [(1,)])
        for q in ["drop table states", "delete from states", "insert into states values (1)",
                  "copy states to '/tmp/x.csv'", "select 1; drop table states", "attach 'x.db'"]:
            with pytest.raises(ReadOnlyQueryError):
                s.query(q)
        assert s.query("select count(*) from states")[1] == [(1,)]


def test_read_only_needs_a_store(tmp_path):
    with pytest.raises(StoreError, match="run `llmppo rollout` and `llmppo label` first"):
        LabelStore(tmp_path / "missing.duckdb", read_only=True)


def test_second_writer_gets_store_is_busy(tmp_path):
    path = tmp_path / "s.duckdb"
    LabelStore(path).close()
    holder = subprocess.Popen(
        [sys.executable, "-c", f"import duckdb, time; c = duckdb.connect({str(path)!r}); print('ok', flush=True); time.sleep(30)"],
        stdout=subprocess.PIPE,
    )
    try:
        assert holder.stdout.readline().strip() == b"ok"
        with pytest.raises(StoreBusyError, match="store is busy"):
            LabelStore(path)
    finally:
        holder.kill()
        holder.wait()
    time.sleep(0.1)
    LabelStore(path).close()  # free again once the holder is gone
