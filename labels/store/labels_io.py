"""Label I/O: states, teacher answers and calls, PRLL similarities, and the loaders retraining reads."""

from __future__ import annotations

import hashlib
import json
from typing import Sequence

import numpy as np
import pyarrow as pa

from labels.caption.scene import SceneFeatures
from labels.store.connection import _now, _sql_str
from labels.store.schema import TASK_TABLES
from labels.teachers.base import TeacherAnswer, validate
from labels.vocab import ACTION_NAMES, N_ACTIONS


class LabelIO:
    """Labels keyed by ``(state_key, teacher, prompt_version)``; inserts never overwrite."""

    def pending_states(
        self, tasks: Sequence[str], teacher: str, prompt_version: str, retry_failed: bool = False,
        call_task: str | None = None, preference: str | None = None,
    ) -> list[tuple[str, np.ndarray, str | None, str | None]]:
        """Distinct state keys in ``trajectories`` that lack a label of any of ``tasks``.

        Returns, per key, the earliest step's observation, caption and features (JSON; None
        for parts written before those columns, whose observation the caller captions). Keys whose call for ``call_task`` (default: the one task) failed are skipped
        unless ``retry_failed``; once the failure is recorded, only --retry-failed asks again.
        """
        call_task = call_task or tasks[0]
        columns = {c for (c, *_) in self.con.execute("DESCRIBE trajectories").fetchall()}
        # all three from the key's first step (arg_min_null: a NULL caption of an older part is that step's)
        described = ("arg_min_null(t.caption, (t.run_id, t.episode, t.step)), "
                     "arg_min_null(t.features, (t.run_id, t.episode, t.step))"
                     if {"caption", "features"} <= columns else "NULL, NULL")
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
            SELECT t.state_key, arg_min(t.obs, (t.run_id, t.episode, t.step)) AS obs, {described}
            FROM trajectories t
            WHERE ({missing})
            {failed_filter}
            GROUP BY t.state_key
            ORDER BY t.state_key
            """,
            {"teacher": teacher, "pv": prompt_version},
        ).fetchall()
        return [(key, np.asarray(obs, dtype=np.float32), caption, features) for key, obs, caption, features in rows]

    def distinct_trajectory_keys(self) -> int:
        return self.con.execute("SELECT count(DISTINCT state_key) FROM trajectories").fetchall()[0][0]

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
                    a.completion_tokens, now, a.structured, None if a.ok else a.reason, a.request.gate)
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
        with self.transaction():
            self._insert("teacher_calls", list(calls.values()))
            self._insert("expert_actions", experts)
            self._insert("critic_scores", critics)
            self._insert("suggestions", suggestions)
            self._insert("preferences", verdicts)
        return {"calls": len(calls), "failed": sum(1 for c in calls.values() if c[8] == "failed"),
                "answers": len(answers), "labelled": sum(a.ok for a in answers)}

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
        flat = [(k, teacher, prompt_version, a, float(v[a]), encoder, now) for k, v in rows.items() for a in range(N_ACTIONS)]
        with self.transaction():
            self._insert("action_similarity", flat)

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
        return {k: np.asarray(v, dtype=dtype) for k, v, n in rows if n == N_ACTIONS}

    def load_similarity(self, teacher: str, prompt_version: str) -> dict[str, np.ndarray]:
        return self._per_action("action_similarity", "similarity", teacher, prompt_version, np.float32)

    def load_suggestion_cosines(self, teacher: str, prompt_version: str, encoder: str,
                                action_sentences: Sequence[str]) -> dict[str, tuple[tuple[str, ...], np.ndarray]]:
        """ELLM's view of the suggestions: per state, their texts (in rank order) and the cosine of each to
        each action's sentence (k x 5), from the embeddings the label stage stored (nothing is embedded here).
        A state whose sentences have no stored embedding is left out (it has no similarity row either)."""
        rows = self.con.execute(
            "SELECT state_key, list(text ORDER BY rank) FROM suggestions WHERE teacher = ? AND prompt_version = ? "
            "GROUP BY state_key ORDER BY state_key", [teacher, prompt_version]).fetchall()
        vectors = self.embeddings(encoder, sorted({t for _, texts in rows for t in texts} | set(action_sentences)))
        if not all(a in vectors for a in action_sentences):
            return {}
        actions = np.stack([vectors[a] for a in action_sentences])
        return {key: (tuple(texts), np.stack([vectors[t] for t in texts]) @ actions.T)
                for key, texts in rows if all(t in vectors for t in texts)}

    def load_preferences(self, teacher: str, prompt_version: str, preference: str) -> dict[str, np.ndarray]:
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

    def load_state_features(self, keys: Sequence[str]) -> dict:
        """State key -> ``SceneFeatures`` from the ``states`` table (the candidates of ``--on-miss nearest``)."""

        if not keys:
            return {}
        rows = self.con.execute("SELECT state_key, features FROM states WHERE list_contains(?, state_key)",
                                [list(keys)]).fetchall()
        return {k: SceneFeatures.from_dict(json.loads(f)) for k, f in rows if f}

    def expert_teachers(self, captioner: str) -> list[str]:
        """Teachers with expert labels on states of this captioner version."""
        return [r[0] for r in self.con.execute(
            "SELECT DISTINCT e.teacher FROM expert_actions e JOIN states s USING (state_key) "
            "WHERE s.captioner = ? ORDER BY 1", [captioner]).fetchall()]


def labels_digest(expert: dict[str, int], critic: dict[str, np.ndarray], similarity: dict | None = None,
                  verdicts: dict | None = None, suggestions: dict | None = None) -> str:
    """Content hash of the labels a model was trained with (canonical JSON, sorted keys); ELLM's
    suggestions enter only where they were loaded, so no other method's digest changes."""
    payload = {
        "expert": expert,
        "critic": {k: [round(float(x), 6) for x in v] for k, v in critic.items()},
    }
    if similarity:
        payload["similarity"] = {k: [round(float(x), 6) for x in v] for k, v in similarity.items()}
    if verdicts:
        payload["verdicts"] = {k: [bool(x) for x in v] for k, v in verdicts.items()}
    if suggestions:
        payload["suggestions"] = {k: [list(texts), [[round(float(x), 6) for x in r] for r in cos]]
                                  for k, (texts, cos) in suggestions.items()}
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


class ShuffledIO:
    """A control teacher: another teacher's expert and critic rows, permuted across state keys."""

    def replace_labels(self, table: str, column: str, teacher: str, prompt_version: str, rows: list[tuple]) -> bool:
        """Make ``teacher``'s rows of ``table`` under ``prompt_version`` exactly ``rows`` (state_key, action,
        ``column``'s value), in one transaction; False (nothing written) when they are already these."""
        order = "state_key, action"
        have = self.con.execute(f"SELECT state_key, action, {column} FROM {table} WHERE teacher = ? AND prompt_version = ? "
                                f"ORDER BY {order}", [teacher, prompt_version]).fetchall()
        want = sorted(rows)
        if [(k, int(a), v if column == "action_name" else round(float(v), 6)) for k, a, v in have] == \
                [(k, int(a), v if column == "action_name" else round(float(v), 6)) for k, a, v in want]:
            return False
        batch = pa.table({"state_key": [r[0] for r in want], "action": [int(r[1]) for r in want],
                          column: [r[2] for r in want]})
        with self.transaction():
            self.con.execute(f"DELETE FROM {table} WHERE teacher = ? AND prompt_version = ?", [teacher, prompt_version])
            self.con.register("_shuffled", batch)
            try:
                self.con.execute(f"INSERT INTO {table} (state_key, teacher, prompt_version, action, {column}, created_at) "
                                 f"SELECT state_key, ?, ?, action, {column}, ? FROM _shuffled",
                                 [teacher, prompt_version, _now()])
            finally:
                self.con.unregister("_shuffled")
        return True
