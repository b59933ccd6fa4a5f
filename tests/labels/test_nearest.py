"""The declared miss policy: which labelled state is 'nearest', and that nearest hits are counted apart."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from labels.caption.scene import Captioner, CaptionerConfig, LaneView, SceneFeatures, caption, state_key
from labels.table import LabelTable, NearestLabels, distance
from trainer.envs.factory import make_env
from trainer.guidance.wrappers import ImitationBonus

FREE = LaneView(True)
NONE = LaneView(False)
CLOSE = LaneView(True, ahead_gap="close", ahead_ttc="imminent")
BLOCKED = LaneView(True, beside=True)
CLEAR_MIDDLE = SceneFeatures(3, 1, "moderate", 25, False, own=FREE, left=FREE, right=FREE)


def key_of(f: SceneFeatures, granularity="coarse") -> str:
    return state_key(CaptionerConfig(f.lanes_count, granularity).version, caption(f, granularity))


def test_distance_is_the_documented_weighted_sum():
    faster = replace(CLEAR_MIDDLE, speed_band="fast", speed_mps=30)
    danger = replace(CLEAR_MIDDLE, own=CLOSE)
    left_blocked = replace(CLEAR_MIDDLE, left=BLOCKED)
    assert distance(CLEAR_MIDDLE, CLEAR_MIDDLE, "coarse") == 0
    assert distance(CLEAR_MIDDLE, faster, "coarse") == 1  # speed band: weight 1, one step
    assert distance(CLEAR_MIDDLE, danger, "coarse") == 8  # ahead clear -> close: weight 4, two steps
    assert distance(CLEAR_MIDDLE, left_blocked, "coarse") == 2  # a side lane free -> blocked: weight 2
    # fine: 25 -> 30 m/s weighs 0.2 per m/s (1 per 5 m/s step), plus the speed band (1)
    assert distance(CLEAR_MIDDLE, faster, "fine") == pytest.approx(0.2 * 5 + 1)
    # every feature on its own scale: a close gap is 2 steps from medium on the gap scale (own lane: weight 4),
    # although "close" is also a value of the coarse ahead scale; a side lane's rear "clear" is 1 from "none"
    medium, close = LaneView(True, ahead_gap="medium"), LaneView(True, ahead_gap="close")
    assert distance(replace(CLEAR_MIDDLE, own=medium), replace(CLEAR_MIDDLE, own=close), "fine") == 8
    assert distance(CLEAR_MIDDLE, replace(CLEAR_MIDDLE, left=LaneView(True, rear="clear")), "fine") == 2
    assert distance(CLEAR_MIDDLE, replace(CLEAR_MIDDLE, left=LaneView(True, rear="approaching")), "fine") == 4


def test_nearest_picks_the_closest_label_and_breaks_ties_by_key():
    danger = replace(CLEAR_MIDDLE, own=CLOSE)
    faster = replace(CLEAR_MIDDLE, speed_band="fast", speed_mps=30)
    slower = replace(CLEAR_MIDDLE, speed_band="slow", speed_mps=20)
    labelled = {key_of(f): f for f in (danger, faster, slower)}
    index = NearestLabels(labelled, "coarse")
    # the clear middle-lane state at moderate speed is 1 from both faster and slower (ties), 8 from danger
    found, d = index.nearest(key_of(CLEAR_MIDDLE), CLEAR_MIDDLE)
    assert d == 1 and found == min(key_of(faster), key_of(slower))
    # danger ahead at fast speed: nearest is the danger state (1), not the fast clear one (8)
    fast_danger = replace(danger, speed_band="fast", speed_mps=30)
    assert index.nearest(key_of(fast_danger), fast_danger) == (key_of(danger), 1.0)
    assert NearestLabels({}, "coarse").nearest("k", CLEAR_MIDDLE) is None


def test_store_features_round_trip():
    f = replace(CLEAR_MIDDLE, left=BLOCKED, own=CLOSE)
    assert SceneFeatures.from_dict(f.to_dict()) == f


def test_table_lookup_sources_and_the_gate():
    clear = key_of(CLEAR_MIDDLE)
    danger_f = replace(CLEAR_MIDDLE, own=CLOSE)
    table = LabelTable(Captioner(), expert={clear: 3}, similarity={clear: np.ones(5, np.float32)},
                       on_miss="nearest", state_features={clear: CLEAR_MIDDLE}, gate="critical")
    table.captioner.features = lambda obs: obs  # the tests hand features in place of observations
    assert table.lookup("expert", clear, CLEAR_MIDDLE) == (3, "hit")
    assert table.lookup("expert", key_of(danger_f), danger_f) == (3, "nearest")
    # PRLL's terms apply only inside the critical gate: a critical state borrows ...
    row, source = table.lookup("similarity", key_of(danger_f), danger_f, gated=True)
    assert source == "nearest" and row is table.similarity[clear]
    # ... a non-critical one does not: outside the gate PRLL has no term by design, and that is
    # "gated", not a miss, whatever the miss policy (a hit rate measures labels that could exist)
    calm = replace(CLEAR_MIDDLE, speed_band="fast", speed_mps=30)
    assert table.lookup("similarity", key_of(calm), calm, gated=True) == (None, "gated")
    assert table.lookup("expert", key_of(calm), calm)[1] == "nearest"  # the gate is PRLL's alone
    assert table.lookup("similarity", key_of(calm), calm)[1] == "nearest"  # ELLM reads similarity ungated
    # a label stored outside the gate (asked for ELLM) still does not reach PRLL's gated terms
    calm_table = replace(table, similarity={key_of(calm): np.ones(5, np.float32)})
    assert calm_table.lookup("similarity", key_of(calm), calm, gated=True) == (None, "gated")
    assert calm_table.lookup("similarity", key_of(calm), calm)[1] == "hit"
    none_table = replace(table, on_miss="none")
    assert none_table.lookup("expert", key_of(danger_f), danger_f) == (None, "miss")
    assert none_table.lookup("similarity", key_of(danger_f), danger_f, gated=True) == (None, "miss")
    assert none_table.lookup("similarity", key_of(calm), calm, gated=True) == (None, "gated")
    with pytest.raises(ValueError, match="miss policy"):
        LabelTable(Captioner(), on_miss="guess")


def test_wrapper_counts_exact_and_nearest_hits_apart():
    """Label only the first state of an episode: with nearest every later step borrows a label."""
    env, cap = make_env("highway-fast-v0"), Captioner()
    obs, _ = env.reset(seed=3)
    key, _, f = cap.describe(obs)
    env.close()
    wrapped = ImitationBonus(make_env("highway-fast-v0"),
                             LabelTable(cap, expert={key: 1}, on_miss="nearest", state_features={key: f}), 10,
                             beta=0.3, alpha=0.2, schedule="linear", final=0.5)
    wrapped.reset(seed=3)
    sources = []
    for _ in range(6):
        _, _, term, trunc, info = wrapped.step(1)
        assert not (info["label_hit"]["imitation"] and info["label_nearest"]["imitation"])
        sources.append("hit" if info["label_hit"]["imitation"] else "nearest" if info["label_nearest"]["imitation"] else "miss")
        assert info["guidance"]["imitation"] > 0  # IDLE is the (borrowed) expert action every step
        if term or trunc:
            break
    assert sources[0] == "hit" and "miss" not in sources
    assert wrapped.hits == sources.count("hit") and wrapped.nearest == sources.count("nearest") > 0
    assert wrapped.misses == 0
    # a nearest hit is still a state without its own label: labelling rounds label it next
    assert set(wrapped.missed) and key not in wrapped.missed
