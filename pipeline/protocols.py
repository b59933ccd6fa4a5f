"""Protocol files: an experiment declared before it runs (``protocols/<name>.toml``).

A protocol fixes what a claim rests on: the methods, the training seeds (each with data of its
own), the env, simulator and policy observation, the budgets, the held-out test episodes, the
statistics (the primary metric, the correction, the comparisons). ``llmppo experiment --protocol
FILE`` runs it (pipeline/stages/protocol.py). Loading checks every field and names the first one
that is wrong; nothing is written before that. The digest is of the parsed content, so editing a
protocol whose results exist is caught (a changed protocol needs a new name).
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

from labels.vocab import (
    DEFAULT_GRANULARITY,
    GRANULARITIES,
    POLICY_OBSERVATIONS,
    PROTOCOL_SEEDS,
    SIMS,
    SUPPORTED_ENVS,
    TEST,
)
from labels.teachers import degraded
from pipeline import methods
from pipeline.infra.common import BadInput
from trainer.algos.hyperparams import EXTRACTORS

METRICS = ("env_return",)
"""Primary metrics a protocol may declare: highway-env's own return (what tables rank by)."""
ALPHA = 0.05
"""The family-wise error rate of the report's Holm-corrected verdicts (pipeline/report/stats.py reads it)."""
CORRECTIONS = ("holm",)
"""Multiple-comparison corrections a protocol may declare (pipeline/report/stats.py)."""
COMPARISONS = ("each-vs-baseline", "best-vs-teacher")
"""The comparisons a protocol may declare: every method against the baseline; the best method against
the rules teacher via its labels."""

FIELDS = {
    "": {"name": str, "description": str, "methods": list, "seeds": list, "env": str, "sim": str,
         "policy_obs": str, "granularity": str, "teacher": str, "agreements": list, "teacher_draws": str, "placed": list, "budgets": dict,
         "evaluation": dict, "statistics": dict, "settings": dict},
    "budgets": {"timesteps": int, "rollout_episodes": int, "dagger_rounds": int, "dagger_episodes": int},
    "evaluation": {"seeds": str, "episodes": int, "curve_episodes": int, "curve_points": int, "planner_episodes": int},
    "statistics": {"metric": str, "correction": str, "alpha": float, "compare": list},
}
"""Every field of a protocol file by table ("" is the top level) and its TOML type."""
OPTIONAL = {"description": "", "granularity": DEFAULT_GRANULARITY, "teacher": "rules", "agreements": [],
            "teacher_draws": degraded.ONE, "placed": [], "settings": {}}
"""Fields a protocol may leave out, and their values then. ``agreements``: the teacher-quality sweep (each A
trains every guided method on ``noisy:<teacher>@<A>`` too, pipeline/stages/experiment.py ``AGREEMENT``);
``teacher_draws``: one noisy draw per A, or each training seed's own (labels/teachers/degraded.py ``DRAWS``);
``placed``: stored teachers (an LLM's committed labels) placed on that curve by their measured agreement only;
``settings``: every cell's guidance weights (``methods.ALL_SETTINGS``) and PPO's ``extractor`` where not the
defaults (pipeline/defaults.py), each part of the identity of the cells whose method uses it."""
SETTINGS = (*methods.ALL_SETTINGS, "extractor")
"""What a protocol's ``[settings]`` may set."""
TEXT_SETTINGS = ("beta_schedule", "preference", "extractor")
"""Those of them that are words; the others are numbers."""
UNDIGESTED = ("file", "agreements", "teacher_draws", "placed", "settings")
"""Fields left out of the digest while at their default: a protocol from before they existed keeps its digest."""


@dataclass(frozen=True)
class Protocol:
    """A parsed, checked protocol file."""

    name: str
    description: str
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    env: str
    sim: str
    policy_obs: str
    granularity: str
    teacher: str
    agreements: tuple[float, ...]
    teacher_draws: str
    placed: tuple[str, ...]
    timesteps: int
    rollout_episodes: int
    dagger_rounds: int
    dagger_episodes: int
    eval_episodes: int
    curve_episodes: int
    curve_points: int
    planner_episodes: int
    metric: str
    correction: str
    alpha: float
    compare: tuple[str, ...]
    settings: tuple[tuple[str, object], ...] = ()
    """``[settings]`` as sorted (name, value) pairs (hashable, so the protocol stays frozen)."""
    file: str = ""

    def digest(self) -> str:
        """sha256 of the content (not the path): a protocol edited after its results means a new name."""
        content = {k: v for k, v in asdict(self).items()
                   if k not in UNDIGESTED or (k != "file" and (list(v) if isinstance(v, tuple) else v) != OPTIONAL[k])}
        content.pop("settings", None)
        if self.settings:
            content["settings"] = dict(self.settings)
        return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()

    def identity(self) -> dict:
        """What the experiment's run row records of its protocol."""
        return {"name": self.name, "file": self.file, "sha256": self.digest(), "seeds": list(self.seeds)}


def _bad(field: str, why: str) -> BadInput:
    return BadInput(f"protocol field {field}: {why}")


def _typed(table: str, data: dict) -> None:
    """Unknown and missing fields, and wrong types, named."""
    spec = FIELDS[table]
    prefix = f"{table}." if table else ""
    for key in data:
        if key not in spec:
            raise _bad(prefix + key, f"unknown field; the fields of {'[' + table + ']' if table else 'the top level'} "
                                     f"are {', '.join(spec)}")
    for key, kind in spec.items():
        if key not in data:
            if not table and key in OPTIONAL:
                continue
            raise _bad(prefix + key, "missing")
        value = data[key]
        ok = isinstance(value, kind) and not (kind is int and isinstance(value, bool))
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            ok = True
        if not ok:
            raise _bad(prefix + key, f"must be a {kind.__name__}, got {value!r}")


def _check(p: Protocol, stem: str) -> None:
    if p.name != stem:
        raise _bad("name", f"{p.name!r} must equal the file's name ({stem}.toml), so that one name is one protocol")
    if not p.name.replace("-", "").replace("_", "").isalnum():
        raise _bad("name", f"{p.name!r}: use letters, digits, - and _")
    unknown = [m for m in p.methods if m not in methods.METHODS]
    if unknown or not p.methods:
        raise _bad("methods", f"unknown {', '.join(unknown) or '(none)'}; use {', '.join(methods.METHODS)}")
    if len(set(p.methods)) != len(p.methods) or methods.BASELINE not in p.methods:
        raise _bad("methods", "must be distinct and include baseline (every comparison is against it)")
    if len(set(p.seeds)) != len(p.seeds) or not all(isinstance(s, int) and s in PROTOCOL_SEEDS for s in p.seeds):
        raise _bad("seeds", f"must be distinct integers in {PROTOCOL_SEEDS.start}..{PROTOCOL_SEEDS.stop - 1} "
                            "(labels/vocab.py PROTOCOL_SEEDS: disjoint from every selection grid's seeds)")
    if len(p.seeds) < 2:
        raise _bad("seeds", "at least 2 training seeds: an interval needs a spread")
    for field, value, allowed in (("env", p.env, SUPPORTED_ENVS), ("sim", p.sim, SIMS),
                                  ("policy_obs", p.policy_obs, POLICY_OBSERVATIONS),
                                  ("granularity", p.granularity, GRANULARITIES), ("statistics.metric", p.metric, METRICS),
                                  ("statistics.correction", p.correction, CORRECTIONS)):
        if value not in allowed:
            raise _bad(field, f"unknown {value!r}; use one of {', '.join(allowed)}")
    if p.teacher != "rules":
        raise _bad("teacher", f"{p.teacher!r}: a protocol labels each seed's own data, which only the embedded rules "
                              "teacher does for free here; use rules")
    if not all(isinstance(a, (int, float)) and not isinstance(a, bool) and 0.0 <= a < 1.0 for a in p.agreements) \
            or len(set(p.agreements)) != len(p.agreements):
        raise _bad("agreements", f"{list(p.agreements)}: distinct numbers in [0, 1) (1 is the teacher itself, "
                                 "every protocol's default cells)")
    if p.agreements and not any(methods.get(m).uses_labels for m in p.methods):
        raise _bad("agreements", "no guided method to train on the noisy teachers")
    if not all(isinstance(t, str) and t for t in p.placed) or len(set(p.placed)) != len(p.placed) \
            or p.teacher in p.placed:
        raise _bad("placed", f"{list(p.placed)}: distinct names of stored teachers other than {p.teacher}")
    if p.teacher_draws not in degraded.DRAWS:
        raise _bad("teacher_draws", f"unknown {p.teacher_draws!r}; use one of {', '.join(degraded.DRAWS)}")
    if p.teacher_draws != degraded.ONE and not p.agreements:
        raise _bad("teacher_draws", "draws of what: declare agreements too")
    if p.placed and not p.agreements:
        raise _bad("placed", "a teacher is placed on the agreement curve: declare agreements too")
    for field in ("timesteps", "rollout_episodes", "dagger_rounds", "dagger_episodes", "eval_episodes",
                  "curve_episodes", "curve_points"):
        if getattr(p, field) <= 0:
            raise _bad(field.replace("eval_", "evaluation."), "must be a positive integer")
    if p.planner_episodes < 0 or p.planner_episodes > p.eval_episodes:
        raise _bad("evaluation.planner_episodes", "must be in 0..evaluation.episodes (the planner's episodes are the "
                                                  "first of the test episodes)")
    if p.eval_episodes > TEST.size:
        raise _bad("evaluation.episodes", f"at most {TEST.size} (the test seed range)")
    if p.alpha != ALPHA:
        raise _bad("statistics.alpha", f"{p.alpha}: the report tests at family-wise alpha {ALPHA} only "
                                       "(pipeline/report/stats.py ALPHA)")
    if sorted(p.compare) != sorted(COMPARISONS):
        raise _bad("statistics.compare", f"the report makes both comparisons, so declare both: {', '.join(COMPARISONS)}")


def _settings(raw: dict) -> tuple[tuple[str, object], ...]:
    for key, value in raw.items():
        if key not in SETTINGS:
            raise _bad(f"settings.{key}", f"unknown setting; use {', '.join(SETTINGS)}")
        text = key in TEXT_SETTINGS
        if (text and not isinstance(value, str)) or (not text and (isinstance(value, bool)
                                                                   or not isinstance(value, (int, float)))):
            raise _bad(f"settings.{key}", f"must be a {'string' if text else 'number'}, got {value!r}")
    if raw.get("extractor", EXTRACTORS[0]) not in EXTRACTORS:
        raise _bad("settings.extractor", f"unknown {raw['extractor']!r}; use one of {', '.join(EXTRACTORS)}")
    return tuple(sorted((k, float(v) if isinstance(v, int) else v) for k, v in raw.items()))


def load(path: str | Path) -> Protocol:
    """Parse and check a protocol file; BadInput names the first field that is wrong."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise BadInput(f"no protocol file {path}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise BadInput(f"{path} is not a TOML protocol file: {exc}") from None
    if path.suffix != ".toml":
        raise BadInput(f"{path}: a protocol file is protocols/<name>.toml")
    _typed("", raw)
    for table in ("budgets", "evaluation", "statistics"):
        _typed(table, raw[table])
    if raw["evaluation"]["seeds"] != TEST.name:
        raise _bad("evaluation.seeds", f"must be {TEST.name!r}: a protocol's results come from the held-out test "
                                       f"episodes ({TEST.base}+i), never from seeds a setting was chosen on")
    b, e, st = raw["budgets"], raw["evaluation"], raw["statistics"]
    p = Protocol(name=raw["name"], description=raw.get("description", ""), methods=tuple(raw["methods"]),
                 seeds=tuple(raw["seeds"]), env=raw["env"], sim=raw["sim"], policy_obs=raw["policy_obs"],
                 granularity=raw.get("granularity", OPTIONAL["granularity"]), teacher=raw.get("teacher", "rules"),
                 agreements=tuple(float(a) if isinstance(a, int) and not isinstance(a, bool) else a
                                  for a in raw.get("agreements", [])),
                 teacher_draws=raw.get("teacher_draws", OPTIONAL["teacher_draws"]),
                 placed=tuple(raw.get("placed", [])),
                 timesteps=b["timesteps"], rollout_episodes=b["rollout_episodes"], dagger_rounds=b["dagger_rounds"],
                 dagger_episodes=b["dagger_episodes"], eval_episodes=e["episodes"], curve_episodes=e["curve_episodes"],
                 curve_points=e["curve_points"], planner_episodes=e["planner_episodes"], metric=st["metric"],
                 correction=st["correction"], alpha=float(st["alpha"]), compare=tuple(st["compare"]),
                 settings=_settings(raw.get("settings", {})), file=path.as_posix())
    _check(p, path.stem)
    return p

