"""State and action captioner: Kinematics observation -> discretised features -> caption -> state key.

The captioner is the hinge of the label cache: the teacher only ever sees the caption, so
a label is a pure function of (captioner version, caption, teacher, task, prompt version).
Everything here is a pure function of the observation and the captioner settings, so a
state key can be recomputed from a Parquet row alone, in any process.

Two granularities share one feature extractor:

- ``coarse`` (default): only what a driver needs to choose a meta-action (own lane, speed
  band, danger ahead, whether each side lane is usable). Few distinct keys, high hit rate.
- ``fine``: gap and closing-speed bands for each lane. More detail, far more keys.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import asdict, dataclass

import numpy as np

CAPTIONER_REVISION = 1
GRANULARITIES = ("coarse", "fine")

# Normalisation of highway-env's Kinematics observation (normalize=True, absolute=False):
# x in [-5 * MAX_SPEED, 5 * MAX_SPEED] m, y in [-W * lanes, W * lanes] m and
# vx, vy in [-2 * MAX_SPEED, 2 * MAX_SPEED] m/s, all mapped to [-1, 1]
# (highway_env/envs/common/observation.py, KinematicObservation.normalize_obs).
X_RANGE_M = 200.0
VX_RANGE_MPS = 80.0
LANE_WIDTH_M = 4.0
VEHICLE_LENGTH_M = 5.0

# Band edges, in metres of bumper-to-bumper gap and m/s of closing speed.
GAP_CLOSE_M = 12.0
GAP_NEAR_M = 30.0
GAP_MEDIUM_M = 60.0
BESIDE_BEHIND_M = -10.0  # a car whose centre is up to 10 m behind ours is "beside"
BESIDE_AHEAD_M = 8.0  # ... and up to 8 m ahead (centre to centre)
CLOSING_FAST_MPS = 4.0
CLOSING_MPS = 1.0
SPEED_SLOW_MPS = 22.5
SPEED_FAST_MPS = 27.5

ACTION_NAMES = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
ACTION_SENTENCES = (
    "change to the left lane",
    "keep the current lane and speed",
    "change to the right lane",
    "accelerate to drive faster",
    "brake to drive slower",
)


def action_sentence(action: int) -> str:
    """The sentence for one of the five DiscreteMetaAction actions (used in prompts and PRLL)."""
    return ACTION_SENTENCES[int(action)]


@dataclass(frozen=True)
class LaneView:
    """What the ego driver sees in one lane (own, left or right)."""

    exists: bool
    ahead_gap: str = "none"  # none | far | medium | near | close
    ahead_closing: str = "none"  # none | opening | steady | closing | closing fast
    beside: bool = False  # a car next to us (or just behind), so a lane change would hit it


@dataclass(frozen=True)
class SceneFeatures:
    """Discretised scene, the single source of both captions and the rules teacher."""

    lanes_count: int
    lane: int  # 0 is the leftmost lane
    speed_band: str  # slow | moderate | fast
    speed_mps: int  # rounded to 5 m/s, only shown in the fine caption
    own: LaneView
    left: LaneView
    right: LaneView

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class CaptionerConfig:
    """Settings that change captions; every one of them is part of the version string."""

    lanes_count: int = 3
    """Lanes on the road; the observation's y normalisation depends on it."""
    granularity: str = "coarse"
    """coarse | fine (see the module docstring)."""

    def __post_init__(self) -> None:
        if self.granularity not in GRANULARITIES:
            raise ValueError(f"unknown captioner granularity {self.granularity!r}; use one of {GRANULARITIES}")
        if self.lanes_count < 1:
            raise ValueError("lanes_count must be at least 1")

    @property
    def version(self) -> str:
        return f"cap{CAPTIONER_REVISION}-{self.granularity}-{self.lanes_count}lanes"


def _gap_band(gap_m: float) -> str:
    if gap_m < GAP_CLOSE_M:
        return "close"
    if gap_m < GAP_NEAR_M:
        return "near"
    if gap_m < GAP_MEDIUM_M:
        return "medium"
    return "far"


def _closing_band(closing_mps: float) -> str:
    if closing_mps > CLOSING_FAST_MPS:
        return "closing fast"
    if closing_mps > CLOSING_MPS:
        return "closing"
    if closing_mps < -CLOSING_MPS:
        return "opening"
    return "steady"


def extract_features(obs: np.ndarray, lanes_count: int) -> SceneFeatures:
    """Discretise one Kinematics observation (5 x 5 or flattened 25 floats)."""
    rows = np.asarray(obs, dtype=np.float64).reshape(-1, 5)
    y_range_m = LANE_WIDTH_M * lanes_count
    ego = rows[0]
    ego_y_m = ego[2] * y_range_m
    lane = int(min(max(round(ego_y_m / LANE_WIDTH_M), 0), lanes_count - 1))
    speed = float(ego[3] * VX_RANGE_MPS)
    speed_band = "slow" if speed < SPEED_SLOW_MPS else ("moderate" if speed < SPEED_FAST_MPS else "fast")

    # nearest car ahead per relative lane: (gap, closing); beside flags per relative lane
    ahead: dict[int, tuple[float, float]] = {}
    beside: set[int] = set()
    for row in rows[1:]:
        if row[0] < 0.5:
            continue
        dx = float(row[1] * X_RANGE_M)
        other_lane = round((ego_y_m + row[2] * y_range_m) / LANE_WIDTH_M)
        rel = other_lane - lane
        if rel not in (-1, 0, 1):
            continue
        closing = -float(row[3] * VX_RANGE_MPS)  # positive when we are catching up
        if rel != 0 and BESIDE_BEHIND_M < dx < BESIDE_AHEAD_M:
            beside.add(rel)
        elif dx > 0:
            gap = dx - VEHICLE_LENGTH_M
            if rel not in ahead or gap < ahead[rel][0]:
                ahead[rel] = (gap, closing)

    def view(rel: int) -> LaneView:
        if not 0 <= lane + rel < lanes_count:
            return LaneView(exists=False)
        if rel in ahead:
            gap, closing = ahead[rel]
            return LaneView(True, _gap_band(gap), _closing_band(closing), rel in beside)
        return LaneView(True, beside=rel in beside)

    return SceneFeatures(
        lanes_count=lanes_count,
        lane=lane,
        speed_band=speed_band,
        speed_mps=int(5 * round(speed / 5)),
        own=view(0),
        left=view(-1),
        right=view(1),
    )


# ---------------------------------------------------------------- coarse view
def ahead_state(v: LaneView) -> str:
    """Danger in a lane ahead of us: clear | closing | close."""
    if v.ahead_gap == "close":
        return "close"
    if v.ahead_gap == "near" and v.ahead_closing in ("closing", "closing fast"):
        return "closing"
    if v.ahead_gap == "medium" and v.ahead_closing == "closing fast":
        return "closing"
    return "clear"


def side_state(v: LaneView) -> str:
    """Whether a side lane can take us now: none | free | blocked."""
    if not v.exists:
        return "none"
    if v.beside or ahead_state(v) != "clear":
        return "blocked"
    return "free"


def coarse_slots(f: SceneFeatures) -> dict:
    """The coarse decision slots that the rules teacher and the coarse caption use."""
    return {
        "lanes_count": f.lanes_count,
        "lane": f.lane,
        "speed": f.speed_band,
        "ahead": ahead_state(f.own),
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
    "closing": "you are catching up with a slower car",
    "close": "a car is dangerously close ahead",
}
SIDE_PHRASES = {"none": "there is no lane", "free": "the lane is free", "blocked": "the lane is occupied"}
GAP_PHRASES = {"far": "more than 60 m ahead", "medium": "30 to 60 m ahead", "near": "12 to 30 m ahead", "close": "less than 12 m ahead"}
CLOSING_PHRASES = {
    "closing fast": "we close in fast (over 4 m/s)",
    "closing": "we close in slowly (1 to 4 m/s)",
    "steady": "at about our speed",
    "opening": "pulling away",
}


def _lane_sentence(name: str, v: LaneView) -> str:
    if not v.exists:
        return f"{name}: there is no lane."
    if v.ahead_gap == "none":
        ahead = "no car ahead"
    else:
        ahead = f"a car {GAP_PHRASES[v.ahead_gap]}, {CLOSING_PHRASES[v.ahead_closing]}"
    beside = "; a car right beside us" if v.beside else ""
    return f"{name}: {ahead}{beside}."


def caption(f: SceneFeatures, granularity: str = "coarse") -> str:
    """Fixed-format English caption of the scene at the given granularity."""
    where = f"You are in the {lane_phrase(f.lane, f.lanes_count)} of {f.lanes_count} lanes"
    if granularity == "coarse":
        s = coarse_slots(f)
        return (
            f"{where}, driving at a {s['speed']} speed. "
            f"In your lane {AHEAD_PHRASES[s['ahead']]}. "
            f"To your left {SIDE_PHRASES[s['left']]}. "
            f"To your right {SIDE_PHRASES[s['right']]}."
        )
    if granularity == "fine":
        return " ".join(
            [
                f"{where}, driving at about {f.speed_mps} m/s ({f.speed_band}).",
                _lane_sentence("Your lane", f.own),
                _lane_sentence("Left lane", f.left),
                _lane_sentence("Right lane", f.right),
            ]
        )
    raise ValueError(f"unknown granularity {granularity!r}")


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
        return extract_features(obs, self.config.lanes_count)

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

    def describe(self, obs: np.ndarray) -> tuple[str, str, SceneFeatures]:
        f = self.features(obs)
        text = caption(f, self.config.granularity)
        return state_key(self.version, text), text, f


# ---------------------------------------------------------------- parsing
class CaptionParseError(ValueError):
    """The text is not a caption this captioner writes."""



_COARSE_RE = re.compile(
    r"You are in the (?P<lane>.+?) of (?P<n>\d+) lanes, driving at a (?P<speed>\w+) speed\. "
    r"In your lane (?P<ahead>.+?)\. To your left (?P<left>.+?)\. To your right (?P<right>.+?)\.$"
)
_FINE_RE = re.compile(
    r"You are in the (?P<lane>.+?) of (?P<n>\d+) lanes, driving at about (?P<mps>-?\d+) m/s "
    r"\((?P<speed>\w+)\)\. Your lane: (?P<own>.+?)\. Left lane: (?P<left>.+?)\. "
    r"Right lane: (?P<right>.+?)\.$"
)


def _reverse(table: dict, phrase: str, what: str):
    for value, text in table.items():
        if text == phrase:
            return value
    raise CaptionParseError(f"unknown {what} phrase {phrase!r}")


def _parse_lane(text: str) -> LaneView:
    if text == "there is no lane":
        return LaneView(exists=False)
    beside = text.endswith("; a car right beside us")
    if beside:
        text = text[: -len("; a car right beside us")]
    if text == "no car ahead":
        return LaneView(True, beside=beside)
    if not text.startswith("a car ") or ", " not in text:
        raise CaptionParseError(f"unknown lane description {text!r}")
    gap_text, closing_text = text[len("a car ") :].split(", ", 1)
    gap = _reverse(GAP_PHRASES, gap_text, "gap")
    closing = _reverse(CLOSING_PHRASES, closing_text, "closing speed")
    return LaneView(True, gap, closing, beside)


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
        slots = {"lanes_count": n, "lane": lanes[m["lane"]], "speed": m["speed"]}
        if fine:
            slots["ahead"] = ahead_state(_parse_lane(m["own"]))
            slots["left"] = side_state(_parse_lane(m["left"]))
            slots["right"] = side_state(_parse_lane(m["right"]))
        else:
            slots["ahead"] = _reverse(AHEAD_PHRASES, m["ahead"], "ahead")
            slots["left"] = _reverse(SIDE_PHRASES, m["left"], "side lane")
            slots["right"] = _reverse(SIDE_PHRASES, m["right"], "side lane")
        return slots
    raise CaptionParseError(f"not a caption: {text[:80]!r}")
