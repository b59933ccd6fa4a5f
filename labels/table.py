"""The declared miss policy ``nearest``: a missed state borrows the label of the closest labelled one.

Issue 15: a miss used to add nothing, silently, and the share of misses differed by method,
so methods were compared on different amounts of guidance. ``--on-miss nearest`` fills a
miss with the label of the labelled state whose caption is closest, and every card, log
and report counts those *nearest hits* apart from exact hits.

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

import numpy as np

from labels.caption.scene import LaneView, SceneFeatures, coarse_slots

SPEED_BANDS = ("slow", "moderate", "fast")
AHEAD = ("clear", "closing", "close")
SIDE = ("none", "free", "blocked")
GAPS = ("none", "far", "medium", "near", "close")
TTCS = ("none", "long", "short", "imminent")
REARS = ("none", "clear", "approaching")

# (name, weight, kind): kind "cat" counts a difference as 1; otherwise kind is the feature's own
# ordinal scale (a tuple of its values in order) or "num" (the value itself). Each feature has its
# own scale: "close" is 2 on the coarse ahead scale but 4 on the gap scale.
COARSE_FEATURES = (
    ("lane", 1.0, "num"),
    ("speed", 1.0, SPEED_BANDS),
    ("changing", 1.0, "cat"),
    ("ahead", 4.0, AHEAD),
    ("left", 2.0, "cat"),
    ("right", 2.0, "cat"),
)


def _lane_features(prefix: str, own: bool) -> tuple:
    safety = 4.0 if own else 2.0
    return (
        (f"{prefix}.exists", 2.0, "cat"),
        (f"{prefix}.ahead_gap", safety, GAPS),
        (f"{prefix}.ahead_ttc", safety, TTCS),
        (f"{prefix}.headway_short", safety, "cat"),
        (f"{prefix}.rear", 2.0, REARS),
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


def scene_from_dict(d: dict) -> SceneFeatures:
    """The ``states.features`` JSON of the store back into ``SceneFeatures``."""
    lanes = {k: LaneView(**d[k]) for k in ("own", "left", "right")}
    return SceneFeatures(d["lanes_count"], d["lane"], d["speed_band"], d["speed_mps"], d["changing_lanes"], **lanes)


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
