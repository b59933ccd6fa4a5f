"""State and action captioner: Kinematics observation -> discretised features -> caption -> state key.

The captioner is the hinge of the label cache: the teacher only ever sees the caption, so
a label is a pure function of (captioner version, caption, teacher, task, prompt version).
Everything here is a pure function of the observation and the captioner settings, so a
state key can be recomputed from a Parquet row alone, in any process.

Two granularities share one feature extractor:

- ``coarse`` (default): only what a driver needs to choose a meta-action (own lane, speed
  band, danger ahead, whether each side lane is usable). Few distinct keys, high hit rate.
- ``fine``: gap and closing-speed bands for each lane. More detail, far more keys. It shows
  only distinctions that can change a decision now (``fine_view``): a car we would not reach
  within 8 s is "not closing in" whether or not we creep up on it, and is shown only within
  50 m of our lane or 25 m of a side lane; a side lane blocked by a car beside us or one
  moving into it shows only that.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import asdict, dataclass, field

import numpy as np

from labels import vocab
from labels.vocab import DEFAULT_GRANULARITY

CAPTIONER_REVISION = 2
"""Coarse revision: time-to-collision and headway bands, cars approaching from behind in side
lanes, cars cutting in."""
REVISIONS = {"coarse": CAPTIONER_REVISION, "fine": 3}
"""Each granularity's revision, part of its version string (fine: ``fine_view``); a new revision
makes new keys, so a store's labels are never read under another one."""
GRANULARITIES = vocab.GRANULARITIES

# Normalisation of highway-env's Kinematics observation (normalize=True, absolute=False):
# x in [-5 * MAX_SPEED, 5 * MAX_SPEED] m, y in [-W * lanes, W * lanes] m and
# vx, vy in [-2 * MAX_SPEED, 2 * MAX_SPEED] m/s, all mapped to [-1, 1]; the other cars'
# rows are relative to the ego's (highway_env/envs/common/observation.py, normalize_obs).
X_RANGE_M = 200.0
VX_RANGE_MPS = 80.0
LANE_WIDTH_M = 4.0
VEHICLE_LENGTH_M = 5.0

# Band edges. Gaps are bumper to bumper [m]; times are [s]; speeds [m/s].
GAP_CLOSE_M = 10.0
GAP_NEAR_M = 25.0
GAP_MEDIUM_M = 50.0
TTC_IMMINENT_S = 3.0  # time to collision at today's closing speed: act now
TTC_SHORT_S = 8.0  # ... catching up: do not accelerate into it
CLOSING_MIN_MPS = 0.5  # below this a car is "at our speed", no time to collision
HEADWAY_MIN_S = 0.8  # gap / own speed below this is tailgating, whatever the closing speed
REAR_TTC_S = 3.0  # a car behind in a side lane that would reach us within this is "approaching fast"
BESIDE_BEHIND_M = -10.0  # a car whose centre is up to 10 m behind ours is "beside"
BESIDE_AHEAD_M = 10.0  # ... and up to 10 m ahead (centre to centre)
CUT_IN_AHEAD_M = 25.0  # a side-lane car up to this far ahead ...
CUT_IN_LATERAL_MPS = 1.0  # ... moving towards our lane faster than this is cutting in
CHANGING_LATERAL_MPS = 1.0  # our own lateral speed above this: a lane change is under way
SPEED_SLOW_MPS = 22.5  # DiscreteMetaAction's target speeds are 20, 25 and 30 m/s
SPEED_FAST_MPS = 27.5

# The action vocabulary lives in labels/vocab.py; re-exported for the captioner's users.
ACTION_NAMES, ACTION_SENTENCES = vocab.ACTION_NAMES, vocab.ACTION_SENTENCES


def action_sentence(action: int) -> str:
    """The sentence for one of the five DiscreteMetaAction actions (used in prompts and PRLL)."""
    return ACTION_SENTENCES[int(action)]


@dataclass(frozen=True)
class LaneView:
    """What the ego driver sees in one lane (own, left or right)."""

    exists: bool
    ahead_gap: str = "none"  # none | far | medium | near | close
    ahead_ttc: str = "none"  # none (not closing in) | long | short | imminent
    headway_short: bool = False  # own lane: the gap ahead is under HEADWAY_MIN_S at our speed
    rear: str = "none"  # side lanes: none | clear | approaching (a car behind would reach us soon)
    beside: bool = False  # a car next to us (or just behind), so a lane change would hit it
    cut_in: bool = False  # side lanes: a car just ahead is moving into our lane
    merging: bool = False  # side lanes: a car from the lane beyond, or the one just ahead of us, is moving into it


@dataclass(frozen=True)
class SceneFeatures:
    """Discretised scene, the single source of both captions and the rules teacher."""

    lanes_count: int
    lane: int  # 0 is the leftmost lane
    speed_band: str  # slow | moderate | fast
    speed_mps: int  # rounded to 5 m/s, only shown in the fine caption
    changing_lanes: bool  # we are already moving sideways (a lane change is under way)
    own: LaneView
    left: LaneView
    right: LaneView

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SceneFeatures":
        """``to_dict``'s inverse (the Parquet ``features`` column, the store's ``states.features``)."""
        lanes = {k: LaneView(**d[k]) for k in ("own", "left", "right")}
        return cls(d["lanes_count"], d["lane"], d["speed_band"], d["speed_mps"], d["changing_lanes"], **lanes)


@dataclass(frozen=True)
class CaptionerConfig:
    """Settings that change captions; every one of them is part of the version string."""

    lanes_count: int = 3
    """Lanes on the road; the observation's y normalisation depends on it."""
    granularity: str = DEFAULT_GRANULARITY
    """coarse | fine (see the module docstring)."""

    def __post_init__(self) -> None:
        if self.granularity not in GRANULARITIES:
            raise ValueError(f"unknown captioner granularity {self.granularity!r}; use one of {GRANULARITIES}")
        if self.lanes_count < 1:
            raise ValueError("lanes_count must be at least 1")

    @property
    def version(self) -> str:
        return f"cap{REVISIONS[self.granularity]}-{self.granularity}-{self.lanes_count}lanes"


def _gap_band(gap_m: float) -> str:
    if gap_m < GAP_CLOSE_M:
        return "close"
    if gap_m < GAP_NEAR_M:
        return "near"
    if gap_m < GAP_MEDIUM_M:
        return "medium"
    return "far"


def _ttc_band(gap_m: float, closing_mps: float) -> str:
    if closing_mps < CLOSING_MIN_MPS:
        return "none"
    ttc = max(gap_m, 0.0) / closing_mps
    if ttc < TTC_IMMINENT_S:
        return "imminent"
    if ttc < TTC_SHORT_S:
        return "short"
    return "long"


def _reaches_within(gap_m: float, closing_mps: float, seconds: float) -> bool:
    """Whether a car closing in at ``closing_mps`` covers the gap in under ``seconds`` (``_ttc_band``'s test)."""
    return not closing_mps < CLOSING_MIN_MPS and max(gap_m, 0.0) / closing_mps < seconds


def kinematics(obs: np.ndarray) -> np.ndarray:
    """The Kinematics part of a policy observation (5 x 5, flattened 25 floats, or a scene vector)."""
    return np.asarray(obs).reshape(-1)[: vocab.KINEMATICS_SIZE]


@dataclass
class _Neighbours:
    """What the observation's other rows say per relative lane (-1 left, 0 own, 1 right)."""

    ahead: dict[int, tuple[float, float]] = field(default_factory=dict)
    """Nearest car ahead: (gap [m], closing speed [m/s], positive when we are catching up)."""
    behind: dict[int, tuple[float, float]] = field(default_factory=dict)
    """Nearest car behind: (gap [m], closing speed [m/s], positive when it is catching up with us)."""
    beside: set[int] = field(default_factory=set)
    cut_in: set[int] = field(default_factory=set)
    merging: set[int] = field(default_factory=set)


def _neighbours(rows: np.ndarray, ego_y_m: float, y_range_m: float, lane: int) -> _Neighbours:
    """Per relative lane: nearest car ahead (gap, closing), nearest behind (gap, closing), flags."""
    ego = rows[0]
    n = _Neighbours()
    for row in rows[1:]:
        if row[0] < 0.5:
            continue
        dx = float(row[1] * X_RANGE_M)
        other_lane = round((ego_y_m + row[2] * y_range_m) / LANE_WIDTH_M)
        rel = other_lane - lane
        closing = -float(row[3] * VX_RANGE_MPS)  # positive when we are catching up
        lateral = float((row[4] + ego[4]) * VX_RANGE_MPS)  # its own lateral speed, + towards the right
        if rel in (-2, 2):
            if BESIDE_BEHIND_M < dx < CUT_IN_AHEAD_M and -np.sign(rel) * lateral > CUT_IN_LATERAL_MPS:
                n.merging.add(rel // 2)
            continue
        if rel not in (-1, 0, 1):
            continue
        if rel == 0 and 0 < dx < CUT_IN_AHEAD_M and abs(lateral) > CUT_IN_LATERAL_MPS:
            n.merging.add(int(np.sign(lateral)))  # the car ahead is leaving into that side lane
        if rel != 0 and BESIDE_BEHIND_M < dx < BESIDE_AHEAD_M:
            n.beside.add(rel)
        elif dx > 0:
            gap = dx - VEHICLE_LENGTH_M
            if rel not in n.ahead or gap < n.ahead[rel][0]:
                n.ahead[rel] = (gap, closing)
            if rel != 0 and dx < CUT_IN_AHEAD_M and -rel * lateral > CUT_IN_LATERAL_MPS:
                n.cut_in.add(rel)
        elif rel != 0:
            gap = -dx - VEHICLE_LENGTH_M
            if rel not in n.behind or gap < n.behind[rel][0]:
                n.behind[rel] = (gap, -closing)  # positive when it is catching up with us
    return n


def _lane_view(n: _Neighbours, rel: int, lane: int, lanes_count: int, speed: float) -> LaneView:
    """The lane at ``rel`` from ours, banded."""
    if not 0 <= lane + rel < lanes_count:
        return LaneView(exists=False)
    gap_band = ttc = "none"
    short = False
    if rel in n.ahead:
        gap, closing = n.ahead[rel]
        gap_band, ttc = _gap_band(gap), _ttc_band(gap, closing)
        short = rel == 0 and gap < HEADWAY_MIN_S * max(speed, 0.0)
    rear = "none"
    if rel != 0 and rel in n.behind:
        gap, closing = n.behind[rel]
        rear = "approaching" if _reaches_within(gap, closing, REAR_TTC_S) else "clear"
    return LaneView(True, gap_band, ttc, short, rear, rel in n.beside, rel in n.cut_in, rel in n.merging)


def extract_features(obs: np.ndarray, lanes_count: int) -> SceneFeatures:
    """Discretise one Kinematics observation (5 x 5, flattened 25 floats, or a scene vector's head)."""
    rows = np.asarray(kinematics(obs), dtype=np.float64).reshape(-1, vocab.KINEMATICS_SHAPE[1])
    y_range_m = LANE_WIDTH_M * lanes_count
    ego = rows[0]
    ego_y_m = ego[2] * y_range_m
    lane = int(min(max(round(ego_y_m / LANE_WIDTH_M), 0), lanes_count - 1))
    speed = float(ego[3] * VX_RANGE_MPS)
    speed_band = "slow" if speed < SPEED_SLOW_MPS else ("moderate" if speed < SPEED_FAST_MPS else "fast")
    n = _neighbours(rows, ego_y_m, y_range_m, lane)
    return SceneFeatures(
        lanes_count=lanes_count,
        lane=lane,
        speed_band=speed_band,
        speed_mps=int(5 * round(speed / 5)),
        changing_lanes=abs(float(ego[4] * VX_RANGE_MPS)) > CHANGING_LATERAL_MPS,
        own=_lane_view(n, 0, lane, lanes_count, speed),
        left=_lane_view(n, -1, lane, lanes_count, speed),
        right=_lane_view(n, 1, lane, lanes_count, speed),
    )


def fine_view(f: SceneFeatures) -> SceneFeatures:
    """What the fine caption shows (revision 3): ``f`` without distinctions no decision now needs.

    - A time to collision over 8 s reads "none": with a decision every second there are
      eight steps to react, so "closing in slowly" and "not closing in" ask the same now.
    - A car we would not reach within 8 s is shown only when it is near enough to matter:
      within 50 m in our lane (we follow it), within 25 m in a side lane (we would change in
      behind it). Beyond that the lane reads "clear", as the coarse caption has it: a lane
      change takes one to two seconds, and such a car is not in play.
    - A side lane blocked by a car beside us or one moving into it shows only that (and a
      car cutting into our lane, which our own lane needs): it cannot take us, whatever is ahead.

    Every merge keeps ``coarse_slots``, so the coarse decision (and the rules teacher, which
    parses it back) is the same from ``f`` and from ``fine_view(f)``; tests check it.
    """

    def lane(v: LaneView, side: bool) -> LaneView:
        if not v.exists:
            return v
        gap, ttc = v.ahead_gap, v.ahead_ttc
        if ttc == "long":
            ttc = "none"
        if side and (v.beside or v.merging):
            gap, ttc = "none", "none"
        if ttc == "none" and gap in (("far", "medium") if side else ("far",)):
            gap = "none"  # not in play: beyond 50 m (25 m in a side lane) and not reached within 8 s
        if gap == "none":
            ttc = "none"
        return LaneView(True, gap, ttc, v.headway_short, v.rear, v.beside, v.cut_in, v.merging)

    return SceneFeatures(f.lanes_count, f.lane, f.speed_band, f.speed_mps, f.changing_lanes,
                         lane(f.own, False), lane(f.left, True), lane(f.right, True))


# ---------------------------------------------------------------- coarse view
def ahead_state(own: LaneView, cut_in: bool = False) -> str:
    """What our own lane allows: close (act now) | closing (do not speed up) | clear.

    ``close``: under 10 m, a collision within 3 s, tailgating (under 0.8 s of headway) or a
    car cutting in. ``clear``: nobody within 50 m and nobody we would reach within 8 s.
    """
    if own.ahead_gap == "close" or own.ahead_ttc == "imminent" or own.headway_short or cut_in:
        return "close"
    if own.ahead_gap in ("none", "far") and own.ahead_ttc in ("none", "long"):
        return "clear"
    return "closing"


def side_state(v: LaneView) -> str:
    """Whether a side lane can take us now: none | free | blocked.

    Blocked by a car beside us, one moving into it from the lane beyond or from just ahead
    of us (two cars changing into the same lane collide), one approaching fast from behind, one under 10 m ahead,
    one we would reach within 3 s, or one 10-25 m ahead that we are catching up with.
    """
    if not v.exists:
        return "none"
    if v.beside or v.merging or v.rear == "approaching" or v.ahead_gap == "close" or v.ahead_ttc == "imminent":
        return "blocked"
    if v.ahead_gap == "near" and v.ahead_ttc == "short":
        return "blocked"
    return "free"


def coarse_slots(f: SceneFeatures) -> dict:
    """The coarse decision slots that the rules teacher and the coarse caption use."""
    return {
        "lanes_count": f.lanes_count,
        "lane": f.lane,
        "speed": f.speed_band,
        "changing": f.changing_lanes,
        "ahead": ahead_state(f.own, f.left.cut_in or f.right.cut_in),
        "left": side_state(f.left),
        "right": side_state(f.right),
    }


def lane_phrase(lane: int, lanes_count: int) -> str:
    if lanes_count == 1:
        return "only lane"
    if lane == 0:
        return "leftmost lane"
    if lane == lanes_count - 1:
        return "rightmost lane"
    if lanes_count == 3:
        return "middle lane"
    return f"lane {lane + 1} from the left"


AHEAD_PHRASES = {
    "clear": "the road ahead is clear",
    "closing": "you are following a slower or nearby car",
    "close": "a car is dangerously close ahead",
}
SIDE_PHRASES = {"none": "there is no lane", "free": "the lane is free", "blocked": "the lane is occupied"}
GAP_PHRASES = {"far": "more than 50 m ahead", "medium": "25 to 50 m ahead", "near": "10 to 25 m ahead",
               "close": "less than 10 m ahead"}
TTC_PHRASES = {
    "imminent": "we would hit it within 3 s",
    "short": "we would reach it in 3 to 8 s",
    "none": "we would not reach it within 8 s",
}
REVISION2_TTC_PHRASES = {"long": "we close in slowly (over 8 s)", "none": "not closing in"}
"""Fine revision 2's phrases, still parsed so that its stored captions read back."""
NO_CAR_PHRASES = {False: "clear (no car within 50 m, none we would reach within 8 s)",  # own lane
                  True: "clear (no car within 25 m, none we would reach within 8 s)"}  # side lane
REVISION2_NO_CAR = "no car ahead"
HEADWAY_PHRASE = "; we are tailgating (under 0.8 s)"
REAR_PHRASES = {"approaching": "; a faster car approaches from behind", "clear": "; a car behind, not close"}
BESIDE_PHRASE = "; a car right beside us"
MERGING_PHRASE = "; another car is moving into it"
CHANGING_PHRASES = {True: ", changing lanes", False: ""}
CUT_IN_PHRASE = "; it is cutting into our lane"


def _lane_sentence(name: str, v: LaneView, side: bool) -> str:
    if not v.exists:
        return f"{name}: there is no lane."
    if side and (v.beside or v.merging):
        text = ""  # fine_view: only what blocks it
    elif v.ahead_gap == "none":
        text = NO_CAR_PHRASES[side]
    else:
        text = f"a car {GAP_PHRASES[v.ahead_gap]}, {TTC_PHRASES[v.ahead_ttc]}"
    if v.cut_in:
        text += CUT_IN_PHRASE
    if v.headway_short:
        text += HEADWAY_PHRASE
    if v.rear != "none":
        text += REAR_PHRASES[v.rear]
    if v.beside:
        text += BESIDE_PHRASE
    if v.merging:
        text += MERGING_PHRASE
    return f"{name}: {text.removeprefix('; ')}."


def caption(f: SceneFeatures, granularity: str = DEFAULT_GRANULARITY) -> str:
    """Fixed-format English caption of the scene at the given granularity."""
    where = f"You are in the {lane_phrase(f.lane, f.lanes_count)} of {f.lanes_count} lanes"
    if granularity == "coarse":
        s = coarse_slots(f)
        return (
            f"{where}, driving at a {s['speed']} speed{CHANGING_PHRASES[s['changing']]}. "
            f"In your lane {AHEAD_PHRASES[s['ahead']]}. "
            f"To your left {SIDE_PHRASES[s['left']]}. "
            f"To your right {SIDE_PHRASES[s['right']]}."
        )
    if granularity == "fine":
        f = fine_view(f)
        return " ".join(
            [
                f"{where}, driving at about {f.speed_mps} m/s ({f.speed_band}){CHANGING_PHRASES[f.changing_lanes]}.",
                _lane_sentence("Your lane", f.own, side=False),
                _lane_sentence("Left lane", f.left, side=True),
                _lane_sentence("Right lane", f.right, side=True),
            ]
        )
    raise ValueError(f"unknown granularity {granularity!r}")


# ---------------------------------------------------------------- scene vector (policy observation)
SIDE_STATES = ("none", "free", "blocked")
AHEAD_STATES = tuple(AHEAD_PHRASES)
SPEED_BANDS = ("slow", "moderate", "fast")
GAP_BANDS = ("none", "far", "medium", "near", "close")
TTC_BANDS = ("none", "long", "short", "imminent")
REAR_STATES = ("none", "clear", "approaching")


def _one_hot(value, values: tuple) -> list[float]:
    return [float(value == v) for v in values]


def _lane_vector(v: LaneView) -> list[float]:
    return [float(v.exists), *_one_hot(v.ahead_gap, GAP_BANDS), *_one_hot(v.ahead_ttc, TTC_BANDS),
            float(v.headway_short), *_one_hot(v.rear, REAR_STATES), float(v.beside), float(v.cut_in), float(v.merging)]


def scene_vector(f: SceneFeatures, granularity: str = DEFAULT_GRANULARITY) -> np.ndarray:
    """The slots the caption of ``granularity`` is made of, one-hot (float32): what the teacher sees.

    coarse: lane, speed band, lane change under way, ahead state, left and right side state
    (``coarse_slots``); fine: lane, speed band, rounded speed (ordinal, /30 m/s), lane change,
    and each lane's gap, time-to-collision, rear and flag slots (``fine_view``'s features).
    """
    lane = _one_hot(f.lane, tuple(range(f.lanes_count)))
    if granularity == "coarse":
        s = coarse_slots(f)
        out = [*lane, *_one_hot(s["speed"], SPEED_BANDS), float(s["changing"]), *_one_hot(s["ahead"], AHEAD_STATES),
               *_one_hot(s["left"], SIDE_STATES), *_one_hot(s["right"], SIDE_STATES)]
    elif granularity == "fine":
        out = [*lane, *_one_hot(f.speed_band, SPEED_BANDS), f.speed_mps / 30.0, float(f.changing_lanes),
               *_lane_vector(f.own), *_lane_vector(f.left), *_lane_vector(f.right)]
    else:
        raise ValueError(f"unknown granularity {granularity!r}")
    return np.asarray(out, dtype=np.float32)


def state_key(version: str, caption_text: str) -> str:
    """Stable key of a caption: blake2b over canonical text, never Python's hash()."""
    return hashlib.blake2b(f"{version}\n{caption_text}".encode(), digest_size=16).hexdigest()


class Captioner:
    """Observation -> (caption, state key), configured once per road."""

    CACHE_SIZE = 256

    def __init__(self, config: CaptionerConfig | None = None) -> None:
        self.config = config or CaptionerConfig()
        self.version = self.config.version
        # In training every step's observation is keyed by each guidance wrapper and again by
        # the PRLL buffer; a small cache on the raw bytes makes that one caption per state.
        self._keys: dict[bytes, str] = {}

    def features(self, obs: np.ndarray) -> SceneFeatures:
        """The features the caption shows (fine: ``fine_view``), as stored beside each key."""
        f = extract_features(obs, self.config.lanes_count)
        return fine_view(f) if self.config.granularity == "fine" else f

    def caption(self, obs: np.ndarray) -> str:
        return caption(self.features(obs), self.config.granularity)

    def key(self, obs: np.ndarray) -> str:
        arr = np.ascontiguousarray(obs, dtype=np.float32)  # observations are float32 (env, Parquet)
        raw = arr.tobytes()
        key = self._keys.get(raw)
        if key is None:
            if len(self._keys) >= self.CACHE_SIZE:
                self._keys.clear()
            key = self._keys[raw] = state_key(self.version, self.caption(arr))
        return key

    def scene(self, obs: np.ndarray) -> np.ndarray:
        """The policy's ``scene`` observation: the flattened Kinematics observation, then ``scene_vector``
        of the features this captioner's caption shows (so the two can never disagree)."""
        head = np.asarray(kinematics(obs), dtype=np.float32)
        return np.concatenate([head, scene_vector(self.features(obs), self.config.granularity)])

    def describe(self, obs: np.ndarray) -> tuple[str, str, SceneFeatures]:
        f = self.features(obs)
        text = caption(f, self.config.granularity)
        return state_key(self.version, text), text, f


# ---------------------------------------------------------------- parsing
class CaptionParseError(ValueError):
    """The text is not a caption this captioner writes."""



_COARSE_RE = re.compile(
    r"You are in the (?P<lane>.+?) of (?P<n>\d+) lanes, driving at a (?P<speed>\w+) speed(?P<changing>, changing lanes)?\. "
    r"In your lane (?P<ahead>.+?)\. To your left (?P<left>.+?)\. To your right (?P<right>.+?)\.$"
)
_FINE_RE = re.compile(
    r"You are in the (?P<lane>.+?) of (?P<n>\d+) lanes, driving at about (?P<mps>-?\d+) m/s "
    r"\((?P<speed>\w+)\)(?P<changing>, changing lanes)?\. Your lane: (?P<own>.+?)\. Left lane: (?P<left>.+?)\. "
    r"Right lane: (?P<right>.+?)\.$"
)


def _reverse(table: dict, phrase: str, what: str):
    for value, text in table.items():
        if text == phrase:
            return value
    raise CaptionParseError(f"unknown {what} phrase {phrase!r}")


def _strip(text: str, suffix: str) -> tuple[str, bool]:
    return (text[: -len(suffix)], True) if text.endswith(suffix) else (text, False)


def _parse_lane(text: str) -> LaneView:
    if text == "there is no lane":
        return LaneView(exists=False)
    text = "; " + text  # a blocked side lane's sentence starts with its first flag
    text, merging = _strip(text, MERGING_PHRASE)
    text, beside = _strip(text, BESIDE_PHRASE)
    rear = "none"
    for value, phrase in REAR_PHRASES.items():
        text, found = _strip(text, phrase)
        rear = value if found else rear
    text, headway = _strip(text, HEADWAY_PHRASE)
    text, cut_in = _strip(text, CUT_IN_PHRASE)
    text = text.removeprefix("; ")
    if text in ("", REVISION2_NO_CAR, *NO_CAR_PHRASES.values()):
        return LaneView(True, rear=rear, beside=beside, cut_in=cut_in, headway_short=headway, merging=merging)
    if not text.startswith("a car ") or ", " not in text:
        raise CaptionParseError(f"unknown lane description {text!r}")
    gap_text, ttc_text = text[len("a car ") :].split(", ", 1)
    gap = _reverse(GAP_PHRASES, gap_text, "gap")
    old = ttc_text in REVISION2_TTC_PHRASES.values()
    ttc = _reverse(REVISION2_TTC_PHRASES if old else TTC_PHRASES, ttc_text, "time to collision")
    return LaneView(True, gap, ttc, headway, rear, beside, cut_in, merging)


def parse_caption(text: str) -> dict:
    """Recover the coarse decision slots from a caption of either granularity.

    The rules teacher works from this, so it sees exactly what an LLM would see.
    """
    for regex, fine in ((_COARSE_RE, False), (_FINE_RE, True)):
        m = regex.match(text.strip())
        if not m:
            continue
        n = int(m["n"])
        lanes = {lane_phrase(i, n): i for i in range(n)}
        if m["lane"] not in lanes:
            raise CaptionParseError(f"unknown lane {m['lane']!r}")
        if m["speed"] not in ("slow", "moderate", "fast"):
            raise CaptionParseError(f"unknown speed band {m['speed']!r}")
        slots = {"lanes_count": n, "lane": lanes[m["lane"]], "speed": m["speed"], "changing": bool(m["changing"])}
        if fine:
            own, left, right = (_parse_lane(m[k]) for k in ("own", "left", "right"))
            slots["ahead"] = ahead_state(own, left.cut_in or right.cut_in)
            slots["left"] = side_state(left)
            slots["right"] = side_state(right)
        else:
            slots["ahead"] = _reverse(AHEAD_PHRASES, m["ahead"], "ahead")
            slots["left"] = _reverse(SIDE_PHRASES, m["left"], "side lane")
            slots["right"] = _reverse(SIDE_PHRASES, m["right"], "side lane")
        return slots
    raise CaptionParseError(f"not a caption: {text[:80]!r}")
