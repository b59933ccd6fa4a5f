"""The pipeline's records in the home's store: runs, evaluations, experiment cells, learning curves, rounds.

``Store`` is the store every stage opens: the label store (labels/store: the label tables, the
connection, transactions, sandboxed SQL) plus the pipeline's own tables (``schema``) and what
the stages record and read back in them (``results``).
"""

from __future__ import annotations

from labels.store import LabelStore, StoreError
from pipeline.records.results import Results
from pipeline.records.schema import MIGRATIONS, PIPELINE_TABLES, SCHEMA_VERSION, Stage


class Store(Results, LabelStore):
    """``labels.duckdb`` with the pipeline's tables: every stage's store.

    :param path: the DuckDB file (created on first writable open, with both owners' tables)
    :param read_only: open without a write lock; writes then fail
    :param sandbox: read-only with DuckDB's external access off, for user SQL
    """

    MIGRATIONS = MIGRATIONS

    def migrate(self) -> list[int]:
        if self.schema_version():  # checked first too: a later pipeline-only migration would fail on the absent tables
            self._check_pipeline_tables()
        applied = super().migrate()
        self._check_pipeline_tables()
        return applied

    def _check_pipeline_tables(self) -> None:
        tables = {r[0] for r in self.con.execute(
            "SELECT table_name FROM information_schema.tables WHERE table_schema = 'main'").fetchall()}
        missing = [t for t in PIPELINE_TABLES if t not in tables]
        if missing:  # a file migrated by the label store alone: its versions are recorded without our parts
            raise StoreError(f"{self.path} lacks the pipeline's tables ({', '.join(missing)}): it was created "
                             "without them; start a new home")


__all__ = ["SCHEMA_VERSION", "Stage", "Store"]
