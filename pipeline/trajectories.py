"""The trajectory Parquet files: their schema and their rows, defined once.

The rollout stage (and the labelling rounds, through it) writes them; the label stage and
``llmppo sql`` (view ``trajectories``) read them. pyarrow only: the label stage imports this
without torch.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa

from labels.caption.scene import SceneFeatures, kinematics

SCHEMA = pa.schema(
    [
        ("run_id", pa.string()),
        ("episode", pa.int32()),
        ("step", pa.int32()),
        ("seed", pa.int64()),
        ("obs", pa.list_(pa.float32())),
        ("action", pa.int8()),
        ("reward", pa.float32()),
        ("terminated", pa.bool_()),
        ("truncated", pa.bool_()),
        ("crashed", pa.bool_()),
        ("speed", pa.float32()),
        ("lane", pa.int8()),
        ("state_key", pa.string()),
        ("caption", pa.string()),
        ("features", pa.string()),
    ]
)
"""One row per env step: the observation (Kinematics) the action was taken in, its state key, and what the
label stage needs of it: its caption and its scene features (JSON, ``SceneFeatures.to_dict``), so that no
observation is captioned twice. Parts written before the last two columns are captioned when labelled."""

READ_BY_LABEL = ("run_id", "episode", "step", "obs", "state_key")
"""The columns the label stage reads (a part without them was not written by llmppo rollout)."""


def wrong_types(schema: pa.Schema) -> dict[str, str]:
    """The columns the label stage reads whose type ``SCHEMA`` does not allow (episode and step: any integer)."""
    wrong = {}
    for name in READ_BY_LABEL:
        got = schema.field(name).type
        ok = pa.types.is_integer(got) if name in ("episode", "step") else got == SCHEMA.field(name).type
        if not ok:
            wrong[name] = str(got)
    return wrong


def empty_columns() -> dict[str, list]:
    return {name: [] for name in SCHEMA.names}


def add_row(cols: dict[str, list], *, run_id: str, episode: int, step: int, seed: int, obs, action: int, reward: float,
            terminated: bool, truncated: bool, crashed: bool, speed: float, features: SceneFeatures, key: str,
            caption: str) -> None:
    """Append one step, typed as ``SCHEMA`` stores it (``obs``: the Kinematics part of a policy observation)."""
    for name, value in (("run_id", run_id), ("episode", episode), ("step", step), ("seed", seed),
                        ("obs", np.asarray(kinematics(obs), dtype=np.float32)), ("action", int(action)),
                        ("reward", float(reward)), ("terminated", bool(terminated)), ("truncated", bool(truncated)),
                        ("crashed", bool(crashed)), ("speed", float(speed)), ("lane", features.lane),
                        ("state_key", key), ("caption", caption),
                        ("features", json.dumps(features.to_dict(), sort_keys=True))):
        cols[name].append(value)


def part_table(cols: dict[str, list], metadata: dict) -> pa.Table:
    """A Parquet part: the rows, and the run's metadata (JSON values) in the schema."""
    return pa.Table.from_pydict(cols, schema=SCHEMA.with_metadata({k: json.dumps(v) for k, v in metadata.items()}))
