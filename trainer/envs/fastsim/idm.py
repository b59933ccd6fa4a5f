"""IDM and MOBIL for every vehicle of a ``BatchFrame`` (trainer/envs/fastsim/frame.py) at once:
the MOBIL answers ``change_lane_policy`` will ask for, then steering and acceleration.

Each function gathers its inputs for all vehicles of all roads of the batch (rows are the
batch's), finds every front and rear vehicle in one ``LaneIndex`` query, and calls each
kernel of trainer/envs/fastsim/kernels.py once, with the stock expressions in the stock order.
They run inside a frame (trainer/envs/fastsim/batch.py), under its ``FRAME_ERRORS``.
"""

from __future__ import annotations

import numpy as np

from trainer.envs.fastsim import kernels
from trainer.envs.fastsim.frame import BatchFrame
from trainer.envs.fastsim.vehicle import FastIDMVehicle


def accelerations(batch: BatchFrame, ego: np.ndarray, front: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """``IDMVehicle.acceleration(ego, front)`` per element, ``delta`` being the DELTA of the
    vehicle that asks; ego -1 is None (0), front -1 is no front (the free-road term only)."""
    value = np.zeros(len(ego))
    live = ego >= 0
    pair = live & (front >= 0)
    value[live] = kernels.free_road_accelerations(batch.ratio[ego[live]], delta[live],
                                                  FastIDMVehicle.COMFORT_ACC_MAX)
    if pair.any():
        e, f = ego[pair], front[pair]
        along = batch.lane[e]  # lane_distance_to: along the ego's own lane
        value[pair] = value[pair] - _interaction(batch, e, f, batch.s[f, along] - batch.s[e, along])
    return value


def _interaction(batch: BatchFrame, e: np.ndarray, f: np.ndarray, distance: np.ndarray) -> np.ndarray:
    idm = FastIDMVehicle
    return kernels.interaction_terms(
        batch.speed[e], distance, batch.velocity[e], batch.velocity[f], batch.direction[e],
        idm.COMFORT_ACC_MAX, idm.DISTANCE_WANTED, idm.TIME_WANTED, idm.COMFORT_ACC_MIN,
    )


def mobil_decisions(batch: BatchFrame) -> dict:
    """``IDMVehicle.mobil`` for every (vehicle, side lane) that ``change_lane_policy`` will
    ask about this frame, as {(id(vehicle), lane_index): bool}.

    Which vehicles ask is predicted from their state before the frame (not changing lane,
    timer due, lane reachable, moving); a wrong guess only costs time, since
    ``FastIDMVehicle.mobil`` computes what it does not find. ``batch.asked`` keeps the rows
    predicted, ``batch.plans`` each one's reachable side lanes with their answers, in
    ``side_lanes`` order (what ``frame.decide`` applies). The answers are exact because
    MOBIL reads only positions, speeds, headings, lanes and target speeds (and the route,
    so vehicles with one are left out), and no act() of the frame changes those: the
    vehicles acted before it in road order changed their target lanes, timers and actions
    only.
    """
    idm = FastIDMVehicle
    due = (batch.is_idm & ~batch.crashed & batch.lane_change & ~batch.has_route
           & (batch.lane == batch.targets())
           & (idm.LANE_CHANGE_DELAY < batch.timer) & ~(np.abs(batch.speed) < 1))
    rows = due.nonzero()[0]
    batch.asked, batch.plans = set(rows.tolist()), {}
    state = batch.states[0]
    sides = state.side_columns[batch.lane[rows]]  # (asking row, left / right): the lane's side lanes
    width, end, forbidden = (state.reach[:, k] for k in range(3))
    lane = np.maximum(sides, 0)
    s, lateral = batch.s[rows[:, None], lane], batch.lateral[rows[:, None], lane]
    # is_reachable_from, on the frame's coordinates
    reachable = (sides >= 0) & (forbidden[lane] == 0) & (np.abs(lateral) <= width[lane]) & (0 <= s) & (s < end[lane])
    ask_of_plan, side_of_plan = np.nonzero(reachable)  # row-major: by vehicle, then left before right
    if not len(ask_of_plan):
        return {}
    first = np.empty(len(ask_of_plan), dtype=bool)  # np.unique of the sorted ask_of_plan, with its inverse
    first[:1] = True
    first[1:] = ask_of_plan[1:] != ask_of_plan[:-1]
    asking, plan_ask = rows[ask_of_plan[first]], first.cumsum() - 1
    plan_lane = sides[ask_of_plan, side_of_plan]
    plan_row = asking[plan_ask]
    n = len(asking)
    new_preceding, new_following = batch.neighbours_and_own(plan_lane, plan_row)
    own_front, own_rear = batch.own_neighbours()
    old_preceding, old_following = own_front[asking], own_rear[asking]
    # mobil's acceleration() calls: self_a, old_following_a, old_following_pred_a per asking
    # vehicle, then new_following_a, new_following_pred_a, self_pred_a per (vehicle, lane)
    ego = np.concatenate([asking, old_following, old_following, new_following, new_following, plan_row])
    front = np.concatenate([old_preceding, asking, old_preceding, new_preceding, plan_row, new_preceding])
    delta_asking, delta_plan = batch.delta[asking], batch.delta[plan_row]
    delta = np.concatenate([delta_asking, delta_asking, delta_asking, delta_plan, delta_plan, delta_plan])
    value = accelerations(batch, ego, front, delta)
    m = len(plan_row)
    self_a, old_following_a, old_following_pred_a = (value[k * n:(k + 1) * n][plan_ask] for k in range(3))
    new_following_a, new_following_pred_a, self_pred_a = (value[3 * n + k * m:3 * n + (k + 1) * m] for k in range(3))
    jerk = self_pred_a - self_a + idm.POLITENESS * (
        new_following_pred_a - new_following_a + old_following_pred_a - old_following_a
    )
    change = ~(new_following_pred_a < -idm.LANE_CHANGE_MAX_BRAKING_IMPOSED) & ~(jerk < idm.LANE_CHANGE_MIN_ACC_GAIN)
    lanes = batch.lanes
    answers = {}
    for row, c, answer in zip(plan_row.tolist(), plan_lane.tolist(), change.tolist()):
        answers[(id(batch.vehicle(row)), lanes[c][0])] = answer
        batch.plans.setdefault(row, []).append((c, answer))
    return answers


def act(batch: BatchFrame) -> None:
    """Steering and acceleration of every IDM vehicle that is not crashed (its follow_road
    and MOBIL already run: target lanes are read now), as ``IDMVehicle.act`` computes them,
    into each road state's action arrays; and of every ``Controlled`` vehicle (the ego), as
    ``ControlledVehicle.act`` without a meta-action computes them (the same steering
    control, ``speed_control`` for the acceleration), into its own ``action``.

    Lanes are axis-aligned ``StraightLane``s, so ``heading_at`` is the lane's heading
    whatever its argument. ``min(a, b)`` keeps a unless ``b < a``: ``np.where(b < a, b, a)``.
    """
    idm = FastIDMVehicle
    rows = (batch.is_idm & ~batch.crashed).nonzero()[0]
    egos = batch.controlled.nonzero()[0]
    if not len(rows) and not len(egos):
        return
    target_all = batch.targets()
    own, target = batch.lane[rows], target_all[rows]
    changing = own != target
    front = batch.own_neighbours()[0][rows]
    front_target = np.full(len(rows), -1)
    if changing.any():
        front_target[changing] = batch.neighbours(target[changing], rows[changing])[0]
    steered = np.concatenate([rows, egos])
    steered_target = target_all[steered]
    steering = kernels.steering_angles(
        batch.lateral[steered, steered_target], batch.lane_heading[steered_target], batch.speed[steered],
        batch.heading[steered], idm.KP_LATERAL, idm.KP_HEADING, idm.LENGTH / 2, idm.MAX_STEERING_ANGLE,
    )
    steering = steering.clip(-idm.MAX_STEERING_ANGLE, idm.MAX_STEERING_ANGLE)  # act()'s own clip
    ego_steering, steering = steering[len(rows):], steering[:len(rows)]
    ego_acceleration = idm.KP_A * (batch.target_speed[egos] - batch.speed[egos])  # speed_control
    free = kernels.free_road_accelerations(batch.ratio[rows], batch.delta[rows], idm.COMFORT_ACC_MAX)
    own_s = batch.s[rows, own]
    on_lane, on_target = free.copy(), free.copy()
    for acceleration, ahead in ((on_lane, front), (on_target, front_target)):
        has = ahead >= 0
        if has.any():
            e, f = rows[has], ahead[has]
            acceleration[has] = free[has] - _interaction(batch, e, f, batch.s[f, own[has]] - own_s[has])
    acceleration = np.where(changing & (on_target < on_lane), on_target, on_lane)
    acceleration = acceleration.clip(-idm.ACC_MAX, idm.ACC_MAX)
    road = batch.road_of[rows]
    for k, state in enumerate(batch.states):
        mine = road == k
        local = rows[mine] - batch.offsets[k]
        state.steer[local] = steering[mine]
        state.acc[local] = acceleration[mine]
    for row, steer, acc in zip(egos.tolist(), ego_steering, ego_acceleration):
        batch.vehicle(row).action = {"steering": steer, "acceleration": acc}  # Vehicle.act
