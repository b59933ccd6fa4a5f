"""Results files: an experiment's finished cells, curves and evaluations in a small JSON file.

Compute is what limits the evidence here (2 cores), so results must accumulate across
sessions and machines: ``export`` writes what the store holds for an experiment (no models,
no labels, no trajectories), ``import`` adds it to another home. An imported cell counts as
finished for ``llmppo experiment`` when its config and labels digest match (its model file
is not there: it was trained elsewhere), so a later run adds cells without redoing or
losing the earlier ones; ``llmppo report`` reads imported rows like any other.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from labels.store import StoreError
from pipeline import defaults
from pipeline.infra.common import Artifacts, BadInput, atomic_write_bytes
from pipeline.records import Store


@dataclass
class ResultsConfig:
    """Settings of ``llmppo results export|import``."""

    home: str = defaults.HOME
    experiment: str = "main"
    path: str = "results/main.json"
    """The results file to write (export) or read (import)."""


def results_bytes(data: dict) -> bytes:
    """A results file's text: one compact JSON row per line (a grid's evaluations are thousands of rows, so the
    indented form would pass the 2 MiB a tracked file may have), still diffable row by row and plain JSON."""
    def value(v) -> str:
        if isinstance(v, list):
            return "[\n" + ",\n".join(json.dumps(r, sort_keys=True, default=str, separators=(",", ":")) for r in v) + "\n]"
        return json.dumps(v, sort_keys=True, default=str, separators=(",", ":"))
    return ("{\n" + ",\n".join(f"{json.dumps(k)}: {value(data[k])}" for k in sorted(data)) + "\n}\n").encode()


def export(cfg: ResultsConfig, log=print) -> dict:
    art = Artifacts(cfg.home)
    if not art.store.exists():
        raise BadInput(f"no label store at {art.store}; nothing to export")
    with Store(art.store, read_only=True) as store:
        data = store.export_experiment(cfg.experiment)
    if not data["experiment_cells"]:
        raise BadInput(f"experiment {cfg.experiment!r} has no finished cells in {art.store}")
    atomic_write_bytes(Path(cfg.path), results_bytes(data))
    counts = {t: len(data[t]) for t in Store.RESULT_TABLES}
    log(f"results: wrote {cfg.path} ({', '.join(f'{n} {t}' for t, n in counts.items())})")
    return counts


def import_(cfg: ResultsConfig, log=print) -> dict:
    path = Path(cfg.path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise BadInput(f"no results file {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BadInput(f"{path} is not a results file: {exc}") from None
    if not isinstance(data, dict):
        raise BadInput(f"{path} is not a results file")
    art = Artifacts(cfg.home)
    try:
        with Store(art.store) as store:
            added = store.import_experiment(data)
    except StoreError as exc:
        raise BadInput(f"{path}: {exc}") from None
    log(f"results: imported {path} into {art.store} ({', '.join(f'{n} new {t}' for t, n in added.items())})")
    return added
