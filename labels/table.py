"""The declared miss policy ``nearest``: a missed state borrows the label of the closest labelled one.

``LabelTable`` holds one teacher's labels for training. A miss adds nothing by default;
``--on-miss nearest`` fills it with the label of the labelled state whose caption is closest,
and every card, log and report counts those *nearest hits* apart from exact hits.

The distance is defined on what the caption shows, never on the raw observation, so it is
a function of the two state keys alone (and can be cached per key):

- ``coarse``: the slots of the coarse caption (``captioner.coarse_slots``): lane, speed
  band, lane change under way, ahead (clear < closing < close), left and right side lane
  (none | free | blocked).
- ``fine``: every feature of the fine caption (``captioner.fine_view``, what it shows):
  speed in 5 m/s steps, speed band, lane change under way, and for each of the three lanes
  its existence, gap band (none < far < medium < near < close), time-to-collision band
  (none < long < short < imminent; revision 3 shows no "long"), rear (none < clear <
  approaching) and the flags (tailgating, beside, cut-in, merging).

``distance = sum_f w_f * |ordinal_a(f) - ordinal_b(f)|`` over those features, where
categorical features count 0 or 1. The weights put safety first: what is ahead of us
(``ahead`` 4, own-lane gap and time-to-collision 4 each, a cut-in 4), then whether a side
lane can take us (side lane state 2; blocked-making flags 2), then speed and lane (1). A
tie goes to the smaller state key, so the choice is deterministic. The candidates are the
labelled states of the same captioner version (retraining refuses any other version).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from labels.caption.scene import (
    AHEAD_STATES,
    GAP_BANDS,
    REAR_STATES,
    SPEED_BANDS,
    TTC_BANDS,
    Captioner,
    SceneFeatures,
    coarse_slots,
)
from labels.teachers.gates import GATES

MISS_POLICIES = ("none", "nearest")
"""What a label miss gets in retraining: nothing (``none``), or the nearest labelled state's label."""

# (name, weight, kind): kind "cat" counts a difference as 1; otherwise kind is the feature's own
# ordinal scale (a tuple of its values in order) or "num" (the value itself). Each feature has its
# own scale: "close" is 2 on the coarse ahead scale but 4 on the gap scale.
COARSE_FEATURES = (
    ("lane", 1.0, "num"),
    ("speed", 1.0, SPEED_BANDS),
    ("changing", 1.0, "cat"),
    ("ahead", 4.0, AHEAD_STATES),
    ("left", 2.0, "cat"),
    ("right", 2.0, "cat"),
)


def _lane_features(prefix: str, own: bool) -> tuple:
    safety = 4.0 if own else 2.0
    return (
        (f"{prefix}.exists", 2.0, "cat"),
        (f"{prefix}.ahead_gap", safety, GAP_BANDS),
        (f"{prefix}.ahead_ttc", safety, TTC_BANDS),
        (f"{prefix}.headway_short", safety, "cat"),
        (f"{prefix}.rear", 2.0, REAR_STATES),
        (f"{prefix}.beside", 2.0, "cat"),
        (f"{prefix}.cut_in", 4.0, "cat"),
        (f"{prefix}.merging", 2.0, "cat"),
    )


FINE_FEATURES = (
    ("lane", 1.0, "num"),
    ("speed_mps", 0.2, "num"),  # 1 per 5 m/s step
    ("speed_band", 1.0, SPEED_BANDS),
    ("changing_lanes", 1.0, "cat"),
    *_lane_features("own", True),
    *_lane_features("left", False),
    *_lane_features("right", False),
)
FEATURES = {"coarse": COARSE_FEATURES, "fine": FINE_FEATURES}


def _ordinal(value, kind) -> float:
    """A value's position on its feature's own scale (``kind``), or the number itself (``"num"``)."""
    if kind == "num":
        return float(value)
    if value not in kind:
        raise ValueError(f"{value!r} is not on the scale {kind}")
    return float(kind.index(value))


def feature_values(f: SceneFeatures, granularity: str) -> dict:
    """Feature name -> value, for the features the caption of this granularity shows."""
    if granularity == "coarse":
        return coarse_slots(f)
    d = f.to_dict()
    flat = {k: d[k] for k in ("lane", "speed_mps", "speed_band", "changing_lanes")}
    for lane in ("own", "left", "right"):
        flat |= {f"{lane}.{k}": v for k, v in d[lane].items()}
    return flat


def vector(f: SceneFeatures, granularity: str) -> np.ndarray:
    """The weighted coordinates of a state: ordinals scaled by their weights, categories kept apart."""
    values = feature_values(f, granularity)
    out = []
    for name, weight, kind in FEATURES[granularity]:
        v = values[name]
        if kind == "cat":
            out.append((name, weight, str(v)))
        else:
            out.append((name, weight, weight * _ordinal(v, kind)))
    return out


def distance(a: SceneFeatures, b: SceneFeatures, granularity: str) -> float:
    """The documented distance between two states (see the module docstring)."""
    total = 0.0
    for (_, w, x), (_, _, y) in zip(vector(a, granularity), vector(b, granularity)):
        total += (w * (x != y)) if isinstance(x, str) else abs(x - y)
    return total


class NearestLabels:
    """Labelled states of one task -> the nearest one to a query state; cached per query key.

    :param features: state key -> its ``SceneFeatures`` (every key that has a label)
    :param granularity: which caption's features the distance compares
    """

    def __init__(self, features: dict[str, SceneFeatures], granularity: str) -> None:
        self.granularity = granularity
        self.keys = sorted(features)  # ties go to the smallest key: argmin returns the first
        spec = FEATURES[granularity]
        self._ord_cols = [i for i, (_, _, kind) in enumerate(spec) if kind != "cat"]
        self._cat_cols = [i for i, (_, _, kind) in enumerate(spec) if kind == "cat"]
        self._cat_weights = np.array([spec[i][1] for i in self._cat_cols])
        rows = [vector(features[k], granularity) for k in self.keys]
        self._ords = np.array([[r[i][2] for i in self._ord_cols] for r in rows], dtype=np.float64).reshape(
            len(rows), len(self._ord_cols))
        self._cats = np.array([[r[i][2] for i in self._cat_cols] for r in rows], dtype=object).reshape(
            len(rows), len(self._cat_cols))
        self._cache: dict[str, tuple[str, float] | None] = {}

    def __len__(self) -> int:
        return len(self.keys)

    def nearest(self, key: str, f: SceneFeatures) -> tuple[str, float] | None:
        """(labelled key, distance) closest to the state ``f`` whose key is ``key``; None if no labels."""
        if key in self._cache:
            return self._cache[key]
        if not self.keys:
            found = None
        else:
            q = vector(f, self.granularity)
            q_ord = np.array([q[i][2] for i in self._ord_cols], dtype=np.float64)
            q_cat = np.array([q[i][2] for i in self._cat_cols], dtype=object)
            d = np.abs(self._ords - q_ord).sum(axis=1) + ((self._cats != q_cat) * self._cat_weights).sum(axis=1)
            i = int(np.argmin(d))
            found = (self.keys[i], float(d[i]))
        self._cache[key] = found
        return found


@dataclass
class LabelTable:
    """The labels of one teacher, in memory: expert action and critic scores per state key."""

    captioner: Captioner
    expert: dict[str, int] = field(default_factory=dict)
    critic: dict[str, np.ndarray] = field(default_factory=dict)
    similarity: dict[str, np.ndarray] = field(default_factory=dict)
    """PRLL: T(s, .) per key, the max cosine of each action's sentence to the suggestions."""
    preferences: dict[str, np.ndarray] = field(default_factory=dict)
    """PRLL: yes/no per action under one preference."""
    suggestions: dict[str, tuple[tuple[str, ...], np.ndarray]] = field(default_factory=dict)
    """ELLM: per key, the suggestions' texts and their cosine to each action's sentence (k x 5)."""
    digest: str = ""
    on_miss: str = "none"
    """Miss policy (MISS_POLICIES)."""
    state_features: dict[str, SceneFeatures] = field(default_factory=dict)
    """Features of the labelled keys, the candidates of ``nearest`` (from the store's ``states``)."""
    gate: str | None = None
    """The gate PRLL's labels were asked under: its terms, and ``nearest`` for them, apply only inside it."""

    def __post_init__(self) -> None:
        if self.on_miss not in MISS_POLICIES:
            raise ValueError(f"unknown miss policy {self.on_miss!r}; use one of {', '.join(MISS_POLICIES)}")
        self._indexes: dict[str, NearestLabels] = {}
        self._borrowed: dict[tuple[str, str], str | None] = {}
        self._gate_cache: dict[str, bool] = {}

    def lookup(self, task: str, key: str, obs, gated: bool = False) -> tuple[object | None, str]:
        """The label of ``task`` (a field: expert | critic | similarity | preferences | suggestions) for the state
        ``obs`` whose key is ``key``: (label, "hit"), (the nearest labelled state's label, "nearest"),
        (None, "miss"), or, for a ``gated`` term outside the gate PRLL's labels were asked under,
        (None, "gated"): no term by design, counted apart so that a hit rate measures the labels that could
        exist. The gate comes first: a label another method asked for outside it does not reach PRLL."""
        if gated and self.gate is not None and obs is not None and not self._inside_gate(key, obs):
            return None, "gated"  # PRLL has no term here by design (not a miss: nothing to label)
        rows = getattr(self, task)
        row = rows.get(key)
        if row is not None:
            return row, "hit"
        if self.on_miss == "none" or not rows:
            return None, "miss"
        if (task, key) not in self._borrowed:  # the answer depends on the key alone: decide once
            self._borrowed[(task, key)] = self._nearest_key(task, key, self.captioner.features(obs))
        borrowed = self._borrowed[(task, key)]
        return (None, "miss") if borrowed is None else (rows[borrowed], "nearest")

    def _inside_gate(self, key: str, obs) -> bool:
        """Whether the state passes the gate PRLL's labels were asked under (decided once per key)."""
        inside = self._gate_cache.get(key)
        if inside is None:
            inside = self._gate_cache[key] = GATES[self.gate](coarse_slots(self.captioner.features(obs)))
        return inside

    def _nearest_key(self, task: str, key: str, f: SceneFeatures) -> str | None:
        if task not in self._indexes:
            self._indexes[task] = NearestLabels({k: self.state_features[k] for k in getattr(self, task)
                                                 if k in self.state_features}, self.captioner.config.granularity)
        found = self._indexes[task].nearest(key, f)
        return found[0] if found else None
