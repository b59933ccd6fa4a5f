"""Stage 2, label: ask the teacher once for every state key that has no label yet.

The pending keys come from SQL over the Parquet trajectories (an anti-join against the
label tables for this teacher and prompt version). Each key's observation is captioned
again (the captioner is a pure function, so the key must match; a mismatch means the
Parquet came from another captioner version and is refused).

Nothing paid for is lost: the stage holds the store's write lock for its whole run (a
second label run gets "store is busy"), appends every answer to a journal the moment it
arrives, commits answers in batches (one transaction each) and first replays whatever an
interrupted run left in the journal. Every call is recorded in ``teacher_calls``; a failed
call is not a label and is asked again only with ``--retry-failed``.

With the http teacher a preflight goes first (``HttpTeacher.preflight``): a server that is not
there, refuses the key or does not know the model stops the run before any state is sent.
The run's summary says whether every requested label now exists (``complete``); the CLI
exits 1 when one is missing, with the missing labels counted by the reason of their last
failed call.
"""

from __future__ import annotations

import asyncio
import json
import signal
import sys
import time
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import pyarrow.parquet as pq
from tqdm import tqdm

from labels import vocab
from labels.caption.scene import Captioner, CaptionerConfig, SceneFeatures, coarse_slots, state_key
from labels.similarity import fill_similarities
from labels.store import StoreError
from labels.teachers.base import MAX_SUGGESTIONS, PRLL_TASKS, TASKS, LabelRequest
from labels.teachers.gates import DEFAULT_GATE, GATES
from labels.teachers.gates import passes as gate_passes
from labels.teachers.http import HttpTeacher, HttpTeacherConfig, TeacherUnavailable
from labels.teachers.http_errors import error_message
from labels.teachers.journal import AnswerJournal
from labels.teachers.preferences import DEFAULT_PREFERENCE
from labels.teachers.preferences import resolve as resolve_preference
from labels.teachers.prompts import estimate_tokens
from labels.teachers.rules import RulesTeacher
from labels.vocab import split_call_task
from pipeline import defaults, trajectories
from pipeline.infra.common import (
    Artifacts,
    BadInput,
    atomic_write_bytes,
    atomic_write_json,
    check_positive,
    to_jsonable,
)
from pipeline.methods import label_plan
from pipeline.records import Stage, Store

TEACHERS = ("rules", "http")


@dataclass
class LabelConfig:
    """Settings of the label stage."""

    home: str = defaults.HOME
    """Artifacts folder (LLMPPO_HOME)."""
    teacher: str = "rules"
    """Teacher backend: rules (embedded, deterministic, not an LLM) or http (an OpenAI-compatible server)."""
    tasks: list[str] = field(default_factory=lambda: list(defaults.LABEL_TASKS))
    """Tasks to label: expert (one action per state), critic (a score per action), and for PRLL
    suggest (k suggestions, then their similarity to each action) and prefer (yes/no per action)."""
    k: int = 3
    """Suggestions per state (suggest)."""
    preferences: list[str] = field(default_factory=lambda: [DEFAULT_PREFERENCE])
    """Preferences to ask about (prefer), e.g. cautious-1, urgent-1."""
    gate: str = DEFAULT_GATE
    """Which states get the PRLL tasks: critical (default), danger-ahead or all."""
    for_methods: list[str] = field(default_factory=list)
    """Ask what these methods need (``--for il,rs,ellm,prll``): the union of their tasks, each state once per
    task; a PRLL task some method needs at every state (ELLM's suggest) is asked there, outside the gate too.
    Sets ``tasks`` and ``ungated``."""
    ungated: list[str] = field(default_factory=list)
    """PRLL tasks asked at every state whatever ``gate`` says (from ``for_methods``)."""
    batch_size: int = 64
    """Answers per committed transaction."""
    commit_seconds: float = 1.0
    """http teacher: commit what has arrived at least this often (the journal keeps it meanwhile)."""
    retry_failed: bool = False
    """Ask again for states whose earlier call failed."""
    dry_run: bool = False
    """Print how many calls and prompt tokens the run would make; call nothing."""
    export_batch: str | None = None
    """Write the pending requests as OpenAI Batch JSONL to this file instead of calling."""
    import_batch: str | None = None
    """Store the results of a batch run (OpenAI Batch / vllm run-batch output JSONL)."""
    http: HttpTeacherConfig = field(default_factory=HttpTeacherConfig)

    def validate(self) -> None:
        if self.teacher not in TEACHERS:
            raise BadInput(f"unknown teacher {self.teacher!r}; use one of {', '.join(TEACHERS)}")
        if self.for_methods:
            self.tasks, self.ungated = label_plan(self.for_methods)  # BadInput on an unknown method
            if not self.tasks:
                raise BadInput(f"{', '.join(self.for_methods)} read no labels: nothing to ask")
        bad_ungated = [t for t in self.ungated if t not in PRLL_TASKS]
        if bad_ungated:
            raise BadInput(f"only the PRLL tasks ({', '.join(PRLL_TASKS)}) have a gate, not {', '.join(bad_ungated)}")
        bad = [t for t in self.tasks if t not in TASKS]
        if bad or not self.tasks:
            raise BadInput(f"unknown task(s) {bad or self.tasks}; use one or more of {', '.join(TASKS)}")
        check_positive("batch_size", self.batch_size)
        if self.commit_seconds <= 0:
            raise BadInput("commit_seconds must be > 0")
        if not 1 <= self.k <= MAX_SUGGESTIONS:
            raise BadInput(f"k must be between 1 and {MAX_SUGGESTIONS}")
        if self.gate not in GATES:
            raise BadInput(f"unknown gate {self.gate!r}; use one of {', '.join(GATES)}")
        try:
            self.preferences = [resolve_preference(p) for p in self.preferences]
        except ValueError as exc:
            raise BadInput(str(exc)) from None
        if self.teacher == "http":
            self.http.k = self.k
            try:
                self.http.validate()
            except ValueError as exc:
                raise BadInput(str(exc)) from None
            if self.http.joint and not {"expert", "critic"} <= set(self.tasks):
                raise BadInput("--joint asks expert and critic in one call; use it with --tasks expert,critic")
        if (self.export_batch or self.import_batch) and self.teacher != "http":
            raise BadInput("batch files are for the http teacher (--teacher http --model NAME)")


def make_teacher(cfg: LabelConfig):
    if cfg.teacher == "rules":
        return RulesTeacher(k=cfg.k)
    return HttpTeacher(cfg.http)




def read_trajectory_metadata(art: Artifacts) -> list[dict]:
    """Validate every Parquet part (readable, right columns) and return each run's metadata."""
    files = art.trajectory_parts()
    if not files:
        raise BadInput(f"no trajectories under {art.trajectories}; run `llmppo rollout` first")
    runs: dict[str, dict] = {}
    for path in files:
        try:
            schema = pq.read_schema(path)
            pq.ParquetFile(path).metadata  # footer readable
        except Exception as exc:  # pyarrow raises several types for corrupt files
            raise BadInput(f"corrupt Parquet file {path}: {exc}") from None
        missing = set(trajectories.READ_BY_LABEL) - set(schema.names)
        if missing:
            raise BadInput(f"{path} lacks the columns {sorted(missing)}; it was not written by llmppo rollout")
        wrong = trajectories.wrong_types(schema)
        if wrong:
            raise BadInput(f"{path}: columns of the wrong type ({', '.join(f'{k} is {v}' for k, v in wrong.items())}; "
                           "obs must be list<float32>, state_key a string); it was not written by llmppo rollout")
        meta = {k.decode(): json.loads(v) for k, v in (schema.metadata or {}).items() if k != b"ARROW:schema"}
        runs.setdefault(path.parent.name, meta)
    return list(runs.values())


def check_one_captioner(runs: list[dict]) -> dict:
    versions = {m.get("captioner_version") for m in runs}
    if len(versions) != 1:
        raise BadInput(f"trajectories were written with several captioners {sorted(map(str, versions))}; "
                       "label one LLMPPO_HOME per captioner")
    return runs[0]


def captioner_for(art: Artifacts, runs: list[dict] | None = None) -> Captioner:
    meta = check_one_captioner(runs if runs is not None else read_trajectory_metadata(art))
    version = str(meta["captioner_version"])
    granularity = version.split("-")[1]
    if meta.get("env_id") not in vocab.LANES:
        raise BadInput(f"trajectories of env {meta.get('env_id')!r}; this program captions {', '.join(vocab.LANES)}")
    lanes = vocab.LANES[meta["env_id"]]
    captioner = Captioner(CaptionerConfig(lanes, granularity))
    if captioner.version != meta["captioner_version"]:
        raise BadInput(f"trajectories use captioner {meta['captioner_version']}, this program writes "
                       f"{captioner.version}; roll out again")
    return captioner


def pending_groups(store: Store, teacher, cfg: LabelConfig, retry_failed: bool) -> list[tuple]:
    """``(wire_task, preference, [(state_key, obs), ...])`` for each kind of call the run makes:
    the states without a label for it (SQL only, nothing captioned yet)."""
    joint = isinstance(teacher, HttpTeacher) and teacher.config.joint
    base = [t for t in cfg.tasks if t in ("expert", "critic")]
    groups = [("joint", base, None)] if joint and base else [(t, [t], None) for t in base]
    if "suggest" in cfg.tasks:
        groups.append(("suggest", ["suggest"], None))
    if "prefer" in cfg.tasks:
        groups += [("prefer", ["prefer"], p) for p in cfg.preferences]
    out = []
    for wire_task, tasks, preference in groups:
        call_task = vocab.call_task(wire_task, preference)
        out.append((wire_task, preference, store.pending_states(tasks, teacher.name, teacher.prompt_version(wire_task),
                                                                retry_failed, call_task=call_task,
                                                                preference=preference)))
    return out


def plan_requests(store: Store, teacher, captioner, cfg: LabelConfig,
                  gate_stats: dict | None = None, groups: list[tuple] | None = None) -> list[LabelRequest]:
    """The requests this run would send: one per (state, task), or one per state in joint mode.

    The PRLL tasks (suggest, prefer) are asked only for states inside the critical-step gate, unless
    ``cfg.ungated`` asks them at every state (``request_gate``).
    """
    groups = groups if groups is not None else pending_groups(store, teacher, cfg, cfg.retry_failed)
    requests, states, slots_of = [], {}, {}
    gate_stats = gate_stats if gate_stats is not None else {}
    for wire_task, preference, pending in groups:
        call_task = vocab.call_task(wire_task, preference)
        for key, obs, text, features_json in pending:
            if key not in states:
                states[key] = described_state(captioner, key, obs, text, features_json)
                slots_of[key] = coarse_slots(SceneFeatures.from_dict(states[key][3]))
            text, slots = states[key][2], slots_of[key]
            gate = request_gate(cfg, wire_task)
            if gate is not None and not gate_passes(gate, slots):
                gate_stats[call_task] = gate_stats.get(call_task, 0) + 1
                continue
            requests.append(LabelRequest(key, text, wire_task, preference, gate, slots))
    store.add_states(list(states.values()))
    return requests


def described_state(captioner: Captioner, key: str, obs, text: str | None, features_json: str | None) -> tuple:
    """A ``states`` row: the caption and features the rollout wrote beside the key, or, for a part written
    before it did, the observation captioned here. Either way the key must be the caption's."""
    if text is not None and features_json is not None:
        if state_key(captioner.version, text) != key:
            raise StoreError(f"state key {key} is not its caption's under {captioner.version}; the trajectories "
                             "were written by another captioner; roll out again")
        return key, captioner.version, text, json.loads(features_json)
    k, text, features = captioner.describe(obs)
    if k != key:
        raise StoreError(f"state key {key} does not match its observation's caption; the trajectories "
                         "were written by another captioner; roll out again")
    return key, captioner.version, text, features.to_dict()


def request_gate(cfg: LabelConfig, task: str) -> str | None:
    """The gate a request of ``task`` is asked under: None for expert and critic, ``all`` for a PRLL task asked
    at every state, else the run's gate."""
    if task not in PRLL_TASKS:
        return None
    return "all" if task in cfg.ungated else cfg.gate


def missing_requests(store: Store, teacher, cfg: LabelConfig) -> list[LabelRequest]:
    """The requested labels that do not exist (failed calls included), gated as the plan gates.

    Every pending state was captioned into ``states`` by the plan, so the stored captions do.
    """
    groups = pending_groups(store, teacher, cfg, retry_failed=True)
    keys = list({key for _, _, pending in groups for key, *_ in pending})
    captions, features = store.captions(keys), store.load_state_features(keys)
    out = []
    for wire_task, preference, pending in groups:
        for key, *_ in pending:
            slots = coarse_slots(features[key]) if key in features else None
            gate = request_gate(cfg, wire_task)
            if gate is not None and slots is not None and not gate_passes(gate, slots):
                continue
            out.append(LabelRequest(key, captions.get(key, ""), wire_task, preference, gate, slots))
    return out


class LabelInterrupted(KeyboardInterrupt):
    """Ctrl-C during the run, once the stage has said in one line what it stored and how to go on."""


def run(cfg: LabelConfig, log=print) -> dict:
    """Label every pending state (or, with ``dry_run``, ``export_batch`` or ``import_batch``, do that instead).

    Ctrl-C stores what has arrived, says in one line what is stored and how to go on, and raises
    ``LabelInterrupted`` (a KeyboardInterrupt); the next run asks only what is still missing.
    """
    cfg.validate()
    art = Artifacts(cfg.home)
    if cfg.import_batch:
        return import_batch(cfg, art, log)
    started = time.time()
    totals = {"calls": 0, "failed": 0, "labelled": 0, "prompt_tokens": 0, "completion_tokens": 0}
    run_id = None
    try:
        captioner = captioner_for(art)
        teacher = make_teacher(cfg)
        with Store(art.store) as store:
            journal = recover(store, art, log)
            requests, gated_out = plan_run(store, teacher, captioner, cfg, art, log)
            if cfg.dry_run:
                return dry_run_report(requests, teacher, log)
            if cfg.export_batch:
                return export_batch(requests, teacher, Path(cfg.export_batch), log)
            run_id, missing = label_requests(store, journal, teacher, requests, cfg, totals, log)
            counts = store.label_counts()
            distinct = store.distinct_trajectory_keys()
    except LabelInterrupted:
        raise
    except KeyboardInterrupt:
        log(f"label: interrupted after run {run_id} had stored all its calls; rerun the same command for its summary"
            if run_id else "label: interrupted before any teacher call; rerun the same command")
        raise LabelInterrupted from None
    summary = {"run_id": run_id, "teacher": teacher.name, **totals, "gated_out": gated_out,
               "distinct_state_keys": distinct,
               "structured": teacher.structured if isinstance(teacher, HttpTeacher) else None,
               "complete": not missing, "missing": missing,
               "store": counts, "seconds": round(time.time() - started, 2)}
    atomic_write_json(art.runs / f"{run_id}.json", {"config": to_jsonable(cfg), "summary": summary})
    log_summary(summary, cfg, asked=bool(requests), log=log)
    return summary


def plan_run(store: Store, teacher, captioner: Captioner, cfg: LabelConfig, art: Artifacts,
             log) -> tuple[list[LabelRequest], dict[str, int]]:
    """The requests of this run and the calls the gate saved; a live http teacher's server must answer first."""
    if not store.attach_trajectories(art.trajectories):
        raise BadInput(f"no trajectories under {art.trajectories}")
    gated_out: dict[str, int] = {}
    groups = pending_groups(store, teacher, cfg, cfg.retry_failed)
    live = isinstance(teacher, HttpTeacher) and not (cfg.dry_run or cfg.export_batch)
    if live and any(pending for _, _, pending in groups):
        try:
            asyncio.run(teacher.list_models())  # a server that is not there stops the run here, in seconds
        except TeacherUnavailable:
            store.record_run(f"{Stage.LABEL}-" + uuid.uuid4().hex[:10], Stage.LABEL,
                             to_jsonable(cfg) | {"teacher_name": teacher.name}, datetime.now(timezone.utc), "failed")
            raise
    requests = plan_requests(store, teacher, captioner, cfg, gated_out, groups)
    if gated_out:
        log(f"label: the {cfg.gate!r} gate keeps the PRLL tasks to critical steps: "
            + ", ".join(f"{n} {t} calls saved" for t, n in sorted(gated_out.items())))
    return requests, gated_out


def label_requests(store: Store, journal: AnswerJournal, teacher, requests: list[LabelRequest], cfg: LabelConfig,
                   totals: dict, log) -> tuple[str, dict[str, dict]]:
    """Ask, store, and fill the similarities, as one ``runs`` row; returns its id and the labels still missing.

    The row ends ``ok``, ``incomplete`` (labels missing), ``interrupted`` (Ctrl-C: then LabelInterrupted,
    after one line that says what is stored) or ``failed``.
    """
    run_id = f"{Stage.LABEL}-" + uuid.uuid4().hex[:10]
    store.start_run(run_id, Stage.LABEL, to_jsonable(cfg) | {"teacher_name": teacher.name})
    try:
        if requests and isinstance(teacher, HttpTeacher):
            _preflight(store, teacher, requests[0], totals, log)
            if asyncio.run(_ask_streaming(store, journal, teacher, requests[1:], cfg, totals)):
                raise KeyboardInterrupt
        elif requests:
            _ask_in_batches(store, teacher, requests, cfg, totals)
        if "suggest" in cfg.tasks:
            sim = fill_similarities(store, teacher.name, teacher.prompt_version("suggest"), log=log)
            if sim["states"]:
                log(f"label: similarity of the {vocab.N_ACTIONS} actions to the suggestions for {sim['states']} states "
                    f"({sim['embedded']} sentences embedded)")
        missing = missing_by_reason(store, teacher, missing_requests(store, teacher, cfg))
        store.finish_run(run_id, Stage.LABEL, "incomplete" if missing else "ok", totals["calls"])
    except KeyboardInterrupt:
        store.finish_run(run_id, Stage.LABEL, "interrupted", totals["calls"])
        log(interrupted_line(totals, len(requests)))
        raise LabelInterrupted from None
    except BaseException:
        store.finish_run(run_id, Stage.LABEL, "failed", totals["calls"])
        raise
    finally:
        journal.close()
    return run_id, missing


def interrupted_line(totals: dict, planned: int) -> str:
    """What an interrupted run stored, and how to go on: one line."""
    left = max(planned - totals["calls"], 0)
    failed = f", {totals['failed']} failed (--retry-failed asks them again)" if totals["failed"] else ""
    return (f"label: interrupted: {totals['calls']} of {planned} teacher calls stored ({totals['labelled']} labels"
            f"{failed}), every answer received is kept; rerun the same command to ask only the {left} left")


def recover(store: Store, art: Artifacts, log) -> AnswerJournal:
    """Store what an interrupted run received but did not commit, and mark killed runs abandoned."""
    journal = AnswerJournal(art.home / "labels.journal.jsonl")
    replayed = journal.replay(store)
    if replayed:
        log(f"label: recovered {replayed} answers an interrupted run had received but not committed")
    abandoned = store.abandon_stale_runs(Stage.LABEL)  # we hold the write lock: no other label run is alive
    if abandoned:
        log(f"label: marked {abandoned} earlier label run(s) that never finished (killed) as abandoned in `runs`")
    return journal


def log_summary(summary: dict, cfg: LabelConfig, asked: bool, log) -> None:
    """The run's closing lines: what it asked and cost, what the store holds, and what is missing."""
    missing, teacher, counts = summary["missing"], summary["teacher"], summary["store"]
    if not asked:
        if missing:
            log(f"label: 0 teacher calls: no state is new to {teacher}, but {_n_missing(missing)} requested "
                "labels are missing because their earlier calls failed (below); --retry-failed asks them again")
        else:
            log(f"label: every state already has a {teacher} label for {', '.join(cfg.tasks)}; 0 teacher calls")
    else:
        tokens = summary["prompt_tokens"] + summary["completion_tokens"]
        log(f"label: {summary['calls']} teacher calls ({summary['failed']} failed), {tokens} tokens "
            f"({summary['prompt_tokens']} prompt), {summary['seconds']:.1f} s; {summary['distinct_state_keys']} "
            f"distinct state keys in the trajectories; store has {counts['expert_actions']} expert, "
            f"{counts['critic_scores'] // 5} critic, {counts['action_similarity'] // 5} similarity and "
            f"{counts['preferences'] // 5} preference labels")
    if missing:
        log_missing(missing, log)


def _preflight(store, teacher: HttpTeacher, first: LabelRequest, totals: dict, log) -> None:
    """Check the server with the run's first request; keep that request's answer."""
    pre = asyncio.run(teacher.preflight(first))
    for note in pre.notes:
        log(f"label: note: {note}")
    how = f" (auto; refused {', '.join(teacher.rejected)})" if teacher.rejected else \
        " (auto)" if teacher.config.structured == "auto" else ""
    log(f"label: {teacher.config.base_url} answers; structured output: {pre.structured}{how}")
    _count(totals, store.add_answers(teacher.name, teacher.model, pre.answers), pre.answers)


NOT_ASKED = "not asked"
"""The reason of a missing label no call was made for (a run stopped before it)."""


def missing_by_reason(store: Store, teacher, missing: list[LabelRequest]) -> dict[str, dict]:
    """Missing labels by the reason of their last failed call: ``{reason: {"count", "first"}}``,
    most frequent first; ``first`` is the first such call's error (the server's words, truncated)."""
    items = [(vocab.call_task(r.task, r.preference), teacher.prompt_version(r.task), r.state_key) for r in missing]
    last = store.last_failures(teacher.name, items)
    out: dict[str, dict] = {}
    for item in items:
        reason, error = last.get(item, (NOT_ASKED, None))
        entry = out.setdefault(reason or "failed", {"count": 0, "first": error})
        entry["count"] += 1
    return dict(sorted(out.items(), key=lambda kv: -kv[1]["count"]))


def _n_missing(missing: dict[str, dict]) -> int:
    return sum(e["count"] for e in missing.values())


def log_missing(missing: dict[str, dict], log) -> None:
    failed = sum(e["count"] for r, e in missing.items() if r != NOT_ASKED)
    parts = []
    if failed:
        parts.append(f"{failed} after failed calls (--retry-failed asks them again)")
    if NOT_ASKED in missing:
        parts.append(f"{missing[NOT_ASKED]['count']} not asked yet (run again)")
    log(f"label: {_n_missing(missing)} requested labels are missing: {', '.join(parts)}")
    for reason, e in missing.items():
        first = f" (first: {error_message(e['first'], 200)})" if e["first"] else ""
        log(f"label:   {e['count']} {reason}{first}")


def _count(totals: dict, result: dict, answers) -> None:
    totals["calls"] += result["calls"]
    totals["failed"] += result["failed"]
    totals["labelled"] += result["labelled"]
    seen = set()
    for a in answers:
        if a.call_id in seen:
            continue
        seen.add(a.call_id)
        totals["prompt_tokens"] += a.prompt_tokens or 0
        totals["completion_tokens"] += a.completion_tokens or 0


def _ask_in_batches(store, teacher, requests, cfg, totals) -> None:
    bar = tqdm(total=len(requests), desc=f"label ({teacher.name})", unit="call", file=sys.stderr, disable=None)
    for start in range(0, len(requests), cfg.batch_size):
        batch = requests[start : start + cfg.batch_size]
        answers = teacher.answer(batch)
        _count(totals, store.add_answers(teacher.name, teacher.model, answers), answers)
        bar.update(len(batch))
    bar.close()


async def _ask_streaming(store, journal: AnswerJournal, teacher: HttpTeacher, requests, cfg, totals) -> bool:
    """Journal each answer on arrival; commit every batch_size answers or every second.

    Commits run in a worker thread, one at a time and in order, so requests keep flowing
    while DuckDB writes (~20 ms per 64 answers here); each committed batch's journal
    segment is deleted only after its transaction commits.

    Ctrl-C stops the calls in flight and sends no new one; the answers that had arrived
    are journaled and committed all the same, and it returns True (``CtrlC``).
    """
    bar = tqdm(total=len(requests), desc=f"label ({teacher.name})", unit="call", file=sys.stderr, disable=None)
    buffer: list = []
    last = time.monotonic()
    inflight: asyncio.Future | None = None

    def store_batch(batch, segment) -> None:
        _count(totals, store.add_answers(teacher.name, teacher.model, batch), batch)
        if segment is not None:
            segment.unlink(missing_ok=True)

    async def commit(wait: bool = False) -> None:
        nonlocal buffer, last, inflight
        if inflight is not None and (wait or buffer):
            await asyncio.shield(inflight)  # one commit at a time, in order; a cancelled wait does not drop it
            inflight = None
        if buffer:
            batch, buffer = buffer, []
            inflight = asyncio.ensure_future(asyncio.to_thread(store_batch, batch, journal.rotate()))
        if wait and inflight is not None:
            await asyncio.shield(inflight)
            inflight = None
        last = time.monotonic()

    ctrl_c = CtrlC(lambda: inflight)
    try:
        try:
            async for answers in teacher.stream(requests):
                journal.append(teacher.name, teacher.model, answers)
                buffer.extend(answers)
                bar.update(1)
                if len(buffer) >= cfg.batch_size or time.monotonic() - last >= cfg.commit_seconds:
                    await commit()
        except asyncio.CancelledError:
            if not ctrl_c.pressed:
                raise
        finally:
            await commit(wait=True)  # on Ctrl-C too: what arrived is kept
    except asyncio.CancelledError:  # a second Ctrl-C during that last commit: the journal keeps the rest
        if not ctrl_c.pressed:
            raise
    finally:
        ctrl_c.remove()
        bar.close()
    return ctrl_c.pressed > 0


class CtrlC:
    """SIGINT while the answers stream in: the first cancels the calls in flight (the stream's other
    tasks), so that the answers already queued still reach the journal and the store; a second cancels
    the run itself (what arrived is in the journal, which the next run replays); a third is Python's own."""

    def __init__(self, committing) -> None:
        self.pressed = 0
        self.committing = committing  # the commit in flight: never cancelled
        self.loop = asyncio.get_running_loop()
        self.main = asyncio.current_task()
        try:
            self.loop.add_signal_handler(signal.SIGINT, self._pressed)
            self.installed = True
        except (NotImplementedError, RuntimeError, ValueError):  # not the main thread, or no signals here
            self.installed = False

    def _pressed(self) -> None:
        self.pressed += 1
        if self.pressed == 1:
            for task in asyncio.all_tasks(self.loop):
                if task is not self.main and task is not self.committing():
                    task.cancel()
        else:
            self.remove()
            self.main.cancel()

    def remove(self) -> None:
        if self.installed:
            self.loop.remove_signal_handler(signal.SIGINT)
            self.installed = False


def dry_run_report(requests, teacher, log) -> dict:
    prompt_tokens = 0
    for r in requests:
        text = teacher.prompt_text(r.task, r.caption, r.preference) if isinstance(teacher, HttpTeacher) else r.caption
        prompt_tokens += estimate_tokens(text)
    by_task: dict[str, int] = {}
    for r in requests:
        by_task[r.task] = by_task.get(r.task, 0) + 1
    detail = ", ".join(f"{n} {t}" for t, n in sorted(by_task.items())) or "nothing to ask"
    log(f"label --dry-run: {len(requests)} calls to {teacher.name} ({detail}), about {prompt_tokens} prompt tokens; "
        "nothing was sent")
    return {"dry_run": True, "calls": len(requests), "by_task": by_task, "prompt_tokens_estimate": prompt_tokens}


def custom_id(task: str, prompt_version: str, state_key: str) -> str:
    return f"{task}|{prompt_version}|{state_key}"


def export_batch(requests, teacher: HttpTeacher, path: Path, log) -> dict:
    """OpenAI Batch JSONL (custom_id, method, url, body): OpenAI's Batch API and `vllm run-batch` take it."""
    lines = [json.dumps({"custom_id": custom_id(vocab.call_task(r.task, r.preference),
                                                 teacher.prompt_version(r.task), r.state_key),
                         "method": "POST", "url": "/v1/chat/completions",
                         "body": teacher.body(r.task, r.caption, r.preference)})
             for r in requests]
    atomic_write_bytes(path, ("\n".join(lines) + "\n" if lines else "").encode())
    log(f"label: wrote {len(lines)} requests to {path} (OpenAI Batch JSONL); store the results with --import-batch")
    return {"exported": len(lines), "path": str(path)}


def import_batch(cfg: LabelConfig, art: Artifacts, log) -> dict:
    """Validate a whole batch output file, then store its answers (order-independent, by custom_id)."""
    path = Path(cfg.import_batch)
    if not path.exists():
        raise BadInput(f"no such batch output file: {path}")
    teacher = HttpTeacher(cfg.http)
    entries = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
            task, pv, key = obj["custom_id"].split("|")
        except (json.JSONDecodeError, KeyError, ValueError, AttributeError):
            raise BadInput(f"{path}:{n}: not a batch output line with a custom_id of ours") from None
        if split_call_task(task)[0] not in ("expert", "critic", "joint", "suggest", "prefer"):
            raise BadInput(f"{path}:{n}: unknown task {task!r} in custom_id")
        entries.append((task, pv, key, obj))
    started = time.time()
    totals = {"calls": 0, "failed": 0, "labelled": 0, "prompt_tokens": 0, "completion_tokens": 0}
    with Store(art.store) as store:
        captions = store.captions([key for _, _, key, _ in entries])
        unknown = sorted({key for _, _, key, _ in entries if key not in captions})
        if unknown:
            raise BadInput(f"{len(unknown)} custom_ids name states this store does not have (first: {unknown[0]}); "
                           "import into the store the batch was exported from")
        answers = []
        for task, pv, key, obj in entries:
            resp = obj.get("response") or {}
            base_task, pref = split_call_task(task)
            req = LabelRequest(key, captions[key], base_task, pref)
            if obj.get("error") or resp.get("status_code") != 200:
                body_text = json.dumps(resp.get("body"))
                err = obj.get("error") or f"HTTP {resp.get('status_code')}: {error_message(body_text)}"
                answers += teacher.interpret(req, None, body_text[:2000], 1, 0.0,
                                             error=f"batch request failed: {err}", prompt_version=pv,
                                             reason="batch" if obj.get("error") else f"HTTP {resp.get('status_code')}")
            else:
                body = resp.get("body")
                answers += teacher.interpret(req, body, json.dumps(body), 1, 0.0, prompt_version=pv)
        already = store.existing_call_keys(teacher.name, [(a.wire_task or a.request.task, a.prompt_version,
                                                           a.request.state_key) for a in answers],
                                           ok_only=cfg.retry_failed)
        fresh = [a for a in answers if (a.wire_task or a.request.task, a.prompt_version, a.request.state_key) not in already]
        for start in range(0, len(fresh), cfg.batch_size):
            chunk = fresh[start : start + cfg.batch_size]
            _count(totals, store.add_answers(teacher.name, teacher.model, chunk), chunk)
        for pv in sorted({pv for t, pv, _, _ in entries if t == "suggest"}):
            fill_similarities(store, teacher.name, pv, log=log)
    log(f"label --import-batch: {len(entries)} results, {totals['calls']} stored ({totals['failed']} failed, "
        f"{len(answers) - len(fresh)} answers already stored) in {time.time() - started:.1f} s")
    return {"imported": totals["calls"], "failed": totals["failed"], "skipped": len(answers) - len(fresh)}
