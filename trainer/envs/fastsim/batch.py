"""Frames of several fast roads as one batch: each element-wise kernel runs once per frame over
the vehicles of all of them (trainer/envs/fastsim/idm.py ``mobil_decisions`` and ``act``,
trainer/envs/fastsim/frame.py ``step_kernels``).

What must stay sequential stays per road and in road order: each road's MOBIL answers,
``follow_road`` / ``change_lane_policy`` decisions, front-vehicle lookups and collision
pairs. The kernels are element-wise and checked to give an element the same bits at any
position of an array (``kernels.batch_problem``), so a road's numbers do not depend on
which roads share its batch: every env's trajectory is the one it has alone.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from trainer.envs.fastsim import collisions, idm
from trainer.envs.fastsim.collisions import COLLISION_MARGIN
from trainer.envs.fastsim.frame import FRAME_ERRORS, STEP_ARRAYS, BatchFrame, decide, step_begin, step_end, step_kernels


@FRAME_ERRORS
def act_roads(roads: list) -> None:
    """``FastRoad.act`` for every road: the batchable ones as one ``BatchFrame`` per lane
    geometry (MOBIL answers and IDM for all their vehicles at once), each road's sequential
    decisions in its own road order; the others per vehicle."""
    groups: dict = {}
    for road in roads:
        road._cache_token = None
        state = road._batch_state()
        if state is None:
            road.act()
        else:
            groups.setdefault(_geometry(state.lanes), []).append(road)
    for group in groups.values():
        states = [road._state for road in group]
        for state in states:
            state.pull_plain()
        batch = BatchFrame(states)
        try:
            for road, frame in zip(group, batch.frames):
                road._begin_frame(frame)
            answers = idm.mobil_decisions(batch)
            for road, frame in zip(group, batch.frames):
                road._mobil = answers
                decide(road, frame)
                road._mobil = None
            idm.act(batch)
        finally:
            for road in group:
                road._mobil = road._frame = None


@FRAME_ERRORS
def step_roads(roads: list, dt: float) -> None:
    """``FastRoad.step`` for every road, the batchable ones' kernels as one call."""
    states = []
    for road in roads:
        state = None if road.objects else road._batch_state()
        if state is None:
            road.step(dt)
            continue
        road._cache_token = None
        step_begin(state, dt)
        states.append((road, state))
    if not states:
        return
    first = states[0][1]
    if all(_geometry(state.lanes) == _geometry(first.lanes) for _, state in states):
        merged = SimpleNamespace(**{name: np.concatenate([getattr(s, name) for _, s in states])
                                    for name in STEP_ARRAYS})
        step_kernels(merged, dt, first.geometry)
        start = 0
        for _, state in states:
            end = start + len(state.vehicles)
            for name in STEP_ARRAYS:
                getattr(state, name)[...] = getattr(merged, name)[start:end]
            start = end
    else:
        for _, state in states:
            step_kernels(state, dt, state.geometry)
    for _, state in states:
        step_end(state, dt)
    together = [(road, state) for road, state in states if road._collides_in_batch(state)]
    pairs = dict(zip((id(road) for road, _ in together),
                     collisions.close_pairs_of([state for _, state in together], dt, COLLISION_MARGIN)
                     if together else []))
    for road, state in states:
        road._handle_batched_collisions(dt, state, pairs.get(id(road)))


def _geometry(lanes: list) -> tuple:
    """A road's axis lanes (index, start, length, heading, width, speed limit, forbidden) lane by
    lane: roads with equal ones batch together."""
    return tuple((entry[0], *entry[2:], lane.width, lane.speed_limit, lane.forbidden) for entry in lanes
                 for lane in (entry[1],))


def simulate(envs: list, actions: list) -> None:
    """``AbstractEnv._simulate(action)`` for every env, frame by frame in lockstep: the
    actions forwarded at each policy step's first frame, then one batched act and step of
    all roads per frame. ``envs`` are fast highway envs of one config."""
    config = envs[0].config
    frames = int(config["simulation_frequency"] // config["policy_frequency"])
    for env in envs:
        env.road.new_policy_step()
    for frame in range(frames):
        for env, action in zip(envs, actions):
            if action is not None and not env.config["manual_control"] and env.steps % frames == 0:
                env.action_type.act(action)
        act_roads([env.road for env in envs])
        step_roads([env.road for env in envs], 1 / config["simulation_frequency"])
        for env in envs:
            env.steps += 1
            if frame < frames - 1:
                env._automatic_rendering()
    for env in envs:
        env.enable_auto_render = False
