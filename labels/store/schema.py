"""The label tables and the file's migrations: numbered, each applied in one transaction.

The store's file has one sequence of schema versions (``schema_migrations``) with two owners:
this module, the label tables (states, labels, teacher calls, sentence embeddings), and
pipeline/records/schema.py, the pipeline's own (runs, evaluations, experiments, curves, rounds).
A version may have a part from each (version 1 does); ``merge_migrations`` joins them in
version order. A schema change is a new version appended by its owner, never an edit of an
applied one. A file is created by the pipeline's ``Store``, which knows both owners.
"""

from __future__ import annotations

from labels.vocab import N_ACTIONS

Migration = tuple[int, str, str]
"""(version, description, SQL)."""

assert N_ACTIONS == 5, "the label tables CHECK (action BETWEEN 0 AND 4): another action count needs a migration"

LABEL_MIGRATIONS: list[Migration] = [
    (
        1,
        "label tables: states, expert and critic labels, teacher calls",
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
        5,
        "Teacher calls: the structured-output mode each was sent with, and a failed call's reason",
        "ALTER TABLE teacher_calls ADD COLUMN structured VARCHAR;\n"
        "ALTER TABLE teacher_calls ADD COLUMN reason VARCHAR;\n",
    ),
    (
        11,
        "The gate each teacher call was asked under: the PRLL gate's name, 'all' for a PRLL task asked at every "
        "state (ELLM), NULL for a task no gate applies to",
        "ALTER TABLE teacher_calls ADD COLUMN gate VARCHAR;\n",
    ),
]

TASK_TABLES = {"expert": "expert_actions", "critic": "critic_scores", "suggest": "suggestions", "prefer": "preferences"}


def merge_migrations(*owners: list[Migration]) -> list[Migration]:
    """One sequence from several owners' migrations: a version's parts joined, in the owners' order."""
    merged: dict[int, tuple[list[str], list[str]]] = {}
    for migrations in owners:
        for version, description, sql in migrations:
            descriptions, parts = merged.setdefault(version, ([], []))
            descriptions.append(description)
            parts.append(sql)
    return [(v, "; ".join(d), "\n".join(s)) for v, (d, s) in sorted(merged.items())]


MIGRATIONS = merge_migrations(LABEL_MIGRATIONS)
"""What the label store alone applies (tests of this layer); the pipeline's ``Store`` adds its own."""
