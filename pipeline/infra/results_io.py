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


COLUMNAR = ("evaluations",)
"""Blocks written as ``{"columns": [...], "rows": [[...], ...]}``: a protocol's thousands of evaluation rows
with their keys repeated on every row would pass the 2 MiB a tracked file may have."""


def _compact(v) -> str:
    return json.dumps(v, sort_keys=True, default=str, separators=(",", ":"))


def to_columns(rows: list[dict]) -> dict:
    """Row dicts as one column list and one value list per row (every row's keys, sorted)."""
    columns = sorted({k for r in rows for k in r})
    return {"columns": columns, "rows": [[r.get(c) for c in columns] for r in rows]}


def from_columns(block) -> list[dict]:
    """``to_columns``'s inverse; a list of row dicts (a file written before the columnar form) as it is."""
    if isinstance(block, dict) and set(block) == {"columns", "rows"}:
        return [dict(zip(block["columns"], row)) for row in block["rows"]]
    return block


def results_bytes(data: dict) -> bytes:
    """A results file's text: one compact JSON row per line (a grid's evaluations are thousands of rows, so the
    indented form would pass the 2 MiB a tracked file may have), still diffable row by row and plain JSON;
    the ``COLUMNAR`` blocks as a column list and a value list per line."""
    def value(k: str, v) -> str:
        if k in COLUMNAR and isinstance(v, list):
            block = to_columns(v)
            return ("{\"columns\": " + _compact(block["columns"]) + ", \"rows\": [\n"
                    + ",\n".join(_compact(r) for r in block["rows"]) + "\n]}")
        if isinstance(v, list):
            return "[\n" + ",\n".join(_compact(r) for r in v) + "\n]"
        return _compact(v)
    return ("{\n" + ",\n".join(f"{json.dumps(k)}: {value(k, data[k])}" for k in sorted(data)) + "\n}\n").encode()


def read_results(path: Path) -> dict:
    """A results file as ``export_experiment`` made it (``COLUMNAR`` blocks back to row dicts); BadInput if it is
    not one."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise BadInput(f"no results file {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BadInput(f"{path} is not a results file: {exc}") from None
    if not isinstance(data, dict):
        raise BadInput(f"{path} is not a results file")
    return data | {k: from_columns(data[k]) for k in COLUMNAR if k in data}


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
    data = read_results(path)
    art = Artifacts(cfg.home)
    try:
        with Store(art.store) as store:
            added = store.import_experiment(data)
    except StoreError as exc:
        raise BadInput(f"{path}: {exc}") from None
    log(f"results: imported {path} into {art.store} ({', '.join(f'{n} new {t}' for t, n in added.items())})")
    return added
