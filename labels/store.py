"""The label store: one DuckDB file that owns every table, and the only module with SQL.

Schema changes are numbered migrations applied in a transaction each, recorded in
``schema_migrations``. Labels are keyed by ``(state_key, teacher, prompt_version)`` plus
their own columns; inserts never overwrite (``ON CONFLICT DO NOTHING``), so re-running a
stage is harmless. Batches go in as Arrow tables: row-by-row ``executemany`` costs ~2 ms a
row on this machine, an Arrow insert of 100k rows ~31 ms.
"""

from __future__ import annotations

import hashlib
import json
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterable, Sequence

import duckdb
import numpy as np
import pyarrow as pa

from labels.teacher import TeacherAnswer, validate
from labels.vocab import ACTION_NAMES

MIGRATIONS: list[tuple[int, str, str]] = [
    (
        1,
        "pipeline tables: states, expert and critic labels, teacher calls, runs, evaluations",
        """
        CREATE TABLE states (
            state_key VARCHAR PRIMARY KEY,
            captioner VARCHAR NOT NULL,
            caption VARCHAR NOT NULL,
            features JSON,
            first_seen TIMESTAMPTZ NOT NULL
        );
        CREATE TABLE expert_actions (
            state_key VARCHAR NOT NULL,
            teacher VARCHAR NOT NULL,
            prompt_version VARCHAR NOT NULL,
            action TINYINT NOT NULL CHECK (action BETWEEN 0 AND 4),
            action_name VARCHAR NOT NULL,
            created_at TIMESTAMPTZ NOT NULL,
            PRIMARY KEY (state_key, teacher, prompt_version)
        );
        CREATE TABLE critic_scores (
            state_key VARCHAR NOT NULL,
            teacher VARCHAR NOT NULL,
            prompt_version VARCHAR NOT NULL,
            action TINYINT NOT NULL CHECK (action BETWEEN 0 AND 4),
            score DOUBLE NOT NULL CHECK (score BETWEEN -1 AND 1),
            created_at TIMESTAMPTZ NOT NULL,
            PRIMARY KEY (state_key, teacher, prompt_version, action)
        );
        CREATE TABLE teacher_calls (
            call_id VARCHAR PRIMARY KEY,
            state_key VARCHAR NOT NULL,
            task VARCHAR NOT NULL,
            teacher VARCHAR NOT NULL,
            model VARCHAR,
            prompt_version VARCHAR NOT NULL,
            prompt VARCHAR,
            response VARCHAR,
            status VARCHAR NOT NULL CHECK (status IN ('ok', 'failed')),
            error VARCHAR,
            attempts INTEGER NOT NULL,
            latency_ms DOUBLE,
            prompt_tokens INTEGER,
            completion_tokens INTEGER,
            created_at TIMESTAMPTZ NOT NULL
        );
        CREATE TABLE runs (
            run_id VARCHAR NOT NULL,
            stage VARCHAR NOT NULL,
            config JSON,
            started_at TIMESTAMPTZ NOT NULL,
            finished_at TIMESTAMPTZ,
            status VARCHAR NOT NULL,
            teacher_calls INTEGER NOT NULL DEFAULT 0
        );
        CREATE TABLE evaluations (
            run_id VARCHAR NOT NULL,
            policy VARCHAR NOT NULL,
            episode INTEGER NOT NULL,
            seed BIGINT NOT NULL,
            survival_steps INTEGER NOT NULL,
            crashed BOOLEAN NOT NULL,
            mean_speed DOUBLE NOT NULL,
            total_reward DOUBLE NOT NULL,
            env_id VARCHAR NOT NULL,
            max_steps INTEGER NOT NULL,
            created_at TIMESTAMPTZ NOT NULL,
            PRIMARY KEY (run_id, policy, episode)
        );
        """,
    ),
    (
        2,
        "PRLL tables: suggestions, action similarity, preference verdicts, sentence embeddings",
        """
        CREATE TABLE suggestions (
            state_key VARCHAR NOT NULL,
            teacher VARCHAR NOT NULL,
            prompt_version VARCHAR NOT NULL,
            rank TINYINT NOT NULL,
            text VARCHAR NOT NULL,
            created_at TIMESTAMPTZ NOT NULL,
            PRIMARY KEY (state_key, teacher, prompt_version, rank)
        );
        CREATE TABLE action_similarity (
            state_key VARCHAR NOT NULL,
            teacher VARCHAR NOT NULL,
            prompt_version VARCHAR NOT NULL,
            action TINYINT NOT NULL CHECK (action BETWEEN 0 AND 4),
            similarity DOUBLE NOT NULL,
            encoder VARCHAR NOT NULL,
            created_at TIMESTAMPTZ NOT NULL,
            PRIMARY KEY (state_key, teacher, prompt_version, action)
        );
        CREATE TABLE preferences (
            state_key VARCHAR NOT NULL,
            teacher VARCHAR NOT NULL,
            prompt_version VARCHAR NOT NULL,
            preference VARCHAR NOT NULL,
            action TINYINT NOT NULL CHECK (action BETWEEN 0 AND 4),
            verdict BOOLEAN NOT NULL,
            created_at TIMESTAMPTZ NOT NULL,
            PRIMARY KEY (state_key, teacher, prompt_version, preference, action)
        );
        CREATE TABLE sentence_embeddings (
            encoder VARCHAR NOT NULL,
            text VARCHAR NOT NULL,
            embedding FLOAT[] NOT NULL,
            created_at TIMESTAMPTZ NOT NULL,
            PRIMARY KEY (encoder, text)
        );
        """,
    ),
    (
        3,
        "Experiments: one row per grid cell, and its learning curve",
        """
        CREATE TABLE experiment_cells (
            experiment VARCHAR NOT NULL,
            cell VARCHAR NOT NULL,
            method VARCHAR NOT NULL,
            seed INTEGER NOT NULL,
            setting VARCHAR,
            value DOUBLE,
            model VARCHAR NOT NULL,
            model_sha256 VARCHAR NOT NULL,
            eval_run_id VARCHAR NOT NULL,
            env_id VARCHAR NOT NULL,
            timesteps INTEGER NOT NULL,
            teacher VARCHAR,
            config JSON NOT NULL,
            train_seconds DOUBLE,
            finished_at TIMESTAMPTZ NOT NULL,
            PRIMARY KEY (experiment, cell)
        );
        CREATE TABLE learning_curves (
            experiment VARCHAR NOT NULL,
            cell VARCHAR NOT NULL,
            model_sha256 VARCHAR NOT NULL,
            timesteps INTEGER NOT NULL,
            episodes INTEGER NOT NULL,
            sr DOUBLE NOT NULL,
            ss_mean DOUBLE NOT NULL,
            ss_min INTEGER NOT NULL,
            mean_speed DOUBLE NOT NULL,
            created_at TIMESTAMPTZ NOT NULL,
            PRIMARY KEY (experiment, cell, timesteps)
        );
        """,
    ),
]

ACTION_COUNT_COLUMNS = tuple(f"n_{name.lower()}" for name in ACTION_NAMES)
"""``evaluations``: how often each of the five actions was taken in the episode."""
MIGRATIONS.append((
    4,
    "Ungameable evaluation: distance travelled and the action mix per episode; env return on curve points",
    "ALTER TABLE evaluations ADD COLUMN distance DOUBLE;\n"
    + "".join(f"ALTER TABLE evaluations ADD COLUMN {c} INTEGER;\n" for c in ACTION_COUNT_COLUMNS)
    + "ALTER TABLE learning_curves ADD COLUMN mean_return DOUBLE;\n",
))
MIGRATIONS.append((
    5,
    "Teacher calls: the structured-output mode each was sent with, and a failed call's reason",
    "ALTER TABLE teacher_calls ADD COLUMN structured VARCHAR;\n"
    "ALTER TABLE teacher_calls ADD COLUMN reason VARCHAR;\n",
))

MIGRATIONS.append((
    6,
    "The trajectories view is registered per connection (a stored view kept the home's absolute path)",
    "DROP VIEW IF EXISTS trajectories;\n",
))

SCHEMA_VERSION = MIGRATIONS[-1][0]
EVALUATION_COLUMNS = ("run_id", "policy", "episode", "seed", "survival_steps", "crashed", "mean_speed", "total_reward",
                      "env_id", "max_steps", "distance") + ACTION_COUNT_COLUMNS
TASK_TABLES = {"expert": "expert_actions", "critic": "critic_scores", "suggest": "suggestions", "prefer": "preferences"}


class StoreError(Exception):
    """A problem with the label store that the user can act on."""


class StoreBusyError(StoreError):
    """Another process holds the store file."""


class ReadOnlyQueryError(StoreError):
    """A statement given to ``LabelStore.query`` would write."""


class BadQueryError(StoreError):
    """User SQL that DuckDB rejects (a syntax or catalog error): bad input, exit 2."""


class BadStoreError(StoreError):
    """No store, or a file that is not a label store (bad input: the CLI exits 2)."""


SANDBOX = {
    "enable_external_access": False,  # no file, URL or database beyond this one: not read, not written
    "autoinstall_known_extensions": False,
    "autoload_known_extensions": False,
    "allow_community_extensions": False,
    "lock_configuration": True,  # and no statement can turn any of it back on
}
"""DuckDB's own protections for user SQL (``llmppo sql``): a statement filter can be walked
around (issue 12); the engine's switches cannot. Trajectories reach such a connection as an
Arrow dataset that Python scans, so DuckDB needs no file access for them."""


def _now() -> datetime:
    return datetime.now(timezone.utc)


def _sql_str(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


class LabelStore:
    """Owns ``labels.duckdb``: schema, migrations, inserts, lookups and read-only SQL.

    :param path: the DuckDB file (created on first writable open)
    :param read_only: open without a write lock; writes then fail
    :param sandbox: read-only with DuckDB's external access off (``SANDBOX``), for user SQL
    """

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

    # ------------------------------------------------------------ lifecycle
    def close(self) -> None:
        self.con.close()

    def __enter__(self) -> "LabelStore":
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
            self.con.execute("BEGIN TRANSACTION")
            try:
                self.con.execute(sql)
                self.con.execute(
                    "INSERT INTO schema_migrations VALUES (?, ?, ?)", [version, description, _now()]
                )
                self.con.execute("COMMIT")
            except Exception:
                self.con.execute("ROLLBACK")
                raise
            applied.append(version)
        return applied

    # ------------------------------------------------------------ trajectories
    def attach_trajectories(self, trajectories_dir: Path) -> bool:
        """Make ``trajectories`` this home's Parquet parts, for this connection only; False if there are none.

        Resolved at open time and never stored in the file, so a moved or copied home reads
        its own files (issue 12). The parts are an Arrow dataset that Python scans: a
        sandboxed connection reads them without any file access of DuckDB's own.
        """
        import pyarrow.dataset as ds

        files = sorted(str(p) for p in Path(trajectories_dir).glob("run=*/part-*.parquet"))
        if not files:
            return False
        try:
            dataset = ds.dataset(files, format="parquet", partitioning="hive", partition_base_dir=str(trajectories_dir))
        except (pa.ArrowException, OSError) as exc:
            raise BadStoreError(f"cannot read the trajectories under {trajectories_dir}: {exc}") from None
        self.con.register("trajectories", dataset)
        return True

    def pending_states(
        self, tasks: Sequence[str], teacher: str, prompt_version: str, retry_failed: bool = False,
        call_task: str | None = None, preference: str | None = None,
    ) -> list[tuple[str, np.ndarray]]:
        """Distinct state keys in ``trajectories`` that lack a label of any of ``tasks``.

        Returns one observation per key (the earliest step seen) so the caller can caption
        it. Keys whose call for ``call_task`` (default: the one task) failed are skipped
        unless ``retry_failed``; once the failure is recorded, only --retry-failed asks again.
        """
        call_task = call_task or tasks[0]
        pref = f" AND preference = {_sql_str(preference)}" if preference else ""
        missing = " OR ".join(
            f"t.state_key NOT IN (SELECT state_key FROM {TASK_TABLES[t]} WHERE teacher = $teacher "
            f"AND prompt_version = $pv{pref if t == 'prefer' else ''})"
            for t in tasks
        )
        failed_filter = (
            ""
            if retry_failed
            else f"""AND t.state_key NOT IN (
                SELECT state_key FROM teacher_calls
                WHERE task = {_sql_str(call_task)} AND teacher = $teacher AND prompt_version = $pv
                  AND status = 'failed'
                  AND state_key NOT IN (SELECT state_key FROM teacher_calls
                                        WHERE task = {_sql_str(call_task)} AND teacher = $teacher
                                          AND prompt_version = $pv AND status = 'ok'))"""
        )
        rows = self.con.execute(
            f"""
            SELECT t.state_key, arg_min(t.obs, (t.run_id, t.episode, t.step)) AS obs
            FROM trajectories t
            WHERE ({missing})
            {failed_filter}
            GROUP BY t.state_key
            ORDER BY t.state_key
            """,
            {"teacher": teacher, "pv": prompt_version},
        ).fetchall()
        return [(key, np.asarray(obs, dtype=np.float32)) for key, obs in rows]

    def distinct_trajectory_keys(self) -> int:
        return self.con.execute("SELECT count(DISTINCT state_key) FROM trajectories").fetchall()[0][0]

    # ------------------------------------------------------------ writes
    def add_states(self, rows: Sequence[tuple[str, str, str, dict]]) -> None:
        """Insert (state_key, captioner, caption, features) rows; existing keys are kept."""
        if not rows:
            return
        now = _now()
        tbl = pa.table(
            {
                "state_key": [r[0] for r in rows],
                "captioner": [r[1] for r in rows],
                "caption": [r[2] for r in rows],
                "features": [json.dumps(r[3], sort_keys=True) for r in rows],
                "first_seen": pa.array([now] * len(rows), pa.timestamp("us", tz="UTC")),
            }
        )
        self.con.register("_new_states", tbl)
        try:
            self.con.execute(
                "INSERT INTO states SELECT state_key, captioner, caption, features::JSON, first_seen "
                "FROM _new_states ON CONFLICT DO NOTHING"
            )
        finally:
            self.con.unregister("_new_states")

    def add_answers(self, teacher: str, model: str, answers: Sequence[TeacherAnswer]) -> dict:
        """Store one batch atomically: one ``teacher_calls`` row per call, valid answers as labels.

        Answers marked ok are validated again here (``AnswerError``) before anything is written,
        so a teacher bug cannot put a half batch or an impossible label in the store. Calls are
        keyed by ``call_id``, so storing the same answers twice (a journal replay) is harmless.
        A joint call's answers share one call row (task ``joint``).
        """
        for a in answers:
            if a.ok:
                validate(a.request.task, a.value)
        now = _now()
        calls: dict[str, tuple] = {}
        experts, critics, suggestions, verdicts = [], [], [], []
        for a in answers:
            key, task, pv = a.request.state_key, a.request.task, a.prompt_version
            if a.call_id not in calls:
                calls[a.call_id] = (
                    a.call_id, key, a.wire_task or task, teacher, model, pv, a.prompt, a.response,
                    "ok" if a.ok else "failed", a.error, a.attempts, a.latency_ms, a.prompt_tokens,
                    a.completion_tokens, now, a.structured, None if a.ok else a.reason)
            if not a.ok:
                continue
            if task == "expert":
                experts.append((key, teacher, pv, int(a.value), ACTION_NAMES[int(a.value)], now))
            elif task == "critic":
                critics.extend((key, teacher, pv, i, float(s), now) for i, s in enumerate(a.value))
            elif task == "suggest":
                suggestions.extend((key, teacher, pv, i, text, now) for i, text in enumerate(a.value))
            elif task == "prefer":
                verdicts.extend((key, teacher, pv, a.request.preference, i, bool(v), now) for i, v in enumerate(a.value))
        self.con.execute("BEGIN TRANSACTION")
        try:
            self._insert("teacher_calls", list(calls.values()))
            self._insert("expert_actions", experts)
            self._insert("critic_scores", critics)
            self._insert("suggestions", suggestions)
            self._insert("preferences", verdicts)
            self.con.execute("COMMIT")
        except Exception:
            self.con.execute("ROLLBACK")
            raise
        return {"calls": len(calls), "failed": sum(1 for c in calls.values() if c[8] == "failed"),
                "answers": len(answers), "labelled": sum(a.ok for a in answers)}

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

    def abandon_stale_runs(self, stage: str) -> int:
        """Mark ``running`` rows of ``stage`` as ``abandoned``; the number marked.

        Call it holding the write lock for the whole run (the label stage does): no other
        process can be running the stage then, so such a row is a killed run's.
        """
        n = self.con.execute("SELECT count(*) FROM runs WHERE stage = ? AND status = 'running'", [stage]).fetchall()[0][0]
        if n:
            self.con.execute("UPDATE runs SET status = 'abandoned' WHERE stage = ? AND status = 'running'", [stage])
        return n

    def last_failures(self, teacher: str, items: Sequence[tuple[str, str, str]]) -> dict[tuple[str, str, str], tuple]:
        """For each (task, prompt_version, state_key) with a failed call: its latest (reason, error)."""
        if not items:
            return {}
        tbl = pa.table({"task": [i[0] for i in items], "prompt_version": [i[1] for i in items],
                        "state_key": [i[2] for i in items]})
        self.con.register("_items", tbl)
        try:
            rows = self.con.execute(
                "SELECT c.task, c.prompt_version, c.state_key, arg_max(c.reason, c.created_at), "
                "arg_max(c.error, c.created_at) FROM teacher_calls c JOIN (SELECT DISTINCT * FROM _items) "
                "USING (task, prompt_version, state_key) WHERE c.teacher = ? AND c.status = 'failed' GROUP BY ALL",
                [teacher],
            ).fetchall()
        finally:
            self.con.unregister("_items")
        return {(t, pv, k): (reason, error) for t, pv, k, reason, error in rows}

    def start_run(self, run_id: str, stage: str, config: dict) -> datetime:
        started = _now()
        self.con.execute(
            "INSERT INTO runs VALUES (?, ?, ?, ?, NULL, 'running', 0)",
            [run_id, stage, json.dumps(config, sort_keys=True), started],
        )
        return started

    def finish_run(self, run_id: str, stage: str, status: str, teacher_calls: int = 0) -> None:
        self.con.execute(
            "UPDATE runs SET finished_at = ?, status = ?, teacher_calls = ? "
            "WHERE run_id = ? AND stage = ? AND status = 'running'",
            [_now(), status, teacher_calls, run_id, stage],
        )

    def record_run(self, run_id: str, stage: str, config: dict, started_at: datetime, status: str, teacher_calls: int = 0) -> None:
        """Insert a finished run in one go (for stages that only open the store at the end)."""
        self.con.execute(
            "INSERT INTO runs VALUES (?, ?, ?, ?, ?, ?, ?)",
            [run_id, stage, json.dumps(config, sort_keys=True), started_at, _now(), status, teacher_calls],
        )

    def _insert_evaluations(self, rows: Iterable[dict], now: datetime) -> None:
        rows = [{c: r.get(c) for c in EVALUATION_COLUMNS} | {"created_at": now} for r in rows]
        if not rows:
            return
        self.con.register("_batch", pa.Table.from_pylist(rows))
        try:
            cols = ", ".join(rows[0])
            self.con.execute(f"INSERT INTO evaluations ({cols}) SELECT {cols} FROM _batch ON CONFLICT DO NOTHING")
        finally:
            self.con.unregister("_batch")

    def add_evaluations(self, rows: Iterable[dict]) -> None:
        with self.transaction():
            self._insert_evaluations(rows, _now())

    def record_cell(self, cell: dict, curve: Sequence[dict], evaluations: Sequence[dict]) -> None:
        """One experiment cell, its learning curve and its evaluation rows, in one transaction.

        A cell that was run before (another config, or a retrained model) is replaced.
        """
        now = _now()
        self.con.execute("BEGIN TRANSACTION")
        try:
            key = [cell["experiment"], cell["cell"]]
            self.con.execute("DELETE FROM learning_curves WHERE experiment = ? AND cell = ?", key)
            self.con.execute("DELETE FROM experiment_cells WHERE experiment = ? AND cell = ?", key)
            if evaluations:
                self._insert_evaluations(evaluations, now)
            cols = ("experiment", "cell", "method", "seed", "setting", "value", "model", "model_sha256",
                    "eval_run_id", "env_id", "timesteps", "teacher", "config", "train_seconds")
            self.con.execute(
                f"INSERT INTO experiment_cells ({', '.join(cols)}, finished_at) VALUES ({', '.join('?' * len(cols))}, ?)",
                [json.dumps(cell[c], sort_keys=True) if c == "config" else cell[c] for c in cols] + [now],
            )
            for p in curve:
                self.con.execute(
                    "INSERT INTO learning_curves (experiment, cell, model_sha256, timesteps, episodes, sr, ss_mean, "
                    "ss_min, mean_speed, created_at, mean_return) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    key + [cell["model_sha256"], p["timesteps"], p["episodes"], p["sr"], p["ss_mean"],
                           p["ss_min"], p["mean_speed"], now, p.get("mean_return")],
                )
            self.con.execute("COMMIT")
        except Exception:
            self.con.execute("ROLLBACK")
            raise

    # ------------------------------------------------------------ reads
    def experiment_cells(self, experiment: str) -> dict[str, dict]:
        """The recorded cells of an experiment, by cell name (config parsed)."""
        cur = self.con.execute("SELECT * FROM experiment_cells WHERE experiment = ?", [experiment])
        names = [d[0] for d in cur.description]
        rows = [dict(zip(names, r)) for r in cur.fetchall()]
        for r in rows:
            r["config"] = json.loads(r["config"])
        return {r["cell"]: r for r in rows}

    # ------------------------------------------------------------ results files
    RESULT_TABLES = ("experiment_cells", "learning_curves", "evaluations", "runs")

    def export_experiment(self, experiment: str) -> dict:
        """An experiment's results as plain JSON-able rows: its cells, their curves and evaluations,
        the reference evaluations its latest run names, and its ``runs`` rows (no models, no labels).

        Small enough to commit, so results accumulate across sessions and machines.
        """
        def rows(sql: str, params: list) -> list[dict]:
            cur = self.con.execute(sql, params)
            names = [d[0] for d in cur.description]
            return [{k: (v.isoformat() if isinstance(v, datetime) else v) for k, v in zip(names, r)}
                    for r in cur.fetchall()]

        runs = rows("SELECT * FROM runs WHERE stage = 'experiment' AND config->>'name' = ? ORDER BY finished_at",
                    [experiment])
        refs = sorted({rid for r in runs for rid in (json.loads(r["config"]).get("references") or {}).values()})
        # the rollout and label runs behind the labels: the report names their commands
        runs += rows("SELECT * FROM runs WHERE stage IN ('rollout', 'label') AND status = 'ok' ORDER BY started_at", [])
        return {
            "format": "llmppo-results-1",
            "experiment": experiment,
            "schema_version": self.schema_version(),
            "experiment_cells": rows("SELECT * FROM experiment_cells WHERE experiment = ? ORDER BY cell", [experiment]),
            "learning_curves": rows("SELECT * FROM learning_curves WHERE experiment = ? ORDER BY cell, timesteps",
                                    [experiment]),
            "evaluations": rows(
                "SELECT * FROM evaluations WHERE run_id IN (SELECT eval_run_id FROM experiment_cells WHERE experiment = ?) "
                "OR run_id IN (SELECT unnest(?::VARCHAR[])) ORDER BY run_id, policy, episode", [experiment, refs]),
            "runs": runs,
        }

    def import_experiment(self, data: dict) -> dict[str, int]:
        """Add an exported experiment's rows, in one transaction; rows already here are kept.

        A cell recorded here already (same experiment and cell name) wins over the file's, so
        importing never overwrites a result of this home.
        """
        if data.get("format") != "llmppo-results-1":
            raise StoreError("not an llmppo results file (format llmppo-results-1)")
        added = {}
        with self.transaction():
            for table in self.RESULT_TABLES:
                rows = data.get(table) or []
                before = self.con.execute(f"SELECT count(*) FROM {table}").fetchall()[0][0]
                if rows:
                    if table == "runs":  # no key: add only runs not here yet
                        rows = [r for r in rows if not self.con.execute(
                            "SELECT count(*) FROM runs WHERE run_id = ? AND stage = ?",
                            [r["run_id"], r["stage"]]).fetchall()[0][0]]
                    if rows:
                        self.con.register("_import", pa.Table.from_pylist(rows))
                        try:
                            cols = ", ".join(rows[0])
                            conflict = "" if table == "runs" else " ON CONFLICT DO NOTHING"
                            self.con.execute(f"INSERT INTO {table} ({cols}) SELECT {cols} FROM _import{conflict}")
                        finally:
                            self.con.unregister("_import")
                added[table] = self.con.execute(f"SELECT count(*) FROM {table}").fetchall()[0][0] - before
        return added

    def has_evaluation(self, run_id: str, policy: str, episodes: int) -> bool:
        n = self.con.execute(
            "SELECT count(*) FROM evaluations WHERE run_id = ? AND policy = ?", [run_id, policy]
        ).fetchall()[0][0]
        return n >= episodes

    def evaluation_summary(self, run_ids: Sequence[str]) -> list[dict]:
        """Per policy: episodes, SS_min, SS_mean, SR%, mean speed, env return, distance, action mix.

        ``action_mix`` is each action's share of all steps (labels/vocab.py order); episodes
        stored before the action counts existed give NULL shares.
        """
        if not run_ids:
            return []
        ids = ", ".join(_sql_str(r) for r in run_ids)
        counts = ", ".join(f"sum({c}) AS {c}" for c in ACTION_COUNT_COLUMNS)
        cur = self.con.execute(
            f"""
            SELECT policy, count(*) AS episodes, min(survival_steps) AS ss_min,
                   avg(survival_steps) AS ss_mean, 100 * avg(CASE WHEN crashed THEN 0 ELSE 1 END) AS sr,
                   avg(mean_speed) AS mean_speed, avg(total_reward) AS mean_return, avg(distance) AS distance,
                   {counts}, any_value(env_id) AS env_id, any_value(max_steps) AS max_steps
            FROM evaluations WHERE run_id IN ({ids})
            GROUP BY policy
            """
        )
        names = [d[0] for d in cur.description]
        out = []
        for r in cur.fetchall():
            row = dict(zip(names, r))
            n = [row.pop(c) for c in ACTION_COUNT_COLUMNS]
            total = sum(x or 0 for x in n)
            row["action_mix"] = [x / total if total and x is not None else float("nan") for x in n]
            out.append(row)
        return out

    def expert_teachers(self, captioner: str) -> list[str]:
        """Teachers with expert labels on states of this captioner version."""
        return [r[0] for r in self.con.execute(
            "SELECT DISTINCT e.teacher FROM expert_actions e JOIN states s USING (state_key) "
            "WHERE s.captioner = ? ORDER BY 1", [captioner]).fetchall()]

    def captions(self, keys: Sequence[str]) -> dict[str, str]:
        if not keys:
            return {}
        tbl = pa.table({"state_key": list(set(keys))})
        self.con.register("_keys", tbl)
        try:
            rows = self.con.execute("SELECT s.state_key, s.caption FROM states s JOIN _keys USING (state_key)").fetchall()
        finally:
            self.con.unregister("_keys")
        return dict(rows)

    def existing_call_keys(self, teacher: str, keys: Sequence[tuple[str, str, str]],
                           ok_only: bool = False) -> set[tuple[str, str, str]]:
        """Which (task, prompt_version, state_key) already have a recorded call (batch re-imports)."""
        status = " AND status = 'ok'" if ok_only else ""
        rows = self.con.execute(
            f"SELECT task, prompt_version, state_key FROM teacher_calls WHERE teacher = ?{status}", [teacher]
        ).fetchall()
        return set(rows) & set(keys)

    def label_counts(self) -> dict:
        return {
            t: self.con.execute(f"SELECT count(*) FROM {t}").fetchall()[0][0]
            for t in ("states", "expert_actions", "critic_scores", "suggestions", "action_similarity", "preferences",
                      "teacher_calls")
        }

    def teacher_call_count(self) -> int:
        return self.con.execute("SELECT count(*) FROM teacher_calls").fetchall()[0][0]

    # ------------------------------------------------------------ PRLL
    def states_without_similarity(self, teacher: str, prompt_version: str) -> dict[str, list[str]]:
        """Suggestions (in rank order) of every state that has them but no similarity rows yet."""
        rows = self.con.execute(
            """
            SELECT state_key, list(text ORDER BY rank) FROM suggestions
            WHERE teacher = $t AND prompt_version = $pv AND state_key NOT IN (
                SELECT state_key FROM action_similarity WHERE teacher = $t AND prompt_version = $pv)
            GROUP BY state_key ORDER BY state_key
            """,
            {"t": teacher, "pv": prompt_version},
        ).fetchall()
        return dict(rows)

    def embeddings(self, encoder: str, texts: Sequence[str]) -> dict[str, np.ndarray]:
        if not texts:
            return {}
        self.con.register("_texts", pa.table({"text": list(set(texts))}))
        try:
            rows = self.con.execute(
                "SELECT e.text, e.embedding FROM sentence_embeddings e JOIN _texts USING (text) WHERE e.encoder = ?",
                [encoder],
            ).fetchall()
        finally:
            self.con.unregister("_texts")
        return {t: np.asarray(e, dtype=np.float32) for t, e in rows}

    def add_embeddings(self, encoder: str, vectors: dict[str, np.ndarray]) -> None:
        now = _now()
        self._insert("sentence_embeddings", [(encoder, t, [float(x) for x in v], now) for t, v in vectors.items()])

    def add_similarities(self, teacher: str, prompt_version: str, encoder: str, rows: dict[str, np.ndarray]) -> None:
        """Max cosine over the k suggestions per (state, action), one transaction."""
        now = _now()
        flat = [(k, teacher, prompt_version, a, float(v[a]), encoder, now) for k, v in rows.items() for a in range(5)]
        self.con.execute("BEGIN TRANSACTION")
        try:
            self._insert("action_similarity", flat)
            self.con.execute("COMMIT")
        except Exception:
            self.con.execute("ROLLBACK")
            raise

    def _per_action(self, table: str, column: str, teacher: str, prompt_version: str, dtype,
                    preference: str | None = None) -> dict[str, np.ndarray]:
        """One value per action for every state key; keys without all five rows are left out."""
        where, params = "teacher = ? AND prompt_version = ?", [teacher, prompt_version]
        if preference is not None:
            where, params = where + " AND preference = ?", params + [preference]
        rows = self.con.execute(
            f"SELECT state_key, list({column} ORDER BY action), count(*) FROM {table} "
            f"WHERE {where} GROUP BY state_key ORDER BY state_key", params,
        ).fetchall()
        return {k: np.asarray(v, dtype=dtype) for k, v, n in rows if n == 5}

    def load_similarity(self, teacher: str, prompt_version: str) -> dict[str, np.ndarray]:
        return self._per_action("action_similarity", "similarity", teacher, prompt_version, np.float32)

    def load_verdicts(self, teacher: str, prompt_version: str, preference: str) -> dict[str, np.ndarray]:
        return self._per_action("preferences", "verdict", teacher, prompt_version, bool, preference)

    def prompt_versions(self, task: str, teacher: str) -> list[str]:
        rows = self.con.execute(
            f"SELECT DISTINCT prompt_version FROM {TASK_TABLES[task]} WHERE teacher = ? ORDER BY 1", [teacher]
        ).fetchall()
        return [r[0] for r in rows]

    def label_captioners(self, task: str, teacher: str, prompt_version: str) -> list[str]:
        """Captioner versions of the states that have ``task`` labels of this teacher and prompt version."""
        return [r[0] for r in self.con.execute(
            f"SELECT DISTINCT s.captioner FROM {TASK_TABLES[task]} t JOIN states s USING (state_key) "
            "WHERE t.teacher = ? AND t.prompt_version = ? ORDER BY 1", [teacher, prompt_version]).fetchall()]

    def teachers(self, task: str) -> list[str]:
        return [r[0] for r in self.con.execute(f"SELECT DISTINCT teacher FROM {TASK_TABLES[task]} ORDER BY 1").fetchall()]

    def load_expert(self, teacher: str, prompt_version: str) -> dict[str, int]:
        rows = self.con.execute(
            "SELECT state_key, action FROM expert_actions WHERE teacher = ? AND prompt_version = ? ORDER BY state_key",
            [teacher, prompt_version],
        ).fetchall()
        return {k: int(a) for k, a in rows}

    def load_critic(self, teacher: str, prompt_version: str) -> dict[str, np.ndarray]:
        return self._per_action("critic_scores", "score", teacher, prompt_version, np.float32)

    # ------------------------------------------------------------ user SQL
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


def labels_digest(expert: dict[str, int], critic: dict[str, np.ndarray], similarity: dict | None = None,
                  verdicts: dict | None = None) -> str:
    """Content hash of the labels a model was trained with (canonical JSON, sorted keys)."""
    payload = {
        "expert": expert,
        "critic": {k: [round(float(x), 6) for x in v] for k, v in critic.items()},
    }
    if similarity:
        payload["similarity"] = {k: [round(float(x), 6) for x in v] for k, v in similarity.items()}
    if verdicts:
        payload["verdicts"] = {k: [bool(x) for x in v] for k, v in verdicts.items()}
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()
