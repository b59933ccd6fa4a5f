"""One simulation frame for all vehicles at once: IDM/MOBIL's steering and acceleration,
the bicycle kinematics and the closest-lane update, on arrays (trainer/fast_kernels.py).

``FastRoad`` (trainer/fast_sim.py) calls ``act`` and ``step`` instead of looping over its
vehicles when ``FastRoad._frame_batchable`` allows it. Each function gathers the
per-vehicle inputs in road order, calls each kernel once, and writes every result back
with the type the stock code leaves (speed a Python float, heading a numpy float64,
position updated in place), so anything reading a vehicle sees what stock would show.
Per-vehicle code that stays in Python (decisions, neighbour lookups, ``clip_actions``) is
highway-env's own or fast_sim.py's exact versions.
"""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle

from trainer import fast_kernels, fast_sim

IDM_CONSTANTS = frozenset({
    "TAU_PURSUIT", "KP_LATERAL", "KP_HEADING", "LENGTH", "MAX_STEERING_ANGLE", "ACC_MAX",
    "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "DISTANCE_WANTED", "TIME_WANTED",
    "POLITENESS", "LANE_CHANGE_MIN_ACC_GAIN", "LANE_CHANGE_MAX_BRAKING_IMPOSED", "LANE_CHANGE_DELAY",
})
"""Read from the class here; a vehicle that overrides one of them keeps the per-vehicle path."""
PLAIN_KINDS = (MDPVehicle, ControlledVehicle, Vehicle)
"""Vehicle kinds whose own act() runs in road order and whose step is ``Vehicle.step``."""


def _free_ratio(ego, clip) -> float:
    """``IDMVehicle.acceleration``'s ``max(v, 0) / |not_zero(v0)|``, v0 clipped to the lane's limit."""
    target_speed = getattr(ego, "target_speed", 0)
    lane = ego.lane
    if lane and lane.speed_limit is not None:
        target_speed = clip(target_speed, 0, lane.speed_limit)
    return max(ego.speed, 0) / abs(utils.not_zero(target_speed))


class Frame:
    """What the vehicles' act() read in one frame, computed once for all of them.

    Positions, speeds, headings, lanes and target speeds do not change while vehicles act
    (an act() changes its own target lane, timer and action only), so the frame's
    directions and velocities (``RoadObject.direction``, ``Vehicle.velocity``), every
    vehicle's coordinates on every lane (``fast_kernels.axis_lane_coordinates``, the
    expression of ``AxisAlignedLane.local_coordinates``) and IDM's free-road ratios are
    the numbers the stock per-vehicle calls would compute.
    """

    def __init__(self, road) -> None:
        vehicles = road.vehicles
        self.row_of = {id(v): k for k, v in enumerate(vehicles)}
        self.heading = np.array([v.heading for v in vehicles], dtype=float)
        self.speed = np.array([v.speed for v in vehicles], dtype=float)
        self.direction = np.stack([np.cos(self.heading), np.sin(self.heading)], axis=1)
        self.velocity = self.speed[:, None] * self.direction
        self.position = np.array([v.position for v in vehicles], dtype=float)
        self.lanes = road.network.axis_lanes()
        self.column = {index: k for k, (index, *_) in enumerate(self.lanes)}
        self.s = np.empty((len(vehicles), len(self.lanes)))
        self.lateral = np.empty_like(self.s)
        for k, (_, _, sx, sy, _, _) in enumerate(self.lanes):
            self.s[:, k], self.lateral[:, k] = fast_kernels.axis_lane_coordinates(
                self.position[:, 0], self.position[:, 1], sx, sy)
        self.s_rows = self.s.tolist()
        self.lateral_rows = self.lateral.tolist()
        self._ratio: dict[int, float] = {}

    def free_ratio(self, ego) -> float:
        ratio = self._ratio.get(id(ego))
        if ratio is None:
            ratio = self._ratio[id(ego)] = _free_ratio(ego, fast_sim.scalar_clip)
        return ratio

    def lane_distance(self, ego, other) -> float:
        """``ego.lane_distance_to(other)``: along the ego's lane."""
        s = self.s_rows
        column = self.column[ego.lane_index]
        return s[self.row_of[id(other)]][column] - s[self.row_of[id(ego)]][column]


def mobil_decisions(road, frame: Frame) -> dict:
    """``IDMVehicle.mobil`` for every (vehicle, side lane) that ``change_lane_policy`` will
    ask about this frame, as {(id(vehicle), lane_index): bool}.

    Which vehicles ask is predicted from their state before the frame (not changing lane,
    timer due, lane reachable, moving); a wrong guess only costs time, since
    ``FastIDMVehicle.mobil`` computes what it does not find. The answers are exact because
    MOBIL reads only positions, speeds, headings, lanes and target speeds (and the route,
    so vehicles with one are left out), and no act() of the frame changes those: the
    vehicles acted before it in road order changed their target lanes, timers and actions
    only.
    """
    idm = fast_sim.FastIDMVehicle
    clip = fast_sim.scalar_clip
    network = road.network
    vehicles = road.vehicles
    asks = []
    for v in vehicles:
        if (type(v) is idm and not v.crashed and v.enable_lane_change and not v.route
                and v.lane_index == v.target_lane_index and utils.do_every(idm.LANE_CHANGE_DELAY, v.timer)
                and not np.abs(v.speed) < 1):
            lanes = [lane for lane in network.side_lanes(v.lane_index) if network.get_lane(lane).is_reachable_from(v.position)]
            if lanes:
                asks.append((v, lanes))
    if not asks:
        return {}
    requests = []  # (ego, front or None, delta of the asking vehicle): one acceleration() each

    def ask(ego, front, delta):
        requests.append((ego, front, delta))
        return len(requests) - 1

    plans = []
    for v, lanes in asks:
        old_preceding, old_following = road.neighbour_vehicles(v)
        self_a = ask(v, old_preceding, v.DELTA)
        old_following_a = ask(old_following, v, v.DELTA)
        old_following_pred_a = ask(old_following, old_preceding, v.DELTA)
        for lane_index in lanes:
            new_preceding, new_following = road.neighbour_vehicles(v, lane_index)
            plans.append((v, lane_index, ask(new_following, new_preceding, v.DELTA), ask(new_following, v, v.DELTA),
                          ask(v, new_preceding, v.DELTA), self_a, old_following_a, old_following_pred_a))

    speed, direction, velocity, row_of = frame.speed, frame.direction, frame.velocity, frame.row_of
    live = [k for k, (ego, _, _) in enumerate(requests) if ego]  # acceleration(None, ...) is 0
    pairs = [k for k in live if requests[k][1]]
    with np.errstate(all="ignore"):
        free = fast_kernels.free_road_accelerations(
            np.array([frame.free_ratio(requests[k][0]) for k in live], dtype=float),
            np.array([requests[k][2] for k in live], dtype=float), idm.COMFORT_ACC_MAX,
        ).tolist()
        terms = []
        if pairs:
            e = np.array([row_of[id(requests[k][0])] for k in pairs])
            f = np.array([row_of[id(requests[k][1])] for k in pairs])
            distance = [frame.lane_distance(requests[k][0], requests[k][1]) for k in pairs]
            terms = fast_kernels.interaction_terms(
                speed[e], np.array(distance, dtype=float), velocity[e], velocity[f], direction[e],
                idm.COMFORT_ACC_MAX, idm.DISTANCE_WANTED, idm.TIME_WANTED, idm.COMFORT_ACC_MIN,
            ).tolist()
    value = [0] * len(requests)
    for k, a in zip(live, free):
        value[k] = a
    for k, t in zip(pairs, terms):
        value[k] = value[k] - t

    decisions = {}
    for v, lane_index, nf_a, nf_pred_a, self_pred_a, self_a, of_a, of_pred_a in plans:
        new_following_a, new_following_pred_a = value[nf_a], value[nf_pred_a]
        if new_following_pred_a < -idm.LANE_CHANGE_MAX_BRAKING_IMPOSED:
            decisions[(id(v), lane_index)] = False
            continue
        jerk = value[self_pred_a] - value[self_a] + idm.POLITENESS * (
            new_following_pred_a - new_following_a + value[of_pred_a] - value[of_a]
        )
        decisions[(id(v), lane_index)] = not jerk < idm.LANE_CHANGE_MIN_ACC_GAIN
    return decisions


def act(road, deferred: list, frame: Frame) -> None:
    """Steering and IDM acceleration of the IDM vehicles in ``deferred`` (not crashed, their
    follow_road and MOBIL already run), as ``IDMVehicle.act`` computes them."""
    idm = fast_sim.FastIDMVehicle
    clip = fast_sim.scalar_clip
    heading, speed, direction, velocity, row_of = frame.heading, frame.speed, frame.direction, frame.velocity, frame.row_of
    s_rows, lateral_rows, column, lanes = frame.s_rows, frame.lateral_rows, frame.column, frame.lanes

    rows = [row_of[id(v)] for v in deferred]
    lateral, future_heading = [], []
    ratio, delta = [], []
    pair_ego, pair_front, pair_distance = [], [], []
    slots = []  # per vehicle: pair index on its lane, on its target lane (or None)
    tau = idm.TAU_PURSUIT
    for v, row in zip(deferred, rows):
        target = column[v.target_lane_index]  # steering_control
        future_heading.append(lanes[target][1].heading_at(s_rows[row][target] + v.speed * tau))
        lateral.append(lateral_rows[row][target])
        ratio.append(frame.free_ratio(v))  # acceleration(): free-road part
        delta.append(v.DELTA)
        own = column[v.lane_index]  # lane_distance_to measures along the ego's lane
        own_s = s_rows[row][own]
        slot = []
        for lane_index in ((v.lane_index, v.target_lane_index) if v.lane_index != v.target_lane_index else (v.lane_index,)):
            front, _ = road.neighbour_vehicles(v, lane_index)
            if front:
                slot.append(len(pair_ego))
                f = row_of[id(front)]
                pair_ego.append(row)
                pair_front.append(f)
                pair_distance.append(s_rows[f][own] - own_s)
            else:
                slot.append(None)
        slots.append(slot)

    with np.errstate(all="ignore"):  # stock numpy scalars warn, and go on, alike
        steering = fast_kernels.steering_angles(
            np.array(lateral, dtype=float), np.array(future_heading, dtype=float), speed[rows], heading[rows],
            idm.KP_LATERAL, idm.KP_HEADING, idm.LENGTH / 2, idm.MAX_STEERING_ANGLE,
        ).tolist()
        free = fast_kernels.free_road_accelerations(
            np.array(ratio, dtype=float), np.array(delta, dtype=float), idm.COMFORT_ACC_MAX
        ).tolist()
        terms = []
        if pair_ego:
            e, f = np.array(pair_ego), np.array(pair_front)
            terms = fast_kernels.interaction_terms(
                speed[e], np.array(pair_distance, dtype=float), velocity[e], velocity[f], direction[e],
                idm.COMFORT_ACC_MAX, idm.DISTANCE_WANTED, idm.TIME_WANTED, idm.COMFORT_ACC_MIN,
            ).tolist()

    max_steering = idm.MAX_STEERING_ANGLE
    for k, v in enumerate(deferred):
        accelerations = [free[k] if slot is None else free[k] - terms[slot] for slot in slots[k]]
        acceleration = accelerations[0] if len(accelerations) == 1 else min(accelerations[0], accelerations[1])
        v.action = {
            "steering": clip(steering[k], -max_steering, max_steering),
            "acceleration": clip(acceleration, -idm.ACC_MAX, idm.ACC_MAX),
        }


def step(road, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``Vehicle.step`` (with ``IDMVehicle``'s timer) for every vehicle, then the closest
    lanes; returns the new positions and speeds for the collision broad phase."""
    idm = fast_sim.FastIDMVehicle
    vehicles = road.vehicles
    steering, acceleration, half_length = [], [], []
    for v in vehicles:
        if type(v) is idm:
            v.timer += dt
        v.clip_actions()
        steering.append(v.action["steering"])
        acceleration.append(v.action["acceleration"])
        half_length.append(v.LENGTH / 2)
    old_position = np.array([v.position for v in vehicles], dtype=float)
    speed = [v.speed for v in vehicles]
    with np.errstate(all="ignore"):
        dx, dy, heading = fast_kernels.bicycle_steps(
            np.array(steering, dtype=float), np.array([v.heading for v in vehicles], dtype=float),
            np.array(speed, dtype=float), np.array(half_length, dtype=float), dt,
        )
        x = (old_position[:, 0] + dx).tolist()
        y = (old_position[:, 1] + dy).tolist()
    headings = list(heading)  # numpy float64, as stock's heading += np.float64
    new_speed = []
    for k, v in enumerate(vehicles):
        position = v.position
        position[0] = x[k]
        position[1] = y[k]
        if v.impact is not None:
            position += v.impact
            v.crashed = True
            v.impact = None
        v.heading = headings[k]
        v.speed += acceleration[k] * dt
        new_speed.append(v.speed)
    position = np.array([v.position for v in vehicles], dtype=float)
    lanes = road.network.axis_lanes()
    with np.errstate(all="ignore"):
        closest = fast_kernels.closest_axis_lanes(
            position[:, 0], position[:, 1], heading, [entry[2:] for entry in lanes]
        ).tolist()
    for v, k in zip(vehicles, closest):  # Vehicle.on_state_update (no history: checked)
        v.lane_index = lanes[k][0]
        v.lane = lanes[k][1]
    return position, np.array(new_speed, dtype=float)
