"""Whole-frame numpy kernels for the fast simulator, and the start-up check they rest on.

Stock highway-env updates one vehicle at a time, and most of that time is numpy called on
single numbers (``np.arctan``, ``np.tan``, ``np.arcsin``, ``np.power``, ``np.dot`` on
2-vectors): ~1 us of dispatch each for a few ns of arithmetic. ``FastRoad``
(trainer/envs/fastsim/road.py) collects the inputs of every vehicle of a frame and calls each
function here once, on arrays, with the stock expressions in the stock operation order.

Why this is exact:

* ``+ - * /``, ``abs``, comparisons and ``%`` are IEEE operations (or numpy's one
  ``npy_divmod``): numpy gives the same double whether it sees one number or an array.
* The transcendental functions are the point to check. On x86-64 with AVX512 numpy 2.x
  routes float64 ``tan``, ``arctan``, ``arcsin`` and ``power`` through SVML, which differs
  from the C library (``math.atan`` disagrees with ``np.arctan`` in ~0.4% of inputs
  here), so the kernels never use ``math``. What they need is weaker: that numpy's own
  loop gives an element the same bits whether it is alone or at any place of a longer
  contiguous array (SIMD lanes are computed independently, and the stock scalar call is
  the same loop with length 1). ``np.power(x, 2)`` with a scalar exponent is the same
  call the stock code makes.
* ``np.dot`` on two 2-vectors calls BLAS ``ddot``; OpenBLAS here contracts it to
  ``fma(a1, b1, a0 * b0)``, which no plain-float formula reproduces. ``np.vecdot`` over
  rows reaches the same ``ddot`` per row.

None of this is a theorem about every CPU and numpy build, so ``batch_problem`` checks
each kernel against numpy's scalar calls, bit for bit, on random and edge inputs at
every position of arrays of several lengths, once per process. Where any check fails
``FastRoad`` keeps its per-vehicle path (itself exact by trainer/envs/fastsim/road.py's own checks).
Only a NaN's sign bit is not compared: nothing in highway-env can observe it.
"""

from __future__ import annotations

import functools

import numpy as np
from highway_env import utils

NOT_ZERO_EPS = 1e-2  # highway_env.utils.not_zero's default


def not_zero(x: np.ndarray) -> np.ndarray:
    """``utils.not_zero`` per element: x if |x| > eps, else +eps (x >= 0) or -eps (also NaN)."""
    return np.where(np.abs(x) > NOT_ZERO_EPS, x, np.where(x >= 0, NOT_ZERO_EPS, -NOT_ZERO_EPS))


def wrap_to_pi(x: np.ndarray) -> np.ndarray:
    """``utils.wrap_to_pi`` per element (the same expression)."""
    return ((x + np.pi) % (2 * np.pi)) - np.pi


def steering_angles(lateral, future_heading, speed, heading, kp_lateral, kp_heading, half_length, max_angle):
    """``ControlledVehicle.steering_control`` for many vehicles, from each one's target-lane
    lateral offset and lane heading ahead; the stock expressions in the stock order."""
    lateral_speed_command = -kp_lateral * lateral
    speed_nz = not_zero(speed)
    heading_command = np.arcsin((lateral_speed_command / speed_nz).clip(-1, 1))
    heading_ref = future_heading + heading_command.clip(-np.pi / 4, np.pi / 4)
    heading_rate_command = kp_heading * wrap_to_pi(heading_ref - heading)
    slip_angle = np.arcsin((half_length / speed_nz * heading_rate_command).clip(-1, 1))
    steering_angle = np.arctan(2 * np.tan(slip_angle))
    return steering_angle.clip(-max_angle, max_angle)


def free_road_accelerations(ratio, delta, comfort_acc_max):
    """IDM's free-road term ``a_max * (1 - (v / v0) ** delta)`` (``ratio`` is ``v / v0``)."""
    return comfort_acc_max * (1 - np.power(ratio, delta))


def interaction_terms(ego_speed, distance, ego_velocity, front_velocity, ego_direction,
                      comfort_acc_max, distance_wanted, time_wanted, comfort_acc_min):
    """IDM's interaction term ``a_max * (d* / d) ** 2`` per (ego, front) pair, with
    ``IDMVehicle.desired_gap`` (projected) inside."""
    ab = -comfort_acc_max * comfort_acc_min
    dv = np.vecdot(ego_velocity - front_velocity, ego_direction)
    d_star = distance_wanted + ego_speed * time_wanted + ego_speed * dv / (2 * np.sqrt(ab))
    return comfort_acc_max * np.power(d_star / not_zero(distance), 2)


def bicycle_steps(steering, heading, speed, half_length, dt):
    """``Vehicle.step``'s kinematics for many vehicles: displacement (dx, dy) and new heading."""
    beta = np.arctan(1 / 2 * np.tan(steering))
    direction = heading + beta
    dx = speed * np.cos(direction) * dt
    dy = speed * np.sin(direction) * dt
    new_heading = heading + speed * np.sin(beta) / half_length * dt
    return dx, dy, new_heading


def axis_lane_coordinates(px, py, sx, sy):
    """``AxisAlignedLane.local_coordinates`` (trainer/envs/fastsim/road.py) for many positions."""
    dx = px - sx
    dy = py - sy
    return 0.0 + dx * 1.0 + dy * 0.0, 0.0 + dx * -0.0 + dy * 1.0


def closest_axis_lanes(px, py, heading, lanes):
    """``RoadNetwork.get_closest_lane_index`` on axis-aligned lanes: the position in
    ``lanes`` ((start_x, start_y, length, lane_heading) arrays, one entry per lane) of each
    vehicle's closest lane.

    ``distance_with_heading`` is ``abs(r) + max(s - length, 0) + max(0 - s, 0) + 1.0 *
    angle``; Python's ``max(x, 0)`` keeps x unless ``0 > x`` (so NaN and -0.0 stay), which
    is what ``np.where(0 > x, 0.0, x)`` does. Every operation is an IEEE one, so the
    (vehicle, lane) table is computed in one pass. ``argmin`` picks the first minimum (or
    the first NaN), row by row as over the stock list.
    """
    sx, sy, length, lane_heading = lanes
    s, r = axis_lane_coordinates(px[:, None], py[:, None], sx[None, :], sy[None, :])
    angle = np.abs(wrap_to_pi(heading[:, None] - lane_heading[None, :]))
    past_end = s - length[None, :]
    before_start = 0 - s
    distances = (np.abs(r) + np.where(0 > past_end, 0.0, past_end)
                 + np.where(0 > before_start, 0.0, before_start) + 1.0 * angle)
    return np.argmin(distances, axis=1)


def rectangles_apart_arrays(a, b, dt, margin) -> np.ndarray:
    """Per pair, whether one of vehicle a's two axes separates the rectangles of a and b by
    more than ``margin``, even after a moves by its displacement relative to b; ``a`` and
    ``b`` are (x, y, heading, speed, half_length, half_width) arrays.

    ``utils.are_polygons_intersecting`` tests the edge normals of both polygons, a's among
    them; on an axis where both the static and the swept intervals are apart, it clears
    both ``intersecting`` and ``will_intersect`` for good, so ``handle_collisions`` does
    nothing. Here the same projections are computed in closed form (b's half-extent on
    a's axes is ``l |cos dh| + w |sin dh|`` and ``l |sin dh| + w |cos dh|``) and the sweep
    is bounded by the whole relative displacement. The stock polygons differ from these
    exact rectangles by rounding (~1e-11 m at 10 km), far below ``margin``: this decides
    only a test whose stock answer is then certain, so rounding cannot matter.
    NaN gives False (the pair keeps the stock check).
    """
    xa, ya, ha, va, la, wa = a
    xb, yb, hb, vb, lb, wb = b
    cos_a, sin_a = np.cos(ha), np.sin(ha)
    cos_b, sin_b = np.cos(hb), np.sin(hb)
    dh = hb - ha
    abs_cos, abs_sin = np.abs(np.cos(dh)), np.abs(np.sin(dh))
    rx, ry = xb - xa, yb - ya
    sx, sy = (va * cos_a - vb * cos_b) * dt, (va * sin_a - vb * sin_b) * dt
    along = np.abs(rx * cos_a + ry * sin_a) - np.abs(sx * cos_a + sy * sin_a) - (la + lb * abs_cos + wb * abs_sin)
    across = np.abs(ry * cos_a - rx * sin_a) - np.abs(sy * cos_a - sx * sin_a) - (wa + lb * abs_sin + wb * abs_cos)
    with np.errstate(invalid="ignore"):
        return (along > margin) | (across > margin)


# -- the start-up check ----------------------------------------------------------------

LENGTHS = (1, 2, 3, 7, 8, 9, 17, 50, 300)
"""Array lengths the kernels are checked at: around SIMD widths (2, 4, 8 doubles), a frame's 50 vehicles, and a batch of several envs' (300)."""


def _same(a, b) -> bool:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    nan = np.isnan(a) & np.isnan(b)
    return bool(np.all(nan | (a.view(np.int64) == b.view(np.int64))))


def _chunked(f, *arrays):
    """``f`` applied to consecutive chunks of every length in ``LENGTHS``, joined back."""
    n = len(arrays[0])
    results = []
    for length in LENGTHS:
        parts = [f(*(a[i:i + length] for a in arrays)) for i in range(0, n, length)]
        results.append(np.concatenate([np.atleast_1d(p) for p in parts]))
    return results


@functools.lru_cache(maxsize=1)
def batch_problem() -> str | None:
    """None if every kernel gives numpy's scalar results bit for bit here, else the first
    that does not (once a process; ~0.1 s)."""
    rng = np.random.default_rng(20240517)
    n = 300  # chunks of every length end in partial SIMD vectors somewhere
    edge = np.array([0.0, -0.0, 1e-300, -1e-300, 0.5, -0.5, 1.0, -1.0, 2.0, np.pi / 4, -np.pi / 4,
                     np.pi / 3, -np.pi / 3, np.pi, -np.pi, 3.5, 4.5, 30.0, np.inf, -np.inf, np.nan])

    def sample(*parts):  # every edge value, the rest random, shuffled
        rest = rng.permutation(np.concatenate(parts))[: n - len(edge)]
        return rng.permutation(np.concatenate([edge, rest]))

    angle = sample(rng.normal(0, 0.05, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-1e3, 1e3, 64))
    unit = sample(rng.uniform(-1, 1, n), rng.normal(0, 0.01, n))
    base = sample(rng.uniform(0, 1.5, n), rng.uniform(0, 40, 64))
    delta = np.resize(np.concatenate([[4.0, 3.5, 4.5, 2.0, 3.0], rng.uniform(3.5, 4.5, n)]), n)
    ratio = sample(rng.normal(0, 3, n), rng.uniform(-1e3, 1e3, 64), rng.uniform(-10, 40, 64))
    vec = rng.normal(0, 10, (n, 2))
    vec[: len(edge) // 2, 0] = edge[: len(edge) // 2]
    with np.errstate(invalid="ignore"):
        head = np.stack([np.cos(angle[::-1]), np.sin(angle[::-1])], axis=1)
    head[~np.isfinite(head)] = 0.0
    checks = {
        "tan": (np.tan, lambda x: np.tan(float(x)), (angle,)),
        "arctan": (np.arctan, lambda x: np.arctan(float(x)), (ratio,)),
        "arcsin": (np.arcsin, lambda x: np.arcsin(float(x)), (unit,)),
        "cos": (np.cos, lambda x: np.cos(float(x)), (angle,)),
        "sin": (np.sin, lambda x: np.sin(float(x)), (angle,)),
        "power(x, delta)": (np.power, lambda x, d: np.power(float(x), float(d)), (base, delta)),
        "power(x, 2)": (lambda x: np.power(x, 2), lambda x: np.power(float(x), 2), (ratio,)),
        "clip(x, -1, 1)": (lambda x: x.clip(-1, 1), lambda x: np.clip(np.float64(x), -1, 1), (ratio,)),
        "clip(x, -np.pi / 4, np.pi / 4)": (lambda x: x.clip(-np.pi / 4, np.pi / 4), lambda x: np.clip(np.float64(x), -np.pi / 4, np.pi / 4), (ratio,)),
        "clip(x, -np.pi / 3, np.pi / 3)": (lambda x: x.clip(-np.pi / 3, np.pi / 3), lambda x: np.clip(np.float64(x), -np.pi / 3, np.pi / 3), (ratio,)),
        "clip(x, -6.0, 6.0)": (lambda x: x.clip(-6.0, 6.0), lambda x: np.clip(np.float64(x), -6.0, 6.0), (ratio,)),
        "clip(x, 0, 30)": (lambda x: x.clip(0, 30), lambda x: np.clip(np.float64(x), 0, 30), (ratio,)),
        "wrap_to_pi": (wrap_to_pi, lambda x: utils.wrap_to_pi(np.float64(x)), (angle,)),
        "not_zero": (not_zero, lambda x: utils.not_zero(float(x)), (sample(rng.normal(0, 0.02, n)),)),
        "dot": (lambda a, b: np.vecdot(a, b), lambda a, b: np.dot(a, b), (vec, head)),
    }
    with np.errstate(all="ignore"):
        for name, (batched, scalar, args) in checks.items():
            want = np.array([scalar(*xs) for xs in zip(*args)], dtype=np.float64)
            for got in _chunked(batched, *args):
                if not _same(want, got):
                    return f"batched {name}"
    return None
