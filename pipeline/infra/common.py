"""What every stage shares: the artifacts layout, atomic writes, config hashing, versions, errors."""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import tempfile
from dataclasses import asdict, is_dataclass
from pathlib import Path

from labels.store.connection import PART_GLOB, RUN_DIR_PREFIX, TRAJECTORY_PARTS
from labels.vocab import EPISODE_STEPS, EXACT_SIMS, GRANULARITIES, ON_POLICY_BACKBONES, SIMS, SUPPORTED_ENVS, TRAINING_ONLY_SIMS

PACKAGES = ("llm-ppo-driver", "highway-env", "gymnasium", "stable-baselines3", "torch", "duckdb", "pyarrow", "numpy")


class BadInput(Exception):
    """Bad usage or bad input: the CLI prints the message and exits with code 2."""


class Artifacts:
    """The folder layout under ``LLMPPO_HOME`` (docs/store.md)."""

    def __init__(self, home: str | Path) -> None:
        self.home = Path(home)

    @property
    def trajectories(self) -> Path:
        return self.home / "trajectories"

    def run_dir(self, run_id: str) -> Path:
        """The folder of one trajectory run's parts."""
        return self.trajectories / f"{RUN_DIR_PREFIX}{run_id}"

    def trajectory_runs(self) -> list[tuple[str, list[Path]]]:
        """Every trajectory run with parts, as (run id, its part files), in name order."""
        if not self.trajectories.exists():
            return []
        runs = [(d.name.removeprefix(RUN_DIR_PREFIX), sorted(d.glob(PART_GLOB)))
                for d in sorted(self.trajectories.glob(RUN_DIR_PREFIX + "*"))]
        return [(run_id, parts) for run_id, parts in runs if parts]

    def trajectory_parts(self) -> list[Path]:
        """Every trajectory part of the home."""
        return sorted(self.trajectories.glob(TRAJECTORY_PARTS))

    @property
    def store(self) -> Path:
        return self.home / "labels.duckdb"

    @property
    def models(self) -> Path:
        return self.home / "models"

    @property
    def runs(self) -> Path:
        return self.home / "runs"

    @property
    def logs(self) -> Path:
        """SB3 logger output (progress.csv, TensorBoard events) per model."""
        return self.home / "logs"

    @property
    def reports(self) -> Path:
        return self.home / "reports"

    def model(self, name: str) -> Path:
        return self.models / f"{name}.zip"

    def model_card(self, name: str) -> Path:
        return self.models / f"{name}.json"


def versions() -> dict[str, str]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "unknown"
    return out


def to_jsonable(obj) -> dict:
    d = asdict(obj) if is_dataclass(obj) else dict(obj)
    return json.loads(json.dumps(d, default=str))


def config_hash(obj, n: int = 10) -> str:
    """Short content hash of a config: canonical JSON (sorted keys, fixed separators)."""
    text = json.dumps(to_jsonable(obj) if not isinstance(obj, (str, bytes)) else obj, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:n]


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def model_identity(art: Artifacts, name: str) -> str:
    """What a saved model is, repeatably: its weights' hash (from its card) when the card
    describes this very file, else the file's own hash. Two identical trainings share it."""
    path, card_path = art.model(name), art.model_card(name)
    sha = file_sha256(path)
    try:
        card = json.loads(card_path.read_text())
    except (OSError, ValueError):
        return sha
    if card.get("model_sha256") == sha and card.get("weights_sha256"):
        return "weights:" + card["weights_sha256"]
    return sha


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write via a temp file in the same folder and rename: readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; the result should look like any other file
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n").encode())


def temp_path_for(path: Path) -> Path:
    """A hidden sibling name for writers that need a path (Parquet, SB3 zip); rename when done."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.parent / f".{path.name}.{os.getpid()}.tmp"


def check_env_and_sim(env_id: str, sim: str, *, trains: str | None = None, max_steps: int | None = None) -> None:
    """The env and simulator checks every stage config shares.

    A stage that trains passes ``trains``, its action type (retrain, an experiment's cells, the rollout's
    baseline, each round's retraining): it may train on EnvPool, if EnvPool serves this env, action type and
    step limit (trainer/envs/factory.py ``check_envpool``); never a silent fallback to another simulator. What
    a stage records (rollout and rounds episodes) or evaluates still runs on an exact simulator
    (``EXACT_SIMS``, ``exact_sim``); a stage that does not train (evaluate) takes an exact one only.
    """
    if env_id not in SUPPORTED_ENVS:
        raise BadInput(f"unknown env {env_id!r}; use one of {', '.join(SUPPORTED_ENVS)}")
    if sim not in SIMS:
        raise BadInput(f"unknown simulator {sim!r}; use one of {', '.join(SIMS)}")
    if sim in TRAINING_ONLY_SIMS and trains is None:
        raise BadInput(f"--sim {sim} is for training only (retrain, experiment, rollout, rounds); this stage "
                       f"runs on the exact core: use --sim {' or '.join(EXACT_SIMS)}")
    if sim in TRAINING_ONLY_SIMS:
        from trainer.envs.factory import check_envpool  # here: only a training on EnvPool pays for the import

        try:
            check_envpool(env_id, max_steps or EPISODE_STEPS, trains)
        except ValueError as exc:
            raise BadInput(str(exc)) from None


def check_positive(name: str, value: int) -> None:
    if value is None or value <= 0:
        raise BadInput(f"{name} must be a positive integer, got {value}")


MAX_EPISODE_STEPS = 1000
"""An upper bound on --max-steps: the paper's episodes have 30; a typo should not run for hours."""


def check_protocol(max_steps: int, seed: int | None = None, granularity: str | None = None) -> None:
    """The checks every stage shares beyond the env: episode length, seed, captioner granularity."""

    check_positive("max_steps", max_steps)
    if max_steps > MAX_EPISODE_STEPS:
        raise BadInput(f"max_steps must be at most {MAX_EPISODE_STEPS}, got {max_steps}")
    if seed is not None and seed < 0:
        raise BadInput(f"seed must be a non-negative integer, got {seed}")
    if granularity is not None and granularity not in GRANULARITIES:
        raise BadInput(f"unknown granularity {granularity!r}; use one of {', '.join(GRANULARITIES)}")


def check_model_name(name: str) -> None:
    """A model name is a relative path under models/: letters, digits, ``. _ - + =`` and / between parts.

    (``+`` and ``=`` appear in experiment cells such as ``exp/main/il+rs-s0-gamma=0.1``.)
    """
    allowed = set("._-+=")
    parts = name.split("/")
    if not name or any(not p or p in (".", "..") or p.startswith(".") or not all(c.isalnum() or c in allowed for c in p)
                       for p in parts):
        raise BadInput(f"bad model name {name!r}: use letters, digits and . _ - + = (and '/' between parts); "
                       "models are written under models/ only")


def check_n_envs(n_envs: int, algos: list[str], n_steps: int) -> None:
    """``--n-envs``: at least 1 and, where PPO trains, a divisor of its n_steps (each env's
    rollout is n_steps / n_envs, so an update sees as many steps as with 1)."""
    if n_envs < 1:
        raise BadInput(f"--n-envs must be at least 1, got {n_envs}")
    if set(algos) & set(ON_POLICY_BACKBONES) and n_steps % n_envs:
        raise BadInput(f"--n-envs must divide PPO's n_steps ({n_steps}), got {n_envs}")
