"""The shuffled-labels control (``llmppo label --teacher shuffled --from rules``).

Teacher ``shuffled:<source>`` gets the source teacher's expert actions and critic rows,
permuted across the state keys of each captioner version with a fixed seed: the same labels,
counted by action, on other states (a key's expert action and critic row come from one
source state when both tasks label the same keys). A method trained on them against one trained on the source shows what the
state-conditional content of the labels buys. It makes no teacher call; a second run
writes nothing unless the source's labels changed (then it is shuffled again, whole).
"""

from __future__ import annotations

import time
from datetime import datetime, timezone

import numpy as np

from labels.store import TASK_TABLES
from pipeline.infra.common import Artifacts, BadInput, config_hash
from pipeline.records import Stage, Store

PREFIX = "shuffled:"
SEED = 20261217
"""The permutation's seed: one control per source teacher."""
TASKS = {"expert": "action_name", "critic": "score"}
"""The tasks shuffled, and the column each one's label lives in beside its action (tables: TASK_TABLES)."""


def permutation(keys: list[str], seed: int = SEED) -> dict[str, str]:
    """Each key -> the key whose labels it gets (a seeded permutation of the sorted keys)."""
    ordered = sorted(keys)
    order = np.random.default_rng(seed).permutation(len(ordered))
    return {k: ordered[int(j)] for k, j in zip(ordered, order)}


def shuffled_rows(rows: list[tuple], seed: int = SEED) -> list[tuple]:
    """(state_key, action, value) rows with every key's rows moved onto another key."""
    by_key: dict[str, list[tuple]] = {}
    for key, action, value in rows:
        by_key.setdefault(key, []).append((action, value))
    moved = permutation(list(by_key), seed)
    return sorted((key, a, v) for key, source in moved.items() for a, v in by_key[source])


def run(home: str, source: str, log=print) -> dict:
    """Write teacher ``shuffled:<source>``; BadInput when the source has no expert or critic labels."""
    if not source or source.startswith(PREFIX):
        raise BadInput(f"--from names the teacher to shuffle (e.g. rules), got {source!r}")
    art = Artifacts(home)
    if not art.store.exists():
        raise BadInput(f"no label store at {art.store}; run `llmppo rollout` and `llmppo label` first")
    target, started = PREFIX + source, time.time()
    written: dict[str, int] = {}
    with Store(art.store) as store:
        found = False
        for task, column in TASKS.items():
            table = TASK_TABLES[task]
            for pv in store.prompt_versions(task, source):
                rows = store.con.execute(f"SELECT t.state_key, t.action, t.{column}, coalesce(s.captioner, '') "
                                         f"FROM {table} t LEFT JOIN states s USING (state_key) WHERE t.teacher = ? "
                                         "AND t.prompt_version = ?", [source, pv]).fetchall()
                found = found or bool(rows)
                by_captioner: dict[str, list[tuple]] = {}  # labels move only between states of one captioner
                for key, action, value, captioner in rows:
                    by_captioner.setdefault(captioner, []).append((key, action, value))
                moved = [r for group in by_captioner.values() for r in shuffled_rows(group)]
                changed = store.replace_labels(table, column, target, pv, moved)
                written[f"{task}/{pv}"] = len(rows) if changed else 0
        if not found:
            teachers = sorted(set(store.teachers("expert")) | set(store.teachers("critic")))
            raise BadInput(f"teacher {source!r} has no expert or critic labels to shuffle "
                           f"(the store has: {', '.join(teachers) or 'none'})")
        config = {"teacher": "shuffled", "teacher_name": target, "source": source, "seed": SEED, "tasks": list(TASKS)}
        store.record_run(f"{Stage.LABEL}-" + config_hash(config | {"written": written, "at": started}), Stage.LABEL, config,
                         datetime.fromtimestamp(started, timezone.utc), "ok", 0)
    done = ", ".join(f"{n} {k} rows" for k, n in written.items() if n) or "nothing (already up to date)"
    log(f"label: teacher {target}: {source}'s labels permuted across state keys (seed {SEED}); wrote {done}; "
        "0 teacher calls")
    return {"teacher": target, "written": written, "teacher_calls": 0}
