"""The collision broad phase of the fast simulator (trainer/envs/fastsim/road.py): which vehicle pairs
need highway-env's own ``handle_collisions``, in the stock (i, j > i) order.

A pair left out is one for which the stock check provably does nothing: its spherical
pre-check fails (by more than ``margin``, far above rounding), or one vehicle's axes
separate the two rectangles (``kernels.rectangles_apart_arrays``).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from trainer.envs.fastsim import kernels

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


def vehicle_arrays(vehicles: list, position: np.ndarray, speed: np.ndarray) -> SimpleNamespace:
    """``COLLISION_ARRAYS`` of vehicles that keep their own attributes (a frame off the batch path)."""
    return SimpleNamespace(
        position=position, speed=speed, heading=np.array([v.heading for v in vehicles], dtype=float),
        diagonal=np.array([v.diagonal for v in vehicles], dtype=float),
        half_length=np.array([v.LENGTH / 2 for v in vehicles], dtype=float),
        half_width=np.array([v.WIDTH / 2 for v in vehicles], dtype=float),
        checks=np.array([bool(v.check_collisions) for v in vehicles], dtype=bool),
        collidable=np.array([bool(v.collidable) for v in vehicles], dtype=bool))


COLLISION_ARRAYS = ("position", "speed", "heading", "diagonal", "half_length", "half_width", "checks", "collidable")
"""The RoadState arrays ``close_pairs_of`` reads."""


def close_pairs_of(states: list, dt: float, margin: float) -> list[np.ndarray]:
    """The pairs of each road that may pass the stock pre-check *and* its rectangle test, as
    sorted (i, j > i) rows, for the ``COLLISION_ARRAYS`` of several roads (``RoadState``s,
    trainer/envs/fastsim/state.py, or ``vehicle_arrays``) in one pass. Finite positions only.

    A pair further apart in x than the largest pre-check radius is further apart than that
    in distance, so an x-sorted sweep stops there; the rest get the pre-check with
    ``margin``, then ``kernels.rectangles_apart_arrays``'s separating-axis bound. Each
    test only drops a pair whose stock check is certain to do nothing (by more than
    ``margin``), so numpy's rounding cannot matter. The roads are laid end to end along x,
    far enough apart that no pair spans two of them."""
    alone = len(states) == 1
    if alone:
        a = {name: getattr(states[0], name) for name in COLLISION_ARRAYS}
    else:
        a = {name: np.concatenate([getattr(state, name) for state in states]) for name in COLLISION_ARRAYS}
    sizes = [len(state.position) for state in states]
    road_of = np.repeat(np.arange(len(states)), sizes)
    x, y, speed = a["position"][:, 0], a["position"][:, 1], a["speed"]
    window = a["diagonal"].max() + np.abs(speed).max() * dt + margin
    if alone:
        laid = x
    else:
        spacing = 2 * (np.abs(x).max() + window) + 1
        laid = x + road_of * spacing  # only for the sweep window: rounding here is far below margin
    order = laid.argsort(kind="stable")
    xs = laid[order]
    n = len(x)
    end = xs.searchsorted(xs + window, side="right")
    count = np.maximum(end - np.arange(n) - 1, 0)
    a_rank = np.repeat(np.arange(n), count)
    b_rank = a_rank + 1 + np.arange(count.sum()) - np.repeat(count.cumsum() - count, count)
    first, second = order[a_rank], order[b_rank]
    i, j = np.minimum(first, second), np.maximum(first, second)
    checks, collidable, diagonal = a["checks"], a["collidable"], a["diagonal"]
    keep = (checks[i] | checks[j]) & collidable[i] & collidable[j]
    if not alone:
        keep &= road_of[i] == road_of[j]
    reach = (diagonal[i] + diagonal[j]) / 2 + np.abs(speed[i]) * dt + margin
    keep &= ~(np.hypot(x[j] - x[i], y[j] - y[i]) > reach)
    i, j = i[keep], j[keep]
    heading, half_length, half_width = a["heading"], a["half_length"], a["half_width"]
    apart = kernels.rectangles_apart_arrays(
        (x[i], y[i], heading[i], speed[i], half_length[i], half_width[i]),
        (x[j], y[j], heading[j], speed[j], half_length[j], half_width[j]), dt, margin)
    i, j = i[~apart], j[~apart]
    order = np.lexsort((j, i))
    i, j = i[order], j[order]
    if alone:
        return [np.stack([i, j], axis=1)]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    bounds = i.searchsorted(offsets)
    return [np.stack([i[lo:hi] - base, j[lo:hi] - base], axis=1)
            for lo, hi, base in zip(bounds[:-1], bounds[1:], offsets[:-1])]
