"""The pipeline's own tables: runs, evaluations, experiment cells, learning curves, labelling rounds.

Their migrations share the store file's one version sequence with the label tables'
(labels/store/schema.py: version 1 has a part from each); ``Store`` applies both.
"""

from __future__ import annotations

from enum import StrEnum

from labels.store.schema import LABEL_MIGRATIONS, Migration, merge_migrations
from labels.vocab import ACTION_NAMES

ACTION_COUNT_COLUMNS = tuple(f"n_{name.lower()}" for name in ACTION_NAMES)
"""The ``evaluations`` columns of an episode's action counts, one per action (labels/vocab.py order)."""

PIPELINE_MIGRATIONS: list[Migration] = [
    (
        1,
        "pipeline tables: runs, evaluations",
        """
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
    (
        4,
        "Ungameable evaluation: distance travelled and the action mix per episode; env return on curve points",
        "ALTER TABLE evaluations ADD COLUMN distance DOUBLE;\n"
        + "".join(f"ALTER TABLE evaluations ADD COLUMN {c} INTEGER;\n" for c in ACTION_COUNT_COLUMNS)
        + "ALTER TABLE learning_curves ADD COLUMN mean_return DOUBLE;\n",
    ),
    (
        6,
        "The trajectories view is registered per connection (a stored view kept the home's absolute path)",
        "DROP VIEW IF EXISTS trajectories;\n",
    ),
    (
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
    ),
    (
        8,
        "Label coverage per experiment cell: exact hits, nearest hits and misses over all its guidance terms",
        "ALTER TABLE experiment_cells ADD COLUMN label_hits BIGINT;\n"
        "ALTER TABLE experiment_cells ADD COLUMN label_nearest BIGINT;\n"
        "ALTER TABLE experiment_cells ADD COLUMN label_misses BIGINT;\n",
    ),
    (
        9,
        "Lookups outside the critical gate per experiment cell (PRLL's labels exist only inside it): "
        "neither hits nor misses, counted apart",
        "ALTER TABLE experiment_cells ADD COLUMN label_gated BIGINT;\n",
    ),
    (
        10,
        "Env steps per experiment cell in total: its training, plus for a cell trained from labels the rollout "
        "steps behind them and the training of the baseline that rolled them out",
        "ALTER TABLE experiment_cells ADD COLUMN env_steps BIGINT;\n",
    ),
    (
        12,
        "Label misses per evaluation episode: the steps at which a policy that follows labels found none and took "
        "its miss action (NULL for a policy that follows no labels, and for episodes stored before)",
        "ALTER TABLE evaluations ADD COLUMN label_misses INTEGER;\n",
    ),
]

MIGRATIONS = merge_migrations(LABEL_MIGRATIONS, PIPELINE_MIGRATIONS)
"""The whole file's sequence: what ``Store`` applies."""
SCHEMA_VERSION = MIGRATIONS[-1][0]


class Stage(StrEnum):
    """The stages that record their runs in ``runs`` (``runs.stage``); each run id starts with its stage's name."""

    ROLLOUT = "rollout"
    LABEL = "label"
    RETRAIN = "retrain"
    EXPERIMENT = "experiment"


PIPELINE_TABLES = ("runs", "evaluations", "experiment_cells", "learning_curves", "rounds")
ROUND_COLUMNS = ("series", "round", "policy", "method", "granularity", "on_miss", "config", "labelled_keys",
                 "train_hits", "train_nearest", "train_misses", "train_keys_seen", "rollout_run_id", "rollout_keys",
                 "new_keys", "teacher_calls")
EVALUATION_COLUMNS = ("run_id", "policy", "episode", "seed", "survival_steps", "crashed", "mean_speed", "total_reward",
                      "env_id", "max_steps", "distance") + ACTION_COUNT_COLUMNS + ("label_misses",)
