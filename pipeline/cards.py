"""Model cards and training identities, built in one place for every stage that saves a model.

A card (``models/<name>.json``) says what trained a model: its identity (``training``, compared to
decide whether a saved model is up to date), the versions, the teacher and labels it read, and the
files' digests. The rollout's baseline and ``retrain -m baseline`` share one identity, so either
reuses the other's model.
"""

from __future__ import annotations

import json
from pathlib import Path

from labels.table import MISS_POLICIES
from pipeline import methods
from pipeline.infra.common import Artifacts, BadInput, file_sha256, versions

UNRECORDED = {"on_miss": MISS_POLICIES[0], "kick_final": 0.0, "n_envs": 1}
"""Settings an identity (or a run's config) leaves out at these values: the behaviour before each setting
existed, so the models and runs from before it stay valid."""


def omit_unrecorded(d: dict) -> dict:
    """``d`` without the settings that are at their ``UNRECORDED`` value."""
    return {k: v for k, v in d.items() if not (k in UNRECORDED and v == UNRECORDED[k])}


def recorded(d: dict, name: str):
    """A setting of a recorded identity or config, its ``UNRECORDED`` value where it is left out."""
    return d.get(name, UNRECORDED.get(name))


def baseline_identity(*, env_id: str, timesteps: int, seed: int, max_steps: int, algo: str, algo_config,
                      policy_obs_identity: dict, n_envs: int = 1, sim_identity: dict | None = None) -> dict:
    """The training identity of a plain (unguided) model; ``n_envs`` only when not 1 (models
    trained before the setting existed stay valid), the simulator only when it is not exact
    (trainer/envs/factory.py ``sim_identity``: EnvPool and its version)."""
    return ({"method": "baseline", "env_id": env_id, "timesteps": timesteps, "seed": seed, "max_steps": max_steps,
             algo: algo_config.to_dict()} | methods.algo_identity(algo) | policy_obs_identity
            | omit_unrecorded({"n_envs": n_envs}) | (sim_identity or {}))


def model_card(*, name: str, training: dict, teacher: str | None, labels_digest: str | None, path: Path,
               weights_sha256: str, train_seconds: float, **details) -> dict:
    """A card: the identity and provenance every card has, with a stage's ``details`` between them."""
    return {"name": name, "training": training, "versions": versions(), "teacher": teacher,
            "labels_digest": labels_digest, **details, "train_seconds": round(train_seconds, 1),
            "model_sha256": file_sha256(path), "weights_sha256": weights_sha256}


def up_to_date_card(art: Artifacts, name: str, wanted: dict, labels_digest: str | None, wanted_curve: dict | None,
                    remedy: str):
    """The saved model's card if it was trained with this config, these labels and this curve, else None; a model
    file its card does not describe is an error (changed or corrupt)."""
    path, card_path = art.model(name), art.model_card(name)
    if not (path.exists() and card_path.exists()):
        return None
    card = json.loads(card_path.read_text())
    has_curve = wanted_curve is None or (card.get("learning_curve") or {}).get("spec") == wanted_curve
    if card.get("training") != wanted or card.get("labels_digest") != labels_digest or not has_curve:
        return None
    if file_sha256(path) != card.get("model_sha256"):
        raise BadInput(f"{path} does not match the sha256 its card {card_path.name} records (changed or "
                       f"corrupt); {remedy}")
    return card
