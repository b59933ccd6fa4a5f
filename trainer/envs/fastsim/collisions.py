"""The collision broad phase of the fast simulator (trainer/envs/fastsim/road.py): which vehicle pairs
need highway-env's own ``handle_collisions``, in the stock (i, j > i) order.

A pair left out is one for which the stock check provably does nothing: its spherical
pre-check fails (by more than ``margin``, far above rounding), or one vehicle's axes
separate the two rectangles (``fast_kernels.rectangles_apart``).
"""

from __future__ import annotations

import math

import numpy as np

from trainer.envs.fastsim import kernels as fast_kernels

COLLISION_MARGIN = 1e-3
"""Broad-phase slack [m]: pairs closer than the pre-check radius plus this go to the exact
check. Rounding differences between numpy's vectorised and scalar norms are ~1e-12 m."""


def all_candidate_pairs(vehicles: list, dt: float, position: np.ndarray, speed: np.ndarray, margin: float) -> list:
    """The pairs that may pass the stock spherical pre-check, from all pair distances."""
    diagonal = np.array([v.diagonal for v in vehicles])
    reach = np.abs(speed) * dt
    checks = np.array([v.check_collisions for v in vehicles])
    collidable = np.array([v.collidable for v in vehicles])
    delta = position[None, :, :] - position[:, None, :]
    distance = np.sqrt((delta**2).sum(axis=-1))
    radius = (diagonal[:, None] + diagonal[None, :]) / 2 + reach[:, None] + margin
    maybe = ~(distance > radius)  # NaN distances stay candidates, as in the stock check
    maybe &= checks[:, None] | checks[None, :]
    maybe &= collidable[:, None] & collidable[None, :]
    maybe = np.triu(maybe, k=1)
    return list(zip(*(index.tolist() for index in np.nonzero(maybe))))


def close_pairs(vehicles: list, dt: float, position: np.ndarray, speed: np.ndarray, margin: float) -> list:
    """The pairs that may pass the stock pre-check *and* its rectangle test, sorted.

    Finite positions only. A pair more than the largest pre-check radius apart in x
    is further apart than that in distance: the sweep over the x-sorted vehicles
    stops there. The rest get the pre-check with ``margin`` in plain floats
    (conservative, so libm's rounding does not matter), then
    ``fast_kernels.rectangles_apart``'s separating-axis bound.
    """
    xs, ys = position[:, 0].tolist(), position[:, 1].tolist()
    speeds = speed.tolist()
    diagonal = [v.diagonal for v in vehicles]
    window = max(diagonal) + max(abs(s) for s in speeds) * dt + margin
    order = sorted(range(len(vehicles)), key=xs.__getitem__)
    pairs = []
    for rank, a in enumerate(order):
        xa = xs[a]
        for b in order[rank + 1:]:
            if xs[b] - xa > window:
                break
            i, j = (a, b) if a < b else (b, a)
            vi, vj = vehicles[i], vehicles[j]
            if not ((vi.check_collisions or vj.check_collisions) and vi.collidable and vj.collidable):
                continue
            reach = (diagonal[i] + diagonal[j]) / 2 + abs(speeds[i]) * dt + margin
            if math.hypot(xs[j] - xs[i], ys[j] - ys[i]) > reach:
                continue
            if fast_kernels.rectangles_apart(
                (xs[i], ys[i], float(vi.heading), speeds[i], vi.LENGTH / 2, vi.WIDTH / 2),
                (xs[j], ys[j], float(vj.heading), speeds[j], vj.LENGTH / 2, vj.WIDTH / 2), dt, margin,
            ):
                continue
            pairs.append((i, j))
    pairs.sort()
    return pairs


COLLISION_ARRAYS = ("position", "speed", "heading", "diagonal", "half_length", "half_width", "checks", "collidable")
"""The RoadState arrays ``close_pairs_of`` reads."""


def close_pairs_of(states: list, dt: float, margin: float) -> list[np.ndarray]:
    """``close_pairs`` for each ``RoadState`` (trainer/envs/fastsim/state.py) of a batch, in
    numpy and in one pass over all of them: each road's sorted (i, j > i) rows. Each test only
    drops a pair whose stock check is certain to do nothing (by more than ``margin``), so
    numpy's rounding, not libm's, is as good as the plain floats'. The roads are laid end to
    end along x, far enough apart that no pair spans two of them (finite positions only)."""
    x_all = [state.position[:, 0] for state in states]
    a = {name: np.concatenate([getattr(state, name) for state in states]) for name in COLLISION_ARRAYS}
    sizes = [len(x) for x in x_all]
    road_of = np.repeat(np.arange(len(states)), sizes)
    x, y, speed = a["position"][:, 0], a["position"][:, 1], a["speed"]
    window = a["diagonal"].max() + np.abs(speed).max() * dt + margin
    spacing = 2 * (np.abs(x).max() + window) + 1
    laid = x + road_of * spacing  # only for the sweep window: rounding here is far below margin
    order = np.argsort(laid, kind="stable")
    xs = laid[order]
    n = len(x)
    end = np.searchsorted(xs, xs + window, side="right")
    count = np.maximum(end - np.arange(n) - 1, 0)
    a_rank = np.repeat(np.arange(n), count)
    b_rank = a_rank + 1 + np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    first, second = order[a_rank], order[b_rank]
    i, j = np.minimum(first, second), np.maximum(first, second)
    checks, collidable, diagonal = a["checks"], a["collidable"], a["diagonal"]
    keep = (road_of[i] == road_of[j]) & (checks[i] | checks[j]) & collidable[i] & collidable[j]
    reach = (diagonal[i] + diagonal[j]) / 2 + np.abs(speed[i]) * dt + margin
    keep &= ~(np.hypot(x[j] - x[i], y[j] - y[i]) > reach)
    i, j = i[keep], j[keep]
    heading, half_length, half_width = a["heading"], a["half_length"], a["half_width"]
    apart = fast_kernels.rectangles_apart_arrays(
        (x[i], y[i], heading[i], speed[i], half_length[i], half_width[i]),
        (x[j], y[j], heading[j], speed[j], half_length[j], half_width[j]), dt, margin)
    i, j = i[~apart], j[~apart]
    order = np.lexsort((j, i))
    i, j = i[order], j[order]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    bounds = np.searchsorted(i, offsets)
    return [np.stack([i[lo:hi] - base, j[lo:hi] - base], axis=1)
            for lo, hi, base in zip(bounds[:-1], bounds[1:], offsets[:-1])]
