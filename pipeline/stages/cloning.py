"""The data of behaviour cloning (``bc``): every trajectory step whose state key has an expert label.

It reads the Parquet rows the rollout stage wrote (and, inside a labelling series, that
series' earlier rounds: ``RetrainConfig.data_runs``), keeps the steps whose key the label
table has, and turns each Kinematics observation into the policy's own observation with
the function its env uses (trainer/envs/factory.py ``policy_observation``). No env step is taken and
no teacher is called: the data cost the env steps of the runs that wrote it, which the card records.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import numpy as np
import pyarrow.parquet as pq

from pipeline.infra.common import Artifacts, BadInput
from trainer.envs.factory import policy_observation


@dataclass
class CloningData:
    obs: np.ndarray
    """Policy observations of the labelled steps."""
    actions: np.ndarray
    keys: list[str]
    runs: list[str]
    """The trajectory runs read."""
    env_steps: dict
    """What the data cost: ``rollouts`` (every step of the runs read) and ``policy_training`` (the
    steps that trained the baseline that rolled them out)."""

    @property
    def digest(self) -> str:
        """What the data is: the runs read and the labelled steps taken from them."""
        h = hashlib.sha256(json.dumps({"runs": self.runs, "steps": len(self.keys)}).encode())
        return h.hexdigest()[:16]


def trajectory_runs(art: Artifacts, captioner_version: str, data_runs: frozenset[str] | None) -> list[dict]:
    """The runs to read: their id, part files and ``_config.json``; by default the rollout stage's own (no
    ``round`` in their metadata, and no protocol seed's own rollout: ``data_seed``), else exactly ``data_runs``."""
    out = []
    for run_id, parts in art.trajectory_runs():
        meta = {k.decode(): json.loads(v) for k, v in (pq.read_schema(parts[0]).metadata or {}).items()
                if k != b"ARROW:schema"}
        if meta.get("captioner_version") != captioner_version:
            continue
        if (run_id not in data_runs) if data_runs is not None else ("round" in meta or "data_seed" in meta):
            continue
        try:
            config = json.loads((art.run_dir(run_id) / "_config.json").read_text())
        except (OSError, ValueError):
            config = {}
        out.append({"run_id": run_id, "parts": parts, "meta": meta, "config": config})
    return out


def load(art: Artifacts, table, policy_obs: str, data_runs: frozenset[str] | None = None) -> CloningData:
    """The labelled steps of the runs, as policy observations; BadInput when there are none."""
    runs = trajectory_runs(art, table.captioner.version, data_runs)
    if not runs:
        raise BadInput(f"no trajectories of captioner {table.captioner.version} under {art.trajectories}; "
                       "run `llmppo rollout` first")
    obs, actions, keys = [], [], []
    for run in runs:
        for part in run["parts"]:
            t = pq.read_table(part, columns=["obs", "state_key"])
            for o, key in zip(t.column("obs").to_numpy(zero_copy_only=False), t.column("state_key").to_pylist()):
                action = table.expert.get(key)
                if action is None:
                    continue
                obs.append(policy_observation(np.asarray(o, dtype=np.float32), policy_obs, table.captioner))
                actions.append(action)
                keys.append(key)
    cost = data_cost(runs)
    if not keys:
        raise BadInput(f"none of the {cost['rollouts']} trajectory steps has an expert label; run `llmppo label` "
                       "(task expert) first")
    return CloningData(np.stack(obs), np.asarray(actions, dtype=np.int64), keys, [r["run_id"] for r in runs], cost)


def data_cost(runs: list[dict]) -> dict:
    """The env steps behind trajectory runs: every step they hold (``rollouts``), and the training of
    each distinct baseline that rolled them out (``policy_training``, from the run's config)."""
    rollouts, baselines = 0, {}
    for run in runs:
        if run["meta"].get("kind") == "training-misses":  # states a learner met in training, not rolled out
            continue
        rollouts += sum(pq.ParquetFile(p).metadata.num_rows for p in run["parts"])
        if run["meta"].get("policy") == "baseline" or "data_seed" in run["meta"]:  # a protocol seed's own baseline
            config = run["config"].get("config") or {}
            baselines[run["meta"].get("weights_sha256")] = int(config.get("timesteps") or 0)
    return {"rollouts": rollouts, "policy_training": sum(baselines.values())}


def label_data_cost(art: Artifacts, captioner_version: str, data_runs: frozenset[str] | None = None) -> dict:
    """``data_cost`` of the rollout stage's runs (or of ``data_runs``: a protocol seed's own rollout), whose
    states a guided training's labels describe: a function of the training's own inputs. Labels that
    labelling rounds added cost their rounds more (the ``rounds`` table has their rollouts and their
    learners' training), not counted here."""
    return data_cost(trajectory_runs(art, captioner_version, data_runs))
