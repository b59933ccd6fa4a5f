"""Results bookkeeping: runs, evaluations, experiment cells and curves, and results files."""

from __future__ import annotations

import json
from datetime import datetime
from typing import Iterable, Sequence

import pyarrow as pa

from labels.store.connection import _now, _sql_str
from labels.store.errors import StoreError
from pipeline.records.schema import ACTION_COUNT_COLUMNS, EVALUATION_COLUMNS, ROUND_COLUMNS, Stage

PIPELINE_RUNS = f"stage IN ('{Stage.ROLLOUT}', '{Stage.LABEL}') AND status IN ('ok', 'incomplete')"
"""The runs behind a store's trajectories and labels (incomplete: labels stored, some calls failed);
results files carry them, and the report names their commands."""


def http_teachers(cells: list[dict]) -> list[str]:
    """The LLM (``http:``) teachers an experiment's cells trained on: the experiment their labels belong to.

    Another experiment's reference rows may follow such a teacher (evaluate follows every teacher in the
    store); its evaluation rows travel with that experiment, its labels and report section do not."""
    return sorted({c["teacher"] for c in cells if (c.get("teacher") or "").startswith("http:")})


class Results:
    """What the stages record about their runs and what the report reads back."""

    def abandon_stale_runs(self, stage: str) -> int:
        """Mark ``running`` rows of ``stage`` as ``abandoned``; the number marked.

        Call it holding the write lock for the whole run (the label stage does): no other
        process can be running the stage then, so such a row is a killed run's.
        """
        n = self.con.execute("SELECT count(*) FROM runs WHERE stage = ? AND status = 'running'", [stage]).fetchall()[0][0]
        if n:
            self.con.execute("UPDATE runs SET status = 'abandoned' WHERE stage = ? AND status = 'running'", [stage])
        return n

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
        with self.transaction():
            key = [cell["experiment"], cell["cell"]]
            self.con.execute("DELETE FROM learning_curves WHERE experiment = ? AND cell = ?", key)
            self.con.execute("DELETE FROM experiment_cells WHERE experiment = ? AND cell = ?", key)
            if evaluations:
                self._insert_evaluations(evaluations, now)
            cols = ("experiment", "cell", "method", "seed", "setting", "value", "model", "model_sha256",
                    "eval_run_id", "env_id", "timesteps", "teacher", "config", "train_seconds",
                    "label_hits", "label_nearest", "label_misses", "label_gated", "env_steps")
            self.con.execute(
                f"INSERT INTO experiment_cells ({', '.join(cols)}, finished_at) VALUES ({', '.join('?' * len(cols))}, ?)",
                [json.dumps(cell[c], sort_keys=True) if c == "config" else cell.get(c) for c in cols] + [now],
            )
            for p in curve:
                self.con.execute(
                    "INSERT INTO learning_curves (experiment, cell, model_sha256, timesteps, episodes, sr, ss_mean, "
                    "ss_min, mean_speed, created_at, mean_return) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    key + [cell["model_sha256"], p["timesteps"], p["episodes"], p["sr"], p["ss_mean"],
                           p["ss_min"], p["mean_speed"], now, p.get("mean_return")],
                )

    def set_cell_gated(self, experiment: str, cell: str, gated: int) -> None:
        """Fill ``label_gated`` of a cell recorded before the column existed (from its model card)."""
        with self.transaction():
            self.con.execute("UPDATE experiment_cells SET label_gated = ? WHERE experiment = ? AND cell = ? "
                             "AND label_gated IS NULL", [gated, experiment, cell])

    def experiment_cells(self, experiment: str) -> dict[str, dict]:
        """The recorded cells of an experiment, by cell name (config parsed)."""
        cur = self.con.execute("SELECT * FROM experiment_cells WHERE experiment = ?", [experiment])
        names = [d[0] for d in cur.description]
        rows = [dict(zip(names, r)) for r in cur.fetchall()]
        for r in rows:
            r["config"] = json.loads(r["config"])
        return {r["cell"]: r for r in rows}

    def record_round(self, row: dict) -> None:
        """One finished labelling round (pipeline/stages/rounds.py); a round run again with another config is replaced."""
        with self.transaction():
            self.con.execute("DELETE FROM rounds WHERE series = ? AND round = ?", [row["series"], row["round"]])
            self.con.execute(
                f"INSERT INTO rounds ({', '.join(ROUND_COLUMNS)}, created_at) VALUES ({', '.join('?' * len(ROUND_COLUMNS))}, ?)",
                [json.dumps(row[c], sort_keys=True) if c == "config" else row[c] for c in ROUND_COLUMNS] + [_now()])

    def rounds(self, series: str) -> dict[int, dict]:
        """The recorded rounds of a series, by round number (config parsed)."""
        cur = self.con.execute("SELECT * FROM rounds WHERE series = ? ORDER BY round", [series])
        names = [d[0] for d in cur.description]
        out = {}
        for r in cur.fetchall():
            row = dict(zip(names, r))
            row["config"] = json.loads(row["config"])
            out[row["round"]] = row
        return out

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

        runs = rows(f"SELECT * FROM runs WHERE stage = '{Stage.EXPERIMENT}' AND config->>'name' = ? ORDER BY finished_at",
                    [experiment])
        refs = sorted({rid for r in runs for ids in (json.loads(r["config"]).get("references") or {}).values()
                       for rid in ([ids] if isinstance(ids, str) else ids)})  # a list: one run id per seed
        # the rollout and label runs behind the labels: the report names their commands
        runs += rows(f"SELECT * FROM runs WHERE {PIPELINE_RUNS} ORDER BY started_at", [])
        data = {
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
        data["teacher_labels"] = self._export_teacher_labels(data, rows)
        return data

    LABEL_TABLES = ("states", "expert_actions", "critic_scores", "suggestions", "action_similarity", "preferences",
                    "teacher_calls")
    """What an LLM teacher's labels are in the store: they travel with the results, because a fresh
    clone cannot ask that server again (the rules and shuffled labels are remade by `llmppo label`)."""

    def _export_teacher_labels(self, data: dict, rows) -> dict[str, list[dict]]:
        """Every label and call of the http teachers the exported cells trained on."""
        teachers = http_teachers(data["experiment_cells"])
        if not teachers:
            return {}
        out = {}
        for table in self.LABEL_TABLES:
            if table == "states":
                sql = ("SELECT * FROM states WHERE state_key IN (SELECT state_key FROM teacher_calls "
                       "WHERE teacher IN (SELECT unnest(?::VARCHAR[]))) ORDER BY state_key")
            else:
                # a call's prompt is rebuilt from its prompt version and the caption: not exported
                cols, order = ("* EXCLUDE (prompt)", "call_id") if table == "teacher_calls" else ("*", "ALL")
                sql = f"SELECT {cols} FROM {table} WHERE teacher IN (SELECT unnest(?::VARCHAR[])) ORDER BY {order}"
            out[table] = rows(sql, [teachers])
        return out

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
                if table == "runs":  # no key: add only runs not here yet
                    rows = [r for r in rows if not self.con.execute(
                        "SELECT count(*) FROM runs WHERE run_id = ? AND stage = ?", [r["run_id"], r["stage"]]).fetchall()[0][0]]
                added[table] = self._insert_rows(table, rows, conflict=table != "runs")
            for table, rows in (data.get("teacher_labels") or {}).items():
                if table not in self.LABEL_TABLES:
                    raise StoreError(f"unknown label table {table!r} in the results file")
                added[table] = self._insert_rows(table, rows)
        return added

    def _insert_rows(self, table: str, rows: list[dict], conflict: bool = True) -> int:
        """Insert exported rows (a row whose key is here already is kept as it is); returns rows added."""
        if not rows:
            return 0
        known = {c for (c,) in self.con.execute(
            "SELECT column_name FROM information_schema.columns WHERE table_name = ?", [table]).fetchall()}
        if set(rows[0]) - known:
            raise StoreError(f"the results file's {table} rows have columns this store does not: "
                             f"{', '.join(sorted(set(rows[0]) - known))}")
        before = self.con.execute(f"SELECT count(*) FROM {table}").fetchall()[0][0]
        self.con.register("_import", pa.Table.from_pylist(rows))
        try:
            cols = ", ".join(rows[0])
            on_conflict = " ON CONFLICT DO NOTHING" if conflict else ""
            self.con.execute(f"INSERT INTO {table} ({cols}) SELECT {cols} FROM _import{on_conflict}")
        finally:
            self.con.unregister("_import")
        return self.con.execute(f"SELECT count(*) FROM {table}").fetchall()[0][0] - before

    def has_evaluation(self, run_id: str, policy: str, episodes: int) -> bool:
        n = self.con.execute(
            "SELECT count(*) FROM evaluations WHERE run_id = ? AND policy = ?", [run_id, policy]
        ).fetchall()[0][0]
        return n >= episodes

    def evaluation_summary(self, run_ids: Sequence[str]) -> list[dict]:
        """Per policy: episodes, SS_min, SS_mean, SR%, mean speed, env return, distance, action mix, miss share.

        ``action_mix`` is each action's share of all steps (labels/vocab.py order); episodes
        stored before the action counts existed give NULL shares. ``miss_share`` is the share of
        all steps at which a policy that follows labels found none (sum of ``label_misses`` over
        sum of ``survival_steps``); None for a policy that follows no labels, or when any of
        its episodes was stored before the column existed.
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
                   {counts}, any_value(env_id) AS env_id, any_value(max_steps) AS max_steps,
                   CASE WHEN count(label_misses) = count(*)
                        THEN sum(label_misses) / sum(survival_steps) END AS miss_share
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
            row["miss_share"] = None if row["miss_share"] is None else float(row["miss_share"])
            out.append(row)
        return out

    def label_gate(self, teacher: str) -> str | None:
        """The critical-step gate of this teacher's latest label run that asked a PRLL task, if any."""
        row = self.con.execute(
            f"SELECT json_extract_string(config, '$.gate') FROM runs WHERE stage = '{Stage.LABEL}' "
            "AND json_extract_string(config, '$.teacher_name') = ? AND json_extract_string(config, '$.gate') IS NOT NULL "
            "AND (list_contains(json_extract_string(config, '$.tasks[*]'), 'suggest') "
            "OR list_contains(json_extract_string(config, '$.tasks[*]'), 'prefer')) "
            "ORDER BY started_at DESC LIMIT 1", [teacher]).fetchall()  # all: a pending result blocks register()
        return row[0][0] if row else None

    def label_settings(self, teacher: str) -> dict | None:
        """gate, k and preferences of this teacher's latest finished label run that asked a PRLL task:
        the settings a labelling round extends its labels with (None when no such run is recorded)."""
        row = self.con.execute(
            f"SELECT config FROM runs WHERE stage = '{Stage.LABEL}' AND status IN ('ok', 'incomplete') "
            "AND json_extract_string(config, '$.teacher_name') = ? "
            "AND (list_contains(json_extract_string(config, '$.tasks[*]'), 'suggest') "
            "OR list_contains(json_extract_string(config, '$.tasks[*]'), 'prefer')) "
            "ORDER BY started_at DESC LIMIT 1", [teacher]).fetchone()
        if row is None:
            return None
        config = json.loads(row[0])
        return {k: config[k] for k in ("gate", "k", "preferences") if k in config}
