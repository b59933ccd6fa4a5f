"""Model cards and training identities, built in one place for every stage that saves a model.

A card (``models/<name>.json``) says what trained a model: its identity (``training``, compared to
decide whether a saved model is up to date), the versions, the teacher and labels it read, and the
files' digests. The rollout's baseline and ``retrain -m baseline`` share one identity, so either
reuses the other's model.
"""

from __future__ import annotations

from pathlib import Path

from pipeline import methods
from pipeline.infra.common import file_sha256, versions


def baseline_identity(*, env_id: str, timesteps: int, seed: int, max_steps: int, algo: str, algo_config,
                      policy_obs_identity: dict) -> dict:
    """The training identity of a plain (unguided) model."""
    return ({"method": "baseline", "env_id": env_id, "timesteps": timesteps, "seed": seed, "max_steps": max_steps,
             algo: algo_config.to_dict()} | methods.algo_identity(algo) | policy_obs_identity)


def model_card(*, name: str, training: dict, teacher: str | None, labels_digest: str | None, path: Path,
               weights_sha256: str, train_seconds: float, **details) -> dict:
    """A card: the identity and provenance every card has, with a stage's ``details`` between them."""
    return {"name": name, "training": training, "versions": versions(), "teacher": teacher,
            "labels_digest": labels_digest, **details, "train_seconds": round(train_seconds, 1),
            "model_sha256": file_sha256(path), "weights_sha256": weights_sha256}
