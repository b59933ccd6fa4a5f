"""Stage 2, label: ask the teacher once for every state key that has no label yet.

The pending keys come from SQL over the Parquet trajectories (anti-join against the label
tables for this teacher and prompt version). Each key's observation is captioned again
(the captioner is a pure function, so the key must match; a mismatch means the Parquet
was written by another captioner version and is refused). Answers are committed one
batch per transaction, every call recorded in ``teacher_calls``; a second run asks nothing.
"""

from __future__ import annotations

import json
import sys
import time
import uuid
from dataclasses import dataclass, field

import pyarrow.parquet as pq
from tqdm import tqdm

from labels.captioner import Captioner, CaptionerConfig
from labels.rules import RulesTeacher
from labels.store import LabelStore, StoreError
from labels.teacher import TASKS, LabelRequest
from pipeline.common import Artifacts, BadInput, atomic_write_json, check_positive, to_jsonable
from trainer.env import lanes_count

TEACHERS = ("rules",)


@dataclass
class LabelConfig:
    """Settings of the label stage."""

    home: str = "artifacts"
    """Artifacts folder (LLMPPO_HOME)."""
    teacher: str = "rules"
    """Teacher backend: rules (embedded, deterministic, not an LLM)."""
    tasks: list[str] = field(default_factory=lambda: ["expert", "critic"])
    """Tasks to label: expert (one action per state), critic (a score per action)."""
    batch_size: int = 64
    """Requests per teacher batch; each batch is committed in one transaction."""
    retry_failed: bool = False
    """Ask again for states whose earlier call failed."""

    def validate(self) -> None:
        if self.teacher not in TEACHERS:
            raise BadInput(f"unknown teacher {self.teacher!r}; use one of {', '.join(TEACHERS)}")
        bad = [t for t in self.tasks if t not in TASKS]
        if bad or not self.tasks:
            raise BadInput(f"unknown task(s) {bad or self.tasks}; use one or more of {', '.join(TASKS)}")
        check_positive("batch_size", self.batch_size)


def make_teacher(cfg: LabelConfig):
    if cfg.teacher == "rules":
        return RulesTeacher()
    raise BadInput(f"unknown teacher {cfg.teacher!r}")


def read_trajectory_metadata(art: Artifacts) -> list[dict]:
    """Validate every Parquet part (readable, right columns) and return each run's metadata."""
    files = sorted(art.trajectories.glob("run=*/part-*.parquet"))
    if not files:
        raise BadInput(f"no trajectories under {art.trajectories}; run `llmppo rollout` first")
    runs: dict[str, dict] = {}
    for path in files:
        try:
            schema = pq.read_schema(path)
            pq.ParquetFile(path).metadata  # footer readable
        except Exception as exc:  # pyarrow raises several types for corrupt files
            raise BadInput(f"corrupt Parquet file {path}: {exc}") from None
        missing = {"state_key", "obs", "run_id", "episode", "step"} - set(schema.names)
        if missing:
            raise BadInput(f"{path} lacks the columns {sorted(missing)}; it was not written by llmppo rollout")
        meta = {k.decode(): json.loads(v) for k, v in (schema.metadata or {}).items() if k != b"ARROW:schema"}
        runs.setdefault(path.parent.name, meta)
    return list(runs.values())


def run(cfg: LabelConfig, log=print) -> dict:
    cfg.validate()
    art = Artifacts(cfg.home)
    runs = read_trajectory_metadata(art)
    captioners = {m.get("captioner_version") for m in runs}
    if len(captioners) != 1:
        raise BadInput(f"trajectories were written with several captioners {sorted(map(str, captioners))}; "
                       "label one LLMPPO_HOME per captioner")
    meta = runs[0]
    granularity = str(meta["captioner_version"]).split("-")[1]
    captioner = Captioner(CaptionerConfig(lanes_count(meta["env_id"]), granularity))
    if captioner.version != meta["captioner_version"]:
        raise BadInput(f"trajectories use captioner {meta['captioner_version']}, this program writes "
                       f"{captioner.version}; roll out again")
    teacher = make_teacher(cfg)
    run_id = "label-" + uuid.uuid4().hex[:10]
    started = time.time()
    totals = {"calls": 0, "failed": 0, "labelled": 0}
    with LabelStore(art.store) as store:
        if not store.attach_trajectories(art.trajectories):
            raise BadInput(f"no trajectories under {art.trajectories}")
        store.start_run(run_id, "label", to_jsonable(cfg))
        try:
            for task in cfg.tasks:
                done = _label_task(store, teacher, captioner, task, cfg, totals, log)
                log(f"label: {task}: {done} new states asked" if done else
                    f"label: {task}: every state already has a {teacher.name} label; 0 teacher calls")
            store.finish_run(run_id, "label", "ok", totals["calls"])
        except BaseException:
            store.finish_run(run_id, "label", "failed", totals["calls"])
            raise
        counts = store.label_counts()
        distinct = store.distinct_trajectory_keys()
    seconds = time.time() - started
    summary = {"run_id": run_id, **totals, "distinct_state_keys": distinct, "store": counts, "seconds": round(seconds, 2)}
    atomic_write_json(art.runs / f"{run_id}.json", {"config": to_jsonable(cfg), "summary": summary})
    log(f"label: {totals['calls']} teacher calls ({totals['failed']} failed) in {seconds:.1f} s; "
        f"{distinct} distinct state keys in the trajectories; store has {counts['expert_actions']} expert "
        f"and {counts['critic_scores'] // 5} critic labels")
    return summary


def _label_task(store: LabelStore, teacher, captioner: Captioner, task: str, cfg: LabelConfig, totals: dict, log) -> int:
    pending = store.pending_states(task, teacher.name, teacher.prompt_version, cfg.retry_failed)
    if not pending:
        return 0
    requests, states = [], []
    for key, obs in pending:
        k, text, features = captioner.describe(obs)
        if k != key:
            raise StoreError(f"state key {key} does not match its observation's caption; the trajectories "
                             "were written by another captioner; roll out again")
        requests.append(LabelRequest(key, text, task))
        states.append((key, captioner.version, text, features.to_dict()))
    store.add_states(states)
    bar = tqdm(total=len(requests), desc=f"label {task}", unit="state", file=sys.stderr, disable=None)
    for start in range(0, len(requests), cfg.batch_size):
        batch = requests[start : start + cfg.batch_size]
        answers = teacher.answer(batch)
        result = store.add_answers(teacher.name, teacher.model, teacher.prompt_version, answers)
        totals["calls"] += result["calls"]
        totals["failed"] += result["failed"]
        totals["labelled"] += result["calls"] - result["failed"]
        bar.update(len(batch))
    bar.close()
    return len(requests)
