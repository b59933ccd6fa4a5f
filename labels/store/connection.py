"""The connection: opening (and refusing what is not a label store), migrations, transactions,
the per-connection ``trajectories`` view, Arrow batch inserts and sandboxed user SQL."""

from __future__ import annotations

from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path

import duckdb
import pyarrow as pa

from labels.store.errors import BadQueryError, BadStoreError, ReadOnlyQueryError, StoreBusyError, StoreError
from labels.store.schema import MIGRATIONS, SCHEMA_VERSION

SANDBOX = {
    "enable_external_access": False,  # no file, URL or database beyond this one: not read, not written
    "autoinstall_known_extensions": False,
    "autoload_known_extensions": False,
    "allow_community_extensions": False,
    "lock_configuration": True,  # and no statement can turn any of it back on
}
"""DuckDB's own protections for user SQL (``llmppo sql``): a statement filter can be walked
around; the engine's switches cannot. Trajectories reach such a connection as an
Arrow dataset that Python scans, so DuckDB needs no file access for them."""


def _now() -> datetime:
    return datetime.now(timezone.utc)


def _sql_str(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


class StoreConnection:
    """One DuckDB connection to ``labels.duckdb`` (the base of ``LabelStore``)."""

    def __init__(self, path: str | Path, read_only: bool = False, sandbox: bool = False) -> None:
        self.path = Path(path)
        self.read_only = read_only = read_only or sandbox
        self._columns: dict[str, list[str]] = {}
        if self.path.is_dir():
            raise BadStoreError(f"{self.path} is a folder, not a label store")
        if read_only and not self.path.exists():
            raise BadStoreError(f"no label store at {self.path}; run `llmppo rollout` and `llmppo label` first")
        if not read_only:
            if self.path.parent.exists() and not self.path.parent.is_dir():
                raise BadStoreError(f"the home {self.path.parent} is a file, not a folder")
            self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.con = duckdb.connect(str(self.path), read_only=read_only, config=SANDBOX if sandbox else {})
        except duckdb.IOException as exc:
            if "lock" in str(exc).lower():
                raise StoreBusyError(
                    f"store is busy: another process holds {self.path} (wait for it to finish)"
                ) from None
            raise StoreError(f"cannot open the label store {self.path}: {exc}") from None
            raise BadStoreError(f"{self.path} is not a label store (DuckDB cannot open it: {exc})") from None
        except duckdb.Error as exc:
            raise BadStoreError(f"{self.path} is not a label store (DuckDB cannot open it: {exc})") from None
        try:
            self._check_ours()
            if not read_only:
                self.migrate()
        except BaseException:
            self.con.close()
            raise

    def _check_ours(self) -> None:
        """Refuse another program's DuckDB file: never migrate someone else's database."""
        tables = {r[0] for r in self.con.execute(
            "SELECT table_name FROM information_schema.tables WHERE table_schema = 'main'").fetchall()}
        if tables and "schema_migrations" not in tables:
            shown = ", ".join(sorted(tables)[:5]) + (", ..." if len(tables) > 5 else "")
            raise BadStoreError(f"{self.path} is a DuckDB file of another program (tables: {shown}), not a label "
                                "store; it was left as it is")

    def close(self) -> None:
        self.con.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextmanager
    def transaction(self):
        """``with store.transaction():`` commits on success and rolls back on any error."""
        self.con.execute("BEGIN TRANSACTION")
        try:
            yield self.con
        except BaseException:
            self.con.execute("ROLLBACK")
            raise
        self.con.execute("COMMIT")

    def schema_version(self) -> int:
        exists = self.con.execute(
            "SELECT count(*) FROM information_schema.tables WHERE table_name = 'schema_migrations'"
        ).fetchall()[0][0]
        if not exists:
            return 0
        return self.con.execute("SELECT coalesce(max(version), 0) FROM schema_migrations").fetchall()[0][0]

    def migrate(self) -> list[int]:
        """Apply the migrations this file lacks, each in its own transaction."""
        self.con.execute(
            "CREATE TABLE IF NOT EXISTS schema_migrations ("
            "version INTEGER PRIMARY KEY, description VARCHAR, applied_at TIMESTAMPTZ)"
        )
        current = self.schema_version()
        if current > SCHEMA_VERSION:
            raise StoreError(
                f"{self.path} has schema version {current}, newer than this program's {SCHEMA_VERSION}"
            )
        applied = []
        for version, description, sql in MIGRATIONS:
            if version <= current:
                continue
            with self.transaction():
                self.con.execute(sql)
                self.con.execute(
                    "INSERT INTO schema_migrations VALUES (?, ?, ?)", [version, description, _now()]
                )
            applied.append(version)
        return applied

    def attach_trajectories(self, trajectories_dir: Path) -> bool:
        """Make ``trajectories`` this home's Parquet parts, for this connection only; False if there are none.

        Resolved at open time and never stored in the file, so a moved or copied home reads
        its own files. The parts are an Arrow dataset that Python scans: a
        sandboxed connection reads them without any file access of DuckDB's own.
        """
        import pyarrow.dataset as ds
        import pyarrow.parquet as pq

        files = sorted(str(p) for p in Path(trajectories_dir).glob("run=*/part-*.parquet"))
        if not files:
            return False
        try:
            found = ds.dataset(files, format="parquet", partitioning="hive", partition_base_dir=str(trajectories_dir))
            # parts written by different versions may differ in columns: the view has them all (NULL where absent)
            schema = pa.unify_schemas([found.schema, *(pq.read_schema(f).remove_metadata() for f in files)],
                                      promote_options="permissive")
            dataset = ds.dataset(files, schema=schema, format="parquet", partitioning="hive",
                                 partition_base_dir=str(trajectories_dir))
        except (pa.ArrowException, OSError) as exc:
            raise BadStoreError(f"cannot read the trajectories under {trajectories_dir}: {exc}") from None
        self.con.register("trajectories", dataset)
        return True

    def _insert(self, table: str, rows: list[tuple], on_conflict: bool = True) -> None:
        if not rows:
            return
        if table not in self._columns:
            self._columns[table] = [c[0] for c in self.con.execute(f"DESCRIBE {table}").fetchall()]
        names = self._columns[table]
        tbl = pa.Table.from_pylist([dict(zip(names, r)) for r in rows])
        self.con.register("_batch", tbl)
        try:
            cols = ", ".join(names)
            suffix = " ON CONFLICT DO NOTHING" if on_conflict else ""
            self.con.execute(f"INSERT INTO {table} ({cols}) SELECT {cols} FROM _batch{suffix}")
        finally:
            self.con.unregister("_batch")

    def query(self, sql: str) -> tuple[list[str], list[tuple]]:
        """Run one read-only statement; anything that would write raises ReadOnlyQueryError."""
        stripped = sql.strip().rstrip(";").strip()
        if not stripped:
            raise ReadOnlyQueryError("empty query")
        try:
            statements = self.con.extract_statements(stripped)
        except duckdb.Error as exc:
            raise BadQueryError("SQL error: " + " ".join(str(exc).split())) from None
        if len(statements) != 1:
            raise ReadOnlyQueryError("give exactly one SQL statement")
        kind = statements[0].type
        # DESCRIBE, SHOW and SUMMARIZE parse as SELECT; everything else (COPY, SET, ATTACH...) is refused
        if kind not in (duckdb.StatementType.SELECT, duckdb.StatementType.EXPLAIN):
            raise ReadOnlyQueryError(f"the label store is read-only here: {kind.name} statements are refused")
        try:
            cur = self.con.execute(stripped)
        except duckdb.PermissionException as exc:
            raise ReadOnlyQueryError("the query may not touch files, URLs, other databases or extensions: "
                                     + " ".join(str(exc).split())) from None
        except duckdb.Error as exc:
            msg = " ".join(str(exc).split())  # one line, whatever DuckDB's layout
            if "read-only" in msg or "read only" in msg:
                raise ReadOnlyQueryError(f"the label store is read-only here: {msg}") from None
            raise BadQueryError(f"SQL error: {msg}") from None
        names = [d[0] for d in cur.description] if cur.description else []
        return names, cur.fetchall()
