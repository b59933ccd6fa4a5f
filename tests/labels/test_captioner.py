import subprocess
import sys

import numpy as np
import pytest

from labels.caption.scene import (
    Captioner,
    CaptionerConfig,
    CaptionParseError,
    caption,
    coarse_slots,
    extract_features,
    parse_caption,
    state_key,
)


def obs_from(ego_lane, speed, others=(), lanes=3):
    """Build a normalised Kinematics observation: others are (dx m, lane, vx m/s)."""
    y_range = 4.0 * lanes
    rows = [[1.0, 1.0, ego_lane * 4.0 / y_range, speed / 80.0, 0.0]]
    for dx, lane, vx in others:
        rows.append([1.0, dx / 200.0, (lane - ego_lane) * 4.0 / y_range, (vx - speed) / 80.0, 0.0])
    while len(rows) < 5:
        rows.append([0.0] * 5)
    return np.array(rows, dtype=np.float32)


GOLDEN = [
    (
        "empty-road-middle",
        obs_from(1, 25.0),
        "You are in the middle lane of 3 lanes, driving at a moderate speed. In your lane the road ahead is clear. "
        "To your left the lane is free. To your right the lane is free.",
    ),
    (
        "slow-car-close-ahead-right-blocked",
        obs_from(2, 30.0, [(15.0, 2, 22.0), (2.0, 1, 30.0)]),
        "You are in the rightmost lane of 3 lanes, driving at a fast speed. In your lane a car is dangerously close "
        "ahead. To your left the lane is occupied. To your right there is no lane.",
    ),
    (
        "catching-up-leftmost",
        obs_from(0, 20.0, [(30.0, 0, 17.0)]),
        "You are in the leftmost lane of 3 lanes, driving at a slow speed. In your lane you are following a slower or "
        "nearby car. To your left there is no lane. To your right the lane is free.",
    ),
]


@pytest.mark.parametrize("obs,expected", [(g[1], g[2]) for g in GOLDEN], ids=[g[0] for g in GOLDEN])
def test_golden_captions(obs, expected):
    assert Captioner().caption(obs) == expected


def test_golden_keys_are_stable():
    # Fixed here once: if this changes, every stored label is orphaned; bump CAPTIONER_REVISION instead.
    cap = Captioner()
    assert cap.version == "cap2-coarse-3lanes"
    assert state_key("v", "x") == "58b380be4c7ebf642ad7c45af5133047"
    keys = [cap.key(g[1]) for g in GOLDEN]
    assert keys == [state_key(cap.version, g[2]) for g in GOLDEN]
    assert keys == ["ebf4af7922a853549bc7089ba63b3179", "dd6e1a8746e693a726bbefb74a7dff00",
                    "591a2d7f3ba4f947633a81b9ca5ba1f4"]


def test_keys_identical_across_processes(env_observations):
    obs = np.stack(env_observations[:20])
    here = [Captioner().key(o) for o in obs]
    code = (
        "import sys, numpy as np; from labels.caption.scene import Captioner;"
        "obs = np.frombuffer(sys.stdin.buffer.read(), dtype=np.float32).reshape(-1, 5, 5);"
        "print('\\n'.join(Captioner().key(o) for o in obs))"
    )
    out = subprocess.run([sys.executable, "-c", code], input=obs.astype(np.float32).tobytes(),
                         capture_output=True, check=True, env={"PYTHONHASHSEED": "123", "PATH": ""},
                         cwd=str(__import__("pathlib").Path(__file__).resolve().parents[2]))
    assert out.stdout.decode().split() == here


def test_pure_function_of_observation(env_observations):
    """Same values, same key, however the array is held. Each variant gets a fresh captioner:
    the key cache answers by raw bytes, so one captioner would hand back its first answer."""
    for obs in env_observations[:50]:
        uncached = state_key(Captioner().version, Captioner().caption(obs))
        variants = [obs, obs.copy(), obs.reshape(-1), obs.astype(np.float64), np.asfortranarray(obs)]
        assert [Captioner().key(v) for v in variants] == [uncached] * len(variants)


def test_key_cache_returns_what_a_fresh_captioner_computes(env_observations):
    cached = Captioner()
    sequence = env_observations[:60] + env_observations[:60]  # the second pass is all cache hits
    assert [cached.key(o) for o in sequence] == [Captioner().key(o) for o in sequence]
    assert len({cached.key(o) for o in env_observations[:60]}) > 1  # distinct states, distinct keys


@pytest.mark.parametrize("granularity", ["coarse", "fine"])
def test_parse_roundtrip_on_real_observations(env_observations, granularity):
    for obs in env_observations:
        f = extract_features(obs, 3)
        assert parse_caption(caption(f, granularity)) == coarse_slots(f)


def test_fine_has_more_keys_than_coarse(env_observations):
    coarse = {Captioner(CaptionerConfig(3, "coarse")).key(o) for o in env_observations}
    fine = {Captioner(CaptionerConfig(3, "fine")).key(o) for o in env_observations}
    assert len(fine) > len(coarse)
    assert len(coarse) < 100  # few keys: the point of the coarse captioner


def test_versions_separate_keys():
    obs = GOLDEN[0][1]
    assert Captioner(CaptionerConfig(3, "coarse")).key(obs) != Captioner(CaptionerConfig(3, "fine")).key(obs)
    assert CaptionerConfig(4).version != CaptionerConfig(3).version


def test_road_edges_have_no_lane():
    f = extract_features(obs_from(0, 25.0), 3)
    assert not f.left.exists and f.right.exists
    f = extract_features(obs_from(3, 25.0, lanes=4), 4)
    assert f.left.exists and not f.right.exists and f.lane == 3


def test_car_beside_blocks_the_lane():
    slots = coarse_slots(extract_features(obs_from(1, 25.0, [(-4.0, 0, 25.0)]), 3))
    assert slots["left"] == "blocked" and slots["right"] == "free"


def test_parse_rejects_other_text():
    with pytest.raises(CaptionParseError):
        parse_caption("Drive safely.")


def test_bad_config():
    with pytest.raises(ValueError):
        CaptionerConfig(granularity="medium")
