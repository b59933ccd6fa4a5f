"""Frames of several fast roads as one batch: each element-wise kernel runs once per frame over
the vehicles of all of them (trainer/envs/fastsim/frame.py ``act_kernels``, ``step_kernels``).

What must stay sequential stays per road and in road order: each road's MOBIL answers,
``follow_road`` / ``change_lane_policy`` decisions, front-vehicle lookups and collision
pairs. The kernels are element-wise and checked to give an element the same bits at any
position of an array (``fast_kernels.batch_problem``), so a road's numbers do not depend on
which roads share its batch: every env's trajectory is the one it has alone.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from trainer.envs.fastsim import frame as frame_batch


def act_roads(roads: list) -> None:
    """``FastRoad.act`` for every road, the batchable ones' kernels as one call."""
    jobs = []
    for road in roads:
        road._cache_token = None
        state = road._batch_state()
        if state is None:
            road.act()
        else:
            jobs.append((road, road._start_frame(state)))
    try:
        inputs = []
        for road, frame in jobs:
            road._mobil = frame_batch.mobil_decisions(road, frame)
            frame_batch.decide(road, frame)
            road._mobil = None
            rows = np.flatnonzero(frame.state.is_idm & ~frame.state.crashed)
            inputs.append((frame.state, rows, frame_batch.act_inputs(frame, rows)))
        if inputs:
            merged = {key: np.concatenate([x[key] for _, _, x in inputs]) for key in inputs[0][2]}
            steering, acceleration = frame_batch.act_kernels(merged)
            start = 0
            for state, rows, _ in inputs:
                end = start + len(rows)
                state.steer[rows] = steering[start:end]
                state.acc[rows] = acceleration[start:end]
                start = end
    finally:
        for road, _ in jobs:
            road._mobil = road._frame = None


def step_roads(roads: list, dt: float) -> None:
    """``FastRoad.step`` for every road, the batchable ones' kernels as one call."""
    states = []
    for road in roads:
        state = None if road.objects else road._batch_state()
        if state is None:
            road.step(dt)
            continue
        road._cache_token = None
        frame_batch.step_begin(state, dt)
        states.append((road, state))
    if not states:
        return
    lanes = states[0][1].lanes
    if all(_same_geometry(state.lanes, lanes) for _, state in states):
        merged = SimpleNamespace(**{name: np.concatenate([getattr(s, name) for _, s in states])
                                    for name in frame_batch.STEP_ARRAYS})
        frame_batch.step_kernels(merged, dt, lanes)
        start = 0
        for _, state in states:
            end = start + len(state.vehicles)
            for name in frame_batch.STEP_ARRAYS:
                getattr(state, name)[...] = getattr(merged, name)[start:end]
            start = end
    else:
        for _, state in states:
            frame_batch.step_kernels(state, dt, state.lanes)
    for road, state in states:
        position, speed = frame_batch.step_end(state, dt)
        road._handle_vehicle_collisions(dt, position, speed)


def _same_geometry(lanes: list, other: list) -> bool:
    """Whether two roads' axis lanes have the same (start, length, heading), lane by lane."""
    return len(lanes) == len(other) and all(a[2:] == b[2:] for a, b in zip(lanes, other))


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
