"""The label store: the label tables of one DuckDB file, its connection, transactions and sandboxed SQL.

Schema changes are numbered migrations applied in a transaction each, recorded in
``schema_migrations``. Labels are keyed by ``(state_key, teacher, prompt_version)`` plus
their own columns; inserts never overwrite (``ON CONFLICT DO NOTHING``), so re-running a
stage is harmless. Batches go in as Arrow tables: row-by-row ``executemany`` costs ~2 ms a
row on this machine, an Arrow insert of 100k rows ~31 ms.

The package's parts: ``schema`` (the label tables and the migrations' merge), ``connection``
(open, wait for or refuse a busy file, refuse foreign files, migrate, ``transaction()``, the
trajectories view, sandboxed user SQL) and ``labels_io`` (labels and teacher calls). The
pipeline's own tables (runs, evaluations, experiments, rounds) and their SQL live in
pipeline/records and pipeline/report: this package knows nothing of them.
"""

from __future__ import annotations

from labels.store.connection import SANDBOX, StoreConnection, waiting
from labels.store.errors import BadQueryError, BadStoreError, ReadOnlyQueryError, StoreBusyError, StoreError
from labels.store.labels_io import LabelIO, ShuffledIO, labels_digest
from labels.store.schema import TASK_TABLES


class LabelStore(LabelIO, ShuffledIO, StoreConnection):
    """Owns the label tables of ``labels.duckdb``: schema, migrations, inserts, lookups and read-only SQL.

    :param path: the DuckDB file (created on first writable open)
    :param read_only: open without a write lock; writes then fail
    :param sandbox: read-only with DuckDB's external access off (``SANDBOX``), for user SQL
    """


__all__ = [
    "SANDBOX", "TASK_TABLES", "BadQueryError", "BadStoreError", "LabelStore", "ReadOnlyQueryError", "StoreBusyError",
    "StoreError", "labels_digest", "waiting",
]
