"""The store's tables: numbered migrations, each applied in one transaction (``StoreConnection.migrate``).

A schema change is a new migration appended here, never an edit of an applied one; the
applied versions are recorded in ``schema_migrations``.
"""

from __future__ import annotations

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

MIGRATIONS.append((
    7,
    "Labelling rounds: per round the policy rolled out, new keys, teacher calls, training hit rate",
    """
    CREATE TABLE rounds (
        series VARCHAR NOT NULL,
        round INTEGER NOT NULL,
        policy VARCHAR NOT NULL,
        method VARCHAR NOT NULL,
        granularity VARCHAR NOT NULL,
        on_miss VARCHAR NOT NULL,
        config JSON NOT NULL,
        labelled_keys INTEGER NOT NULL,
        train_hits INTEGER NOT NULL,
        train_nearest INTEGER NOT NULL,
        train_misses INTEGER NOT NULL,
        train_keys_seen INTEGER NOT NULL,
        rollout_run_id VARCHAR NOT NULL,
        rollout_keys INTEGER NOT NULL,
        new_keys INTEGER NOT NULL,
        teacher_calls INTEGER NOT NULL,
        created_at TIMESTAMPTZ NOT NULL,
        PRIMARY KEY (series, round)
    );
    """,
))
MIGRATIONS.append((
    8,
    "Label coverage per experiment cell: exact hits, nearest hits and misses over all its guidance terms",
    "ALTER TABLE experiment_cells ADD COLUMN label_hits BIGINT;\n"
    "ALTER TABLE experiment_cells ADD COLUMN label_nearest BIGINT;\n"
    "ALTER TABLE experiment_cells ADD COLUMN label_misses BIGINT;\n",
))
MIGRATIONS.append((
    9,
    "Lookups outside the critical gate per experiment cell (PRLL's labels exist only inside it): "
    "neither hits nor misses, counted apart",
    "ALTER TABLE experiment_cells ADD COLUMN label_gated BIGINT;\n",
))

MIGRATIONS.append((
    10,
    "Env steps per experiment cell in total: its training, plus for a cell trained from labels the rollout steps "
    "behind them and the training of the baseline that rolled them out",
    "ALTER TABLE experiment_cells ADD COLUMN env_steps BIGINT;\n",
))

MIGRATIONS.append((
    11,
    "The gate each teacher call was asked under: the PRLL gate's name, 'all' for a PRLL task asked at every "
    "state (ELLM), NULL for a task no gate applies to",
    "ALTER TABLE teacher_calls ADD COLUMN gate VARCHAR;\n",
))

SCHEMA_VERSION = MIGRATIONS[-1][0]
ROUND_COLUMNS = ("series", "round", "policy", "method", "granularity", "on_miss", "config", "labelled_keys",
                 "train_hits", "train_nearest", "train_misses", "train_keys_seen", "rollout_run_id", "rollout_keys",
                 "new_keys", "teacher_calls")
EVALUATION_COLUMNS = ("run_id", "policy", "episode", "seed", "survival_steps", "crashed", "mean_speed", "total_reward",
                      "env_id", "max_steps", "distance") + ACTION_COUNT_COLUMNS
TASK_TABLES = {"expert": "expert_actions", "critic": "critic_scores", "suggest": "suggestions", "prefer": "preferences"}
