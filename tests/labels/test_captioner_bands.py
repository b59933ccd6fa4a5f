"""Captioner revision 2: the bands a driver needs (issue 10), each from a built observation."""

import numpy as np
import pytest

from labels.caption.scene import (
    Captioner,
    CaptionerConfig,
    caption,
    coarse_slots,
    extract_features,
    parse_caption,
)


def obs(ego_lane, speed, others=(), lanes=4, ego_vy=0.0):
    """A normalised Kinematics observation; others are (dx m, lane, vx m/s[, vy m/s])."""
    y_range = 4.0 * lanes
    rows = [[1.0, 1.0, ego_lane * 4.0 / y_range, speed / 80.0, ego_vy / 80.0]]
    for o in others:
        dx, lane, vx = o[:3]
        vy = o[3] if len(o) > 3 else 0.0
        rows.append([1.0, dx / 200.0, (lane - ego_lane) * 4.0 / y_range, (vx - speed) / 80.0, (vy - ego_vy) / 80.0])
    while len(rows) < 5:
        rows.append([0.0] * 5)
    return np.array(rows, dtype=np.float32)


def slots(o, lanes=4):
    return coarse_slots(extract_features(o, lanes))


@pytest.mark.parametrize(
    "others,speed,ahead",
    [
        ([], 25, "clear"),
        ([(80.0, 1, 20.0)], 25, "clear"),  # 75 m gap, 15 s to reach it: clear
        ([(40.0, 1, 25.0)], 25, "closing"),  # 35 m at our speed: following, do not speed up
        ([(45.0, 1, 17.0)], 25, "closing"),  # 40 m, closing 8 m/s: 5 s
        ([(30.0, 1, 10.0)], 25, "close"),  # 25 m, closing 15 m/s: 1.7 s
        ([(22.0, 1, 25.0)], 25, "close"),  # 17 m at 25 m/s: 0.68 s headway, tailgating
        ([(12.0, 1, 30.0)], 25, "close"),  # under 10 m gap
    ],
    ids=["empty", "far-slow", "following", "ttc-short", "ttc-imminent", "tailgating", "gap-close"],
)
def test_ahead_bands(others, speed, ahead):
    assert slots(obs(1, speed, others))["ahead"] == ahead


def test_a_faster_car_approaching_from_behind_blocks_the_side_lane():
    # 8 m behind bumper to bumper would be "beside"; 14 m behind and 6 m/s faster: reaches us in 1.5 s
    assert slots(obs(1, 25, [(-19.0, 2, 31.0)]))["right"] == "blocked"
    assert slots(obs(1, 25, [(-19.0, 2, 24.0)]))["right"] == "free"  # slower: no threat


def test_two_cars_changing_into_the_same_lane():
    # a car two lanes to the left moving right, into the lane we would change to
    assert slots(obs(2, 25, [(12.0, 0, 24.0, 2.0)]))["left"] == "blocked"
    assert slots(obs(2, 25, [(12.0, 0, 24.0, 0.0)]))["left"] == "free"
    # the car just ahead of us is leaving into the right lane: do not follow it there
    assert slots(obs(1, 25, [(20.0, 1, 24.0, 2.0)]))["right"] == "blocked"


def test_a_car_cutting_in_is_danger_ahead():
    assert slots(obs(1, 25, [(15.0, 2, 24.0, -2.0)]))["ahead"] == "close"
    assert slots(obs(1, 25, [(15.0, 2, 24.0, 0.0)]))["ahead"] == "clear"


def test_a_lane_change_under_way_is_in_the_caption():
    o = obs(1, 25, ego_vy=2.0)
    assert slots(o)["changing"] is True
    assert "changing lanes" in Captioner(CaptionerConfig(4)).caption(o)
    assert slots(obs(1, 25))["changing"] is False


@pytest.mark.parametrize("granularity", ["coarse", "fine"])
def test_every_flag_survives_the_caption(granularity):
    """The teacher sees only the caption: each new feature must come back out of it."""
    scenes = [
        obs(1, 25, [(-19.0, 2, 31.0), (12.0, 3, 24.0, -2.0), (22.0, 1, 25.0)], ego_vy=2.0),
        obs(2, 30, [(15.0, 3, 24.0, -2.0), (20.0, 2, 24.0, -2.0), (-5.0, 1, 30.0)]),
        obs(0, 20, [(60.0, 0, 20.0), (-30.0, 1, 35.0)]),
    ]
    for o in scenes:
        f = extract_features(o, 4)
        assert parse_caption(caption(f, granularity)) == coarse_slots(f)
