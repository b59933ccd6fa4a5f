"""The label store: one DuckDB file that owns every table; all of our SQL lives in this package.

Schema changes are numbered migrations applied in a transaction each, recorded in
``schema_migrations``. Labels are keyed by ``(state_key, teacher, prompt_version)`` plus
their own columns; inserts never overwrite (``ON CONFLICT DO NOTHING``), so re-running a
stage is harmless. Batches go in as Arrow tables: row-by-row ``executemany`` costs ~2 ms a
row on this machine, an Arrow insert of 100k rows ~31 ms.

The package's parts: ``schema`` (tables and numbered migrations), ``connection`` (open,
refuse foreign files, migrate, ``transaction()``, the trajectories view, sandboxed user SQL),
``labels_io`` (labels and teacher calls), ``results`` (runs, evaluations, experiments) and
``report_sql`` (the queries the report runs and prints).
"""

from __future__ import annotations

from labels.store.connection import SANDBOX, StoreConnection
from labels.store.errors import BadQueryError, BadStoreError, ReadOnlyQueryError, StoreBusyError, StoreError
from labels.store.labels_io import LabelIO, ShuffledIO, labels_digest
from labels.store.exchange import Results
from labels.store.schema import ACTION_COUNT_COLUMNS, EVALUATION_COLUMNS, MIGRATIONS, SCHEMA_VERSION, TASK_TABLES


class LabelStore(LabelIO, ShuffledIO, Results, StoreConnection):
    """Owns ``labels.duckdb``: schema, migrations, inserts, lookups and read-only SQL.

    :param path: the DuckDB file (created on first writable open)
    :param read_only: open without a write lock; writes then fail
    :param sandbox: read-only with DuckDB's external access off (``SANDBOX``), for user SQL
    """


__all__ = [
    "ACTION_COUNT_COLUMNS", "EVALUATION_COLUMNS", "MIGRATIONS", "SANDBOX", "SCHEMA_VERSION", "TASK_TABLES",
    "BadQueryError", "BadStoreError", "LabelStore", "ReadOnlyQueryError", "StoreBusyError", "StoreError",
    "labels_digest",
]
