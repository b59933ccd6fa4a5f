"""The pipeline's own tables beside the label store's: one file, one version sequence, two owners."""

import hashlib
import json

import duckdb
import pytest

from labels.store import LabelStore, StoreError
from labels.store.schema import LABEL_MIGRATIONS, merge_migrations
from pipeline.records import SCHEMA_VERSION, Store
from pipeline.records.schema import PIPELINE_MIGRATIONS, PIPELINE_TABLES

SCHEMA_DIGEST = "1685db07046ff599ce1fc8953197b9e9fc5be5be13db08e532e0fb3424664a8c"
"""sha256 of a fresh store's columns and constraints (JSON of information_schema.columns and duckdb_constraints()),
taken from the single-owner schema before the pipeline's tables left labels/store: the split changed no column.
A new migration changes it on purpose: then take the new digest from the failure (last: version 12, evaluations.label_misses)."""


def schema_digest(path) -> str:
    con = duckdb.connect(str(path), read_only=True)
    try:
        columns = con.execute("SELECT table_name, column_name, data_type, is_nullable, column_default FROM "
                              "information_schema.columns WHERE table_schema = 'main' "
                              "ORDER BY table_name, ordinal_position").fetchall()
        constraints = con.execute("SELECT table_name, constraint_type, constraint_text FROM duckdb_constraints() "
                                  "ORDER BY ALL").fetchall()
    finally:
        con.close()
    return hashlib.sha256(json.dumps([columns, constraints], default=str).encode()).hexdigest()


def test_a_fresh_store_has_both_owners_tables_and_every_version_once(tmp_path):
    with Store(tmp_path / "labels.duckdb") as store:
        versions = [v for (v,) in store.con.execute("SELECT version FROM schema_migrations ORDER BY 1").fetchall()]
        tables = {t for (t,) in store.con.execute("SELECT table_name FROM information_schema.tables").fetchall()}
        assert store.migrate() == []
    assert versions == list(range(1, SCHEMA_VERSION + 1))
    assert set(PIPELINE_TABLES) | {"states", "expert_actions", "teacher_calls"} <= tables
    assert schema_digest(tmp_path / "labels.duckdb") == SCHEMA_DIGEST


def test_a_file_migrated_by_the_label_store_alone_is_refused_with_a_remedy(tmp_path):
    LabelStore(tmp_path / "labels.duckdb").close()
    with pytest.raises(StoreError, match="lacks the pipeline's tables .*runs.*start a new home"):
        Store(tmp_path / "labels.duckdb")


def test_merge_joins_a_versions_parts_in_owner_order():
    merged = dict((v, sql) for v, _, sql in merge_migrations(LABEL_MIGRATIONS, PIPELINE_MIGRATIONS))
    assert sorted(merged) == list(range(1, SCHEMA_VERSION + 1))
    assert merged[1].index("CREATE TABLE states") < merged[1].index("CREATE TABLE runs")
    assert {v for v, _, _ in LABEL_MIGRATIONS} & {v for v, _, _ in PIPELINE_MIGRATIONS} == {1}
