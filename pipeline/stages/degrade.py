"""Teachers of declared quality (``llmppo label --teacher noisy|biased --from TEACHER --agreement A``).

Teacher ``noisy:<source>@<A>`` (``biased:<source>:<ACTION>@<A>``) is made from the source teacher's
stored labels by the rules of ``labels/teachers/degraded.py``: at each state key the source's choice
is kept with probability A, else replaced by another action (by ACTION), every task the source
answered there following the new choice. It makes no teacher call (no ``teacher_calls`` rows, 0 LLM
cost); its labels keep the source's prompt versions, and its ``runs`` row (stage label) records the
source, A, the seed, the bias and the rules' version. The teacher is written whole in one transaction,
with that row; a second run that would write the same labels writes nothing (not even a row).
"""

from __future__ import annotations

import shlex
import time
from datetime import datetime, timezone

import pyarrow as pa

from labels.teachers import degraded
from labels.vocab import ACTION_NAMES, N_ACTIONS
from pipeline.infra.common import Artifacts, BadInput, config_hash
from pipeline.records import Stage, Store

TABLES = {  # table -> its columns after (state_key, teacher, prompt_version), before created_at
    "expert_actions": ("action", "action_name"),
    "critic_scores": ("action", "score"),
    "suggestions": ("rank", "text"),
    "action_similarity": ("action", "similarity", "encoder"),
    "preferences": ("preference", "action", "verdict"),
}
TASK_OF = {"expert_actions": "expert", "critic_scores": "critic", "suggestions": "suggest",
           "action_similarity": "suggest", "preferences": "prefer"}


def _rows(store: Store, table: str, teacher: str) -> list[tuple]:
    """(state_key, prompt_version, *columns) of one teacher's rows, sorted."""
    cols = ", ".join(("state_key", "prompt_version") + TABLES[table])
    return sorted(store.con.execute(f"SELECT {cols} FROM {table} WHERE teacher = ?", [teacher]).fetchall())


def _per_action(rows: list[tuple], value: int = 3) -> dict[str, dict[str, list]]:
    """pv -> key -> the five values (rows: key, pv, action, value...); keys without all five are left out."""
    out: dict[str, dict[str, dict[int, object]]] = {}
    for row in rows:
        out.setdefault(row[1], {}).setdefault(row[0], {})[int(row[2])] = row[value]
    return {pv: {k: [v[a] for a in range(N_ACTIONS)] for k, v in keys.items() if len(v) == N_ACTIONS}
            for pv, keys in out.items()}


class Source:
    """One teacher's stored labels, by task and prompt version."""

    def __init__(self, store: Store, teacher: str) -> None:
        self.expert: dict[str, dict[str, int]] = {}
        for key, pv, action, _ in _rows(store, "expert_actions", teacher):
            self.expert.setdefault(pv, {})[key] = int(action)
        self.critic = _per_action(_rows(store, "critic_scores", teacher))
        self.similarity = _per_action(_rows(store, "action_similarity", teacher))
        self.encoder = {(key, pv): enc for key, pv, _, _, enc in _rows(store, "action_similarity", teacher)}
        self.suggestions: dict[str, dict[str, list[str]]] = {}
        for key, pv, _rank, text in _rows(store, "suggestions", teacher):  # sorted: rank order per key
            self.suggestions.setdefault(pv, {}).setdefault(key, []).append(text)
        self.preferences: dict[str, dict[tuple[str, str], list[bool]]] = {}
        for key, pv, preference, action, verdict in _rows(store, "preferences", teacher):
            self.preferences.setdefault(pv, {}).setdefault((key, preference), [None] * N_ACTIONS)[int(action)] = verdict
        self.captioner = dict(store.con.execute(  # of the keys with suggestions: a donor shares its key's captioner
            "SELECT s.state_key, s.captioner FROM states s SEMI JOIN suggestions g ON g.state_key = s.state_key "
            "AND g.teacher = ?", [teacher]).fetchall())

    @property
    def empty(self) -> bool:
        """No expert or critic label: nothing to draw a choice from."""
        return not any(self.expert.values()) and not any(self.critic.values())

    def choice(self, key: str, pv: str) -> int | None:
        """The source's choice at ``key`` for labels under ``pv``: its expert action (under ``pv``, else its only
        expert prompt version), else its critic row's top action, else its similarity row's top action."""
        for by_pv, pick in ((self.expert, lambda v: v), (self.critic, degraded.top_action),
                            (self.similarity, degraded.top_action)):
            use = pv if pv in by_pv else next(iter(by_pv)) if len(by_pv) == 1 else None
            if use is not None and key in by_pv[use]:
                return pick(by_pv[use][key])
        return None


def derive(src: Source, kind: str, agreement: float, seed: int, bias: int | None) -> tuple[dict[str, list[tuple]], dict]:
    """The derived teacher's rows per table (as ``_rows`` reads them) and what was counted on the way."""
    def choose(key: str, s: int) -> int:
        return degraded.choose(kind, key, s, agreement, seed, bias)

    out: dict[str, list[tuple]] = {t: [] for t in TABLES}
    stats = {"keys": 0, "agree": 0, "no_donor": 0}
    for pv, labels in src.expert.items():
        for key, s in labels.items():
            c = choose(key, s)
            out["expert_actions"].append((key, pv, c, ACTION_NAMES[c]))
            stats["keys"] += 1
            stats["agree"] += c == s
    for pv, rows in src.critic.items():
        for key, scores in rows.items():
            s = src.choice(key, pv)
            out["critic_scores"].extend((key, pv, a, v) for a, v in enumerate(degraded.critic_row(scores, s, choose(key, s))))
    for pv, rows in src.preferences.items():
        for (key, preference), verdicts in rows.items():
            if any(v is None for v in verdicts):
                continue  # an incomplete row is no answer (LabelIO._per_action leaves it out too)
            s = src.choice(key, pv)
            row = verdicts if s is None else degraded.verdict_row(verdicts, s, choose(key, s))
            out["preferences"].extend((key, pv, preference, a, v) for a, v in enumerate(row))
    for pv, texts in src.suggestions.items():
        donors: dict[tuple[str, int], list[str]] = {}  # (captioner, source choice) -> keys with suggestions
        for key in texts:
            s = src.choice(key, pv)
            if s is not None:
                donors.setdefault((src.captioner.get(key, ""), s), []).append(key)
        for key in sorted(set(texts) | set(src.similarity.get(pv, {}))):
            s = src.choice(key, pv)
            c = s if s is None else choose(key, s)
            giver = key if c == s else degraded.pick_donor(key, donors.get((src.captioner.get(key, ""), c), []),
                                                           agreement, seed)
            if giver is None:
                stats["no_donor"] += 1
                continue
            out["suggestions"].extend((key, pv, r, t) for r, t in enumerate(texts.get(giver, [])))
            if giver in src.similarity.get(pv, {}):
                enc = src.encoder[(giver, pv)]
                out["action_similarity"].extend((key, pv, a, v, enc) for a, v in enumerate(src.similarity[pv][giver]))
    return {t: sorted(rows) for t, rows in out.items()}, stats


def _write(store: Store, teacher: str, rows: dict[str, list[tuple]]) -> None:
    """Replace every row of ``teacher`` in the label tables with ``rows`` (inside the caller's transaction)."""
    now = datetime.now(timezone.utc)
    for table, cols in TABLES.items():
        store.con.execute(f"DELETE FROM {table} WHERE teacher = ?", [teacher])
        if not rows[table]:
            continue
        names = ("state_key", "prompt_version") + cols
        batch = pa.table({n: [r[i] for r in rows[table]] for i, n in enumerate(names)})
        store.con.register("_derived", batch)
        try:
            store.con.execute(f"INSERT INTO {table} (state_key, teacher, prompt_version, {', '.join(cols)}, created_at) "
                              f"SELECT state_key, ?, prompt_version, {', '.join(cols)}, ? FROM _derived", [teacher, now])
        finally:
            store.con.unregister("_derived")


def _command(kind: str, source: str, agreement: float, seed: int, bias: int | None) -> str:
    return (f"llmppo label --teacher {kind} --from {shlex.quote(source)}"
            + (f" --bias {ACTION_NAMES[bias]}" if bias is not None else "")
            + f" --agreement {degraded.agreement_text(agreement)}"
            + (f" --seed {seed}" if seed != degraded.DEFAULT_SEED else ""))


def check(kind: str, source: str, agreement, bias: str | None, seed: int) -> tuple[float, int | None]:
    """The arguments checked (BadInput): A as a float and the bias as an action index."""
    if kind not in degraded.KINDS:
        raise BadInput(f"unknown derived teacher {kind!r}; use {' or '.join(degraded.KINDS)}")
    if not source:
        raise BadInput(f"--teacher {kind} needs --from TEACHER (the stored teacher to degrade, e.g. rules)")
    if agreement is None:
        raise BadInput(f"--teacher {kind} needs --agreement A (the share of states that keep the source's choice)")
    try:
        agreement = degraded.check_agreement(agreement)
        if kind == degraded.BIASED:
            if bias is None:
                raise ValueError(f"--teacher biased needs --bias ACTION (one of {', '.join(ACTION_NAMES)})")
            action = degraded.bias_action(bias)
        elif bias is not None:
            raise ValueError("--bias goes with --teacher biased")
        else:
            action = None
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise BadInput(f"--seed must be a non-negative integer, got {seed!r}")
    return agreement, action


def run(home: str, kind: str, source: str, agreement, bias: str | None = None, seed: int = degraded.DEFAULT_SEED,
        log=print) -> dict:
    """Write teacher ``noisy:<source>@<A>`` or ``biased:<source>:<ACTION>@<A>``; BadInput (nothing written) on
    A outside [0, 1], an unknown bias action, or a source without expert or critic labels."""
    agreement, action = check(kind, source, agreement, bias, seed)
    target = degraded.teacher_name(kind, source, agreement, action, seed)
    if source == target:
        raise BadInput(f"--from {source!r} is the teacher this would write")
    art = Artifacts(home)
    if not art.store.exists():
        raise BadInput(f"no label store at {art.store}; run `llmppo rollout` and `llmppo label` first")
    started = time.time()
    with Store(art.store) as store:
        src = Source(store, source)
        if src.empty:
            teachers = sorted(set(store.teachers("expert")) | set(store.teachers("critic")))
            raise BadInput(f"teacher {source!r} has no expert or critic labels to degrade "
                           f"(the store has: {', '.join(teachers) or 'none'})")
        wanted, stats = derive(src, kind, agreement, seed, action)
        changed = any(_rows(store, t, target) != rows for t, rows in wanted.items())
        written = {t: len(rows) if changed else 0 for t, rows in wanted.items() if rows}
        if changed:
            config = {"teacher": kind, "teacher_name": target, "source": source, "agreement": agreement, "seed": seed,
                      "bias": ACTION_NAMES[action] if action is not None else None,
                      "derivation": degraded.DERIVATION, "tasks": sorted({TASK_OF[t] for t in written}),
                      "command": _command(kind, source, agreement, seed, action)}
            config |= {k: v for k, v in (store.label_settings(source) or {}).items()
                       if {"suggest", "prefer"} & set(config["tasks"])}  # PRLL's gate: retrain reads it per teacher
            with store.transaction():
                _write(store, target, wanted)
                store.record_run(f"{Stage.LABEL}-" + config_hash(config | {"written": written, "at": started}),
                                 Stage.LABEL, config, datetime.fromtimestamp(started, timezone.utc), "ok", 0)
    measured = stats["agree"] / stats["keys"] if stats["keys"] else None
    done = ", ".join(f"{n} {t} rows" for t, n in written.items() if n) or "nothing (already up to date)"
    what = (f"the choice of {source} kept with probability {degraded.agreement_text(agreement)}"
            + (f", else {ACTION_NAMES[action]}" if action is not None else ", else another action"))
    agree = f"; agrees with {source} on {stats['agree']}/{stats['keys']} expert keys ({measured:.1%})" if stats["keys"] else ""
    gap = f"; {stats['no_donor']} keys without a donor for their suggestions" if stats["no_donor"] else ""
    log(f"label: teacher {target}: {what} (seed {seed}){agree}{gap}; wrote {done}; 0 teacher calls")
    return {"teacher": target, "written": written, "teacher_calls": 0, "agreement": measured,
            "expert_keys": stats["keys"], "no_donor": stats["no_donor"]}


def derive_named(home: str, teacher: str, log=print) -> dict:
    """Write (or bring up to date: new keys of the source) the derived teacher named ``teacher``
    (``noisy:rules@0.80``); what ``run`` returns. BadInput for a name that is no derived teacher's."""
    parsed = degraded.parse_name(teacher)
    if parsed is None:
        raise BadInput(f"{teacher!r} is no derived teacher's name (noisy:<source>@<A>, biased:<source>:<ACTION>@<A>)")
    kind, source, agreement, bias, seed = parsed
    return run(home, kind, source, agreement, ACTION_NAMES[bias] if bias is not None else None, seed, log=log)
