"""The connection: opening (and refusing what is not a label store), waiting for another process's
lock, migrations, transactions, the per-connection ``trajectories`` view, Arrow batch inserts and
sandboxed user SQL.

DuckDB locks the file per process: one process with a read-write connection keeps every other
process out, readers included, and readers keep a writer out. So every stage opens the store
for as short as it can, and an open that meets another process's lock either stops at once with
``StoreBusyError`` (the default) or retries for a bounded time (``wait_s``, ``waiting``).
"""

from __future__ import annotations

import os
import re
import sys
import time
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Iterator

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq

from labels.store.errors import (
    BadQueryError,
    BadSettingError,
    BadStoreError,
    ReadOnlyQueryError,
    StoreBusyError,
    StoreError,
)
from labels.store.schema import MIGRATIONS, Migration

WAIT_ENV = "LLMPPO_STORE_WAIT"
"""Seconds an open of the store waits while another process holds it, when the opener names no wait of its
own; unset: 0 (stop at once), or what ``waiting`` set. Worker processes inherit it."""
STAGE_WAIT_S = 120.0
"""How long the stages that hold the store only for moments (experiment, retrain) wait for it by default:
several of them on one home take turns; a ``label`` run, which holds it throughout, makes them give up."""
POLL_S = (0.05, 0.5)
"""The first and the longest pause between two tries while waiting (doubling in between)."""

_WAIT_LOGS: list[Callable[[str], None]] = []
"""Where the innermost ``waiting`` says that an open waits (none: stderr)."""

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


RUN_DIR_PREFIX = "run="
"""The trajectories' Hive layout: ``trajectories/run=<run_id>/part-<n>.parquet`` (the ``trajectories`` view reads it)."""
PART_GLOB = "part-*.parquet"
TRAJECTORY_PARTS = f"{RUN_DIR_PREFIX}*/{PART_GLOB}"


def part_name(n: int) -> str:
    """The file name of a run's n-th trajectory part."""
    return f"part-{n:05d}.parquet"


def _now() -> datetime:
    return datetime.now(timezone.utc)


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def env_wait_s(default: float = 0.0) -> float:
    """``LLMPPO_STORE_WAIT`` in seconds, or ``default`` when it is unset or empty."""
    raw = os.environ.get(WAIT_ENV, "").strip()
    if not raw:
        return default
    try:
        seconds = float(raw)
    except ValueError:
        seconds = -1.0
    if not 0 <= seconds < float("inf"):
        raise BadSettingError(f"{WAIT_ENV} must be a number of seconds >= 0, got {raw!r}")
    return seconds


def stage_wait_s() -> float:
    """How long a stage's record of finished work waits for the store: ``LLMPPO_STORE_WAIT`` when set (as every
    other open, ``waiting``: the user's setting wins), else ``STAGE_WAIT_S``."""
    return env_wait_s(STAGE_WAIT_S)


@contextmanager
def waiting(seconds: float = STAGE_WAIT_S, log: Callable[[str], None] | None = None) -> Iterator[float]:
    """Inside it, every open that names no wait of its own waits up to ``seconds`` for another process's
    lock (``LLMPPO_STORE_WAIT``, when set, says how long instead), and so do the worker processes started
    meanwhile (they inherit the variable); ``log`` hears that an open waits. Yields the wait in seconds."""
    seconds = env_wait_s(seconds)
    saved = os.environ.get(WAIT_ENV)
    os.environ[WAIT_ENV] = f"{seconds:g}"
    _WAIT_LOGS.append(log or _stderr)
    try:
        yield seconds
    finally:
        _WAIT_LOGS.pop()
        if saved is None:
            os.environ.pop(WAIT_ENV, None)
        else:
            os.environ[WAIT_ENV] = saved


def _holder(exc: Exception) -> str:
    """`` (PID n)`` of the process DuckDB says holds the lock, when it says."""
    found = re.search(r"\(PID (\d+)\)", str(exc))
    return f" (PID {found[1]})" if found else ""


def _sql_str(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


class StoreConnection:
    """One DuckDB connection to ``labels.duckdb`` (the base of ``LabelStore``)."""

    MIGRATIONS: list[Migration] = MIGRATIONS
    """The migrations this class applies: the label tables'; the pipeline's ``Store`` adds its own."""

    def __init__(self, path: str | Path, read_only: bool = False, sandbox: bool = False,
                 wait_s: float | None = None, log: Callable[[str], None] | None = None) -> None:
        """``wait_s``: how long to wait while another process holds the file (None: ``LLMPPO_STORE_WAIT``,
        else 0); ``log`` hears once that it waits, and for how long at most (None: see ``waiting``)."""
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
        self.con = self._connect_waiting(SANDBOX if sandbox else {}, env_wait_s() if wait_s is None else wait_s,
                                         log or (_WAIT_LOGS[-1] if _WAIT_LOGS else _stderr))
        try:
            self._check_ours()
            if not read_only:
                self.migrate()
        except BaseException:
            self.con.close()
            raise

    def _connect_waiting(self, config: dict, wait_s: float, log: Callable[[str], None]) -> duckdb.DuckDBPyConnection:
        """Connect; while another process holds the file, try again for up to ``wait_s`` seconds."""
        remedy = f"rerun when it has finished, or set {WAIT_ENV}=<seconds> to wait for it"
        first = pause = None
        while True:
            try:
                return self._connect(config)
            except StoreBusyError as exc:
                now = time.monotonic()
                if first is None:
                    first, pause = now, POLL_S[0]
                    if wait_s <= 0:
                        raise StoreBusyError(f"store is busy: another process{_holder(exc)} holds {self.path}; "
                                             f"{remedy}") from None
                    log(f"store is busy: another process{_holder(exc)} holds {self.path}; waiting for it, "
                        f"at most {wait_s:g} s")
                left = wait_s - (now - first)
                if left <= 0:
                    raise StoreBusyError(f"store is busy: another process{_holder(exc)} still held {self.path} "
                                         f"after {wait_s:g} s of waiting; {remedy.replace('for it', 'longer')}") from None
                time.sleep(min(pause, left))
                pause = min(pause * 2, POLL_S[1])

    def _connect(self, config: dict) -> duckdb.DuckDBPyConnection:
        """One try; StoreBusyError when another process holds the file."""
        try:
            return duckdb.connect(str(self.path), read_only=self.read_only, config=config)
        except duckdb.IOException as exc:
            if "lock" in str(exc).lower():
                raise StoreBusyError(str(exc)) from None
            raise StoreError(f"cannot open the label store {self.path}: {exc}") from None
        except duckdb.Error as exc:
            raise BadStoreError(f"{self.path} is not a label store (DuckDB cannot open it: {exc})") from None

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
        current, newest = self.schema_version(), self.MIGRATIONS[-1][0]
        if current > newest:
            raise StoreError(f"{self.path} has schema version {current}, newer than this program's {newest}")
        applied = []
        for version, description, sql in self.MIGRATIONS:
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
        import pyarrow.dataset as ds  # here: it costs 0.3 s to import, and every command (--help too) imports the store

        files = sorted(str(p) for p in Path(trajectories_dir).glob(TRAJECTORY_PARTS))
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
