"""Fine captioner revision 3: fine_view merges what no decision now needs, and only that."""

import pytest

from labels.caption.scene import (
    Captioner,
    CaptionerConfig,
    coarse_slots,
    extract_features,
    fine_view,
    parse_caption,
)
from tests.labels.test_captioner_bands import obs

FINE = Captioner(CaptionerConfig(4, "fine"))


def fine_caption(o):
    return FINE.caption(o)


def test_golden_fine_keys_are_stable():
    """Fixed once: if a fine key changes, every stored fine label is orphaned; bump the fine revision instead."""
    fine3 = Captioner(CaptionerConfig(3, "fine"))
    scenes = [obs(1, 25, [(40.0, 1, 20.0), (5.0, 0, 25.0)]), obs(0, 20, [(60.0, 0, 20.0), (-30.0, 1, 35.0)])]
    assert [fine3.key(o) for o in scenes] == ["a825dbe971c8e0f886266a18d7cc8383", "9880814e0b01482ad082c4758e8bacca"]


def test_a_fine_caption_keeps_what_the_decisions_need_and_drops_what_they_do_not():
    """Revision 3, as properties: the own lane's gap and closing band and a car beside us survive; a side
    lane's farther car behind a car beside us, and a car far beyond reach, are dropped."""
    base = [(40.0, 1, 20.0), (5.0, 0, 25.0)]  # own lane: 35 m ahead closing 5 m/s (7 s); a car beside on the left
    o = obs(1, 25, base)
    parsed = parse_caption(fine_caption(o))
    assert parsed == {"lanes_count": 4, "lane": 1, "speed": "moderate", "changing": False, "ahead": "closing",
                      "left": "blocked", "right": "free"}
    text = fine_caption(o)
    assert "Your lane: a car 25 to 50 m ahead, we would reach it in 3 to 8 s" in text
    assert "Left lane: a car right beside us." in text
    # dropped: a car ahead in a lane already blocked beside us, and one far ahead that we would not reach
    assert FINE.key(obs(1, 25, [*base, (30.0, 0, 10.0), (120.0, 2, 20.0)])) == FINE.key(o)
    # kept: the own lane's gap band, its time-to-collision band, and the car beside us
    assert FINE.key(obs(1, 25, [(20.0, 1, 20.0), (5.0, 0, 25.0)])) != FINE.key(o)
    assert FINE.key(obs(1, 25, [(40.0, 1, 25.0), (5.0, 0, 25.0)])) != FINE.key(o)
    assert FINE.key(obs(1, 25, [(40.0, 1, 20.0)])) != FINE.key(o)


def test_slow_closing_reads_as_not_closing():
    # 40 m gap closing 4 m/s (10 s) and 40 m at our speed: the same caption, the same key
    creeping, level = obs(1, 25, [(45.0, 1, 21.0)]), obs(1, 25, [(45.0, 1, 25.0)])
    assert FINE.key(creeping) == FINE.key(level)
    assert "a car 25 to 50 m ahead, we would not reach it within 8 s" in fine_caption(creeping)
    assert FINE.key(obs(1, 25, [(45.0, 1, 15.0)])) != FINE.key(level)  # 10 m/s: 4 s, short


def test_a_car_is_shown_where_it_is_in_play():
    clear = FINE.key(obs(1, 25))
    # our lane: a car beyond 50 m is shown only when we would reach it within 8 s
    assert FINE.key(obs(1, 25, [(80.0, 1, 25.0)])) == clear
    assert FINE.key(obs(1, 25, [(80.0, 1, 10.0)])) != clear  # 75 m closing 15 m/s: 5 s
    assert FINE.key(obs(1, 25, [(40.0, 1, 25.0)])) != clear  # 25-50 m: we follow it
    # a side lane: 25-50 m ahead counts only when we would reach it within 8 s; under 25 m always
    assert FINE.key(obs(1, 25, [(40.0, 2, 25.0)])) == clear
    assert FINE.key(obs(1, 25, [(40.0, 2, 15.0)])) != clear
    assert FINE.key(obs(1, 25, [(25.0, 2, 25.0)])) != clear


def test_a_side_lane_blocked_beside_us_shows_only_that():
    beside = (2.0, 2, 25.0)
    with_car_ahead = obs(1, 25, [beside, (30.0, 2, 15.0)])
    assert FINE.key(with_car_ahead) == FINE.key(obs(1, 25, [beside]))
    assert "Right lane: a car right beside us." in fine_caption(with_car_ahead)
    # the features say so too (what the nearest-label distance reads), not only the text
    right = fine_view(extract_features(with_car_ahead, 4)).right
    assert (right.beside, right.ahead_gap, right.ahead_ttc) == (True, "none", "none")


def test_cut_in_survives_a_blocked_side_lane():
    # the car beside us and a car just ahead in that lane moving into ours: our lane is "close"
    o = obs(1, 25, [(2.0, 2, 25.0), (15.0, 2, 25.0, -2.0)])
    text = fine_caption(o)
    assert "cutting into our lane" in text
    assert parse_caption(text)["ahead"] == "close"


def test_fine_view_is_idempotent_and_keeps_the_coarse_slots(env_observations):
    for o in env_observations:
        raw = extract_features(o, 3)
        shown = fine_view(raw)
        assert fine_view(shown) == shown
        assert coarse_slots(shown) == coarse_slots(raw)
        assert parse_caption(Captioner(CaptionerConfig(3, "fine")).caption(o)) == coarse_slots(raw)


def test_fine_features_are_what_the_caption_shows():
    o = obs(1, 25, [(60.0, 1, 15.0), (80.0, 2, 25.0)], lanes=3)
    f = Captioner(CaptionerConfig(3, "fine")).features(o)
    assert (f.own.ahead_gap, f.own.ahead_ttc, f.right.ahead_gap) == ("far", "short", "none")
    raw = Captioner(CaptionerConfig(3, "coarse")).features(o)  # coarse: the raw features
    assert (raw.right.ahead_gap, fine_view(raw)) == ("far", f)


@pytest.mark.parametrize("text,ahead", [
    ("You are in the middle lane of 3 lanes, driving at about 25 m/s (moderate). Your lane: a car more than 50 m "
     "ahead, we close in slowly (over 8 s). Left lane: no car ahead. Right lane: a car 10 to 25 m ahead, "
     "not closing in.", "clear"),
    ("You are in the middle lane of 3 lanes, driving at about 25 m/s (moderate). Your lane: a car 10 to 25 m "
     "ahead, not closing in. Left lane: no car ahead. Right lane: no car ahead.", "closing"),
])
def test_revision_2_captions_still_parse(text, ahead):
    assert parse_caption(text)["ahead"] == ahead


def test_fewer_fine_keys_than_the_raw_features_give(env_observations):
    """fine_view merges: fewer keys on real states than the unmerged features (extract_features) give.
    Revision 2's code is not kept, so this compares with the features, not with revision 2's keys."""
    raw = {extract_features(o, 3) for o in env_observations}
    shown = {Captioner(CaptionerConfig(3, "fine")).key(o) for o in env_observations}
    assert len(shown) < len(raw)
