"""One simulation frame for all vehicles at once: IDM/MOBIL's steering and acceleration,
the bicycle kinematics and the closest-lane update, on arrays (trainer/envs/fastsim/kernels.py).

``FastRoad`` (trainer/envs/fastsim/road.py) calls ``act`` and ``step`` instead of looping over its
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

from highway_env.road.lane import AbstractLane

from trainer.envs.fastsim import kernels as fast_kernels
from trainer.envs.fastsim.vehicle import FastIDMVehicle, scalar_clip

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



def on_lane_sorted(lane: AbstractLane, s: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """Rows whose coordinates pass ``lane.on_lane(..., margin=1)``, sorted by (s, row):
    ``on_lane``'s own comparisons, and ``lexsort`` is stable with -0.0 tying 0.0 as in
    Python's sort."""
    with np.errstate(invalid="ignore"):
        on = (np.abs(lateral) <= lane.width_at(0) / 2 + 1) & (-lane.VEHICLE_LENGTH <= s)
        on &= s < lane.length + lane.VEHICLE_LENGTH
    rows = np.flatnonzero(on)
    return rows[np.lexsort((rows, s[rows]))]


class Frame:
    """What the vehicles' act() read in one frame, computed once for all of them.

    Positions, speeds, headings, lanes and target speeds do not change while vehicles act
    (an act() changes its own target lane, timer and action only), so the frame's
    directions and velocities (``RoadObject.direction``, ``Vehicle.velocity``), every
    vehicle's coordinates on every lane (``fast_kernels.axis_lane_coordinates``, the
    expression of ``AxisAlignedLane.local_coordinates``) and IDM's free-road ratios are
    the numbers the stock per-vehicle calls would compute. They are read from the road's
    ``RoadState`` (trainer/envs/fastsim/state.py), which the frame shares, not copies.
    """

    def __init__(self, road) -> None:
        state = self.state = road._state
        self.row_of = state.row_of
        self.heading = state.heading
        self.speed = state.speed
        self.direction = np.stack([np.cos(self.heading), np.sin(self.heading)], axis=1)
        self.velocity = self.speed[:, None] * self.direction
        self.position = state.position
        self.lanes = state.lanes
        self.column = state.column
        starts = np.array([(sx, sy) for _, _, sx, sy, _, _ in self.lanes], dtype=float)
        self.s, self.lateral = fast_kernels.axis_lane_coordinates(  # (vehicle, lane) tables
            self.position[:, :1], self.position[:, 1:], starts[None, :, 0], starts[None, :, 1])
        self.s_rows = self.s.tolist()
        self.lane_heading = np.array([heading for *_, heading in self.lanes], dtype=float)
        self._tables: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.ratio = self._free_ratios(state)

    @staticmethod
    def _free_ratios(state) -> np.ndarray:
        """``_free_ratio`` of every vehicle; in numpy when all lanes share one speed limit."""
        limits = set(state.speed_limit)
        if len(limits) != 1 or None in limits:
            return np.array([_free_ratio(v, scalar_clip) for v in state.vehicles], dtype=float)
        limit = limits.pop()
        speed = state.speed
        with np.errstate(all="ignore"):
            clipped = np.clip(state.target_speed, 0, limit)
            return np.where(0 > speed, 0.0, speed) / np.abs(fast_kernels.not_zero(clipped))

    def free_ratio(self, ego) -> float:
        return self.ratio[self.row_of[id(ego)]]

    def table(self, column: int) -> tuple[np.ndarray, np.ndarray]:
        """The lane's on-lane vehicles as (s, row), sorted by (s, row): ``_lane_table``."""
        table = self._tables.get(column)
        if table is None:
            rows = on_lane_sorted(self.lanes[column][1], self.s[:, column], self.lateral[:, column])
            table = self._tables[column] = (self.s[rows, column], rows)
        return table

    def fronts(self, column: int, rows: np.ndarray) -> np.ndarray:
        """``FastRoad.neighbour_vehicles(v, lane)[0]`` as a row (-1 for None) for the vehicles
        at ``rows``: the same bisections, ties broken alike (the last of equal s, skipping the
        vehicle itself), for all of them at once."""
        s_sorted, on = self.table(column)
        m = len(on)
        if m == 0:
            return np.full(len(rows), -1)
        s = self.s[rows, column]
        start = np.searchsorted(s_sorted, s, side="left")
        itself = np.zeros(len(rows), dtype=bool)
        inside = start < m
        itself[inside] = on[start[inside]] == rows[inside]
        j = start + itself
        found = j < m
        last = np.searchsorted(s_sorted, s_sorted[np.minimum(j, m - 1)], side="right") - 1
        front = np.where(on[last] != rows, on[last], on[np.maximum(last - 1, 0)])
        return np.where(found, front, -1)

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
    idm = FastIDMVehicle
    network = road.network
    state = frame.state
    vehicles = state.vehicles
    with np.errstate(invalid="ignore"):
        due = (state.is_idm & ~state.crashed & state.lane_change & ~state.has_route & (state.lane == state.target)
               & (idm.LANE_CHANGE_DELAY < state.timer) & ~(np.abs(state.speed) < 1))
    asks = []
    for row in np.flatnonzero(due).tolist():
        v = vehicles[row]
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


def decide(road, frame: Frame) -> None:
    """The sequential part of a frame's act(), in road order: the other vehicles' own act(),
    and for each IDM vehicle ``follow_road`` and ``change_lane_policy`` where they can
    change anything (``follow_road`` only past its lane's end; ``change_lane_policy``
    only during a lane change or when its timer is due, as ``utils.do_every``). A vehicle
    that is skipped would have changed nothing, so the others see the stock sequence."""
    state = frame.state
    vehicles = state.vehicles
    delay = FastIDMVehicle.LANE_CHANGE_DELAY
    live = state.is_idm & ~state.crashed
    rows = np.arange(len(vehicles))
    with np.errstate(invalid="ignore"):
        follow = live & (frame.s[rows, state.target] > state.lane_end[state.target])
        due = live & state.lane_change & ((state.lane != state.target) | (delay < state.timer))
    for row in np.flatnonzero(follow | due | ~state.is_idm).tolist():
        v = vehicles[row]
        if not state.is_idm[row]:
            v.act()
            continue
        if follow[row]:
            v.follow_road()
        if v.enable_lane_change and (v.lane_index != v.target_lane_index or delay < v.timer):
            v.change_lane_policy()


def act(road, rows: np.ndarray, frame: Frame) -> None:
    """Steering and IDM acceleration of the IDM vehicles at ``rows`` (not crashed, their
    follow_road and MOBIL already run), as ``IDMVehicle.act`` computes them, all at once,
    into the road state's action arrays."""
    steering, acceleration = act_kernels(act_inputs(frame, rows))
    frame.state.steer[rows] = steering
    frame.state.acc[rows] = acceleration


def act_inputs(frame: Frame, rows: np.ndarray) -> dict:
    """What ``act_kernels`` needs for the vehicles at ``rows``: per vehicle, and per (vehicle,
    front vehicle) pair on its own lane and, while changing lanes, on its target lane.
    Every entry is element-wise, so the inputs of several roads can be concatenated."""
    state = frame.state
    own = state.lane[rows]
    target = state.target[rows]
    changing = own != target
    front = np.empty(len(rows), dtype=int)
    front_target = np.full(len(rows), -1)
    for c in np.unique(own).tolist():
        at = np.flatnonzero(own == c)
        front[at] = frame.fronts(c, rows[at])
    for c in np.unique(target[changing]).tolist():
        at = np.flatnonzero(changing & (target == c))
        front_target[at] = frame.fronts(c, rows[at])
    inputs = {
        "lateral": frame.lateral[rows, target], "lane_heading": frame.lane_heading[target],
        "speed": frame.speed[rows], "heading": frame.heading[rows], "ratio": frame.ratio[rows],
        "delta": state.delta[rows], "changing": changing,
    }
    own_s = frame.s[rows, own]
    for name, fronts in (("own", front), ("target", front_target)):
        has = fronts >= 0
        e, f = rows[has], fronts[has]
        inputs[f"{name}_has"] = has
        inputs[f"{name}_speed"] = frame.speed[e]
        inputs[f"{name}_distance"] = frame.s[f, own[has]] - own_s[has]
        inputs[f"{name}_velocity"] = frame.velocity[e]
        inputs[f"{name}_front_velocity"] = frame.velocity[f]
        inputs[f"{name}_direction"] = frame.direction[e]
    return inputs


def act_kernels(x: dict) -> tuple[np.ndarray, np.ndarray]:
    """``IDMVehicle.act``'s steering and acceleration from ``act_inputs`` (of one road or
    several, concatenated).

    Lanes are axis-aligned ``StraightLane``s, so ``heading_at`` is the lane's heading
    whatever its argument. ``min(a, b)`` keeps a unless ``b < a``: ``np.where(b < a, b, a)``.
    """
    idm = FastIDMVehicle
    with np.errstate(all="ignore"):  # stock numpy scalars warn, and go on, alike
        steering = fast_kernels.steering_angles(
            x["lateral"], x["lane_heading"], x["speed"], x["heading"],
            idm.KP_LATERAL, idm.KP_HEADING, idm.LENGTH / 2, idm.MAX_STEERING_ANGLE,
        )
        steering = np.clip(steering, -idm.MAX_STEERING_ANGLE, idm.MAX_STEERING_ANGLE)  # act()'s own clip
        free = fast_kernels.free_road_accelerations(x["ratio"], x["delta"], idm.COMFORT_ACC_MAX)
        accelerations = []
        for name in ("own", "target"):
            has = x[f"{name}_has"]
            acceleration = free.copy()
            if has.any():
                acceleration[has] = free[has] - fast_kernels.interaction_terms(
                    x[f"{name}_speed"], x[f"{name}_distance"], x[f"{name}_velocity"], x[f"{name}_front_velocity"],
                    x[f"{name}_direction"], idm.COMFORT_ACC_MAX, idm.DISTANCE_WANTED, idm.TIME_WANTED,
                    idm.COMFORT_ACC_MIN,
                )
            accelerations.append(acceleration)
        on_lane, on_target = accelerations
        acceleration = np.where(x["changing"] & (on_target < on_lane), on_target, on_lane)
        acceleration = np.clip(acceleration, -idm.ACC_MAX, idm.ACC_MAX)
    return steering, acceleration


STEP_ARRAYS = ("steer", "acc", "speed", "heading", "half_length", "position", "max_speed", "min_speed", "is_idm",
               "crashed", "has_impact", "impact", "lane")
"""The RoadState arrays ``step_kernels`` reads and writes."""


def step(road, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``Vehicle.step`` (with ``IDMVehicle``'s timer and ``clip_actions``) for every vehicle
    of the road's ``RoadState``, then the closest lanes; the other vehicles' rows are
    written back to them. Returns the positions and speeds for the collision broad phase."""
    state = road._state
    step_begin(state, dt)
    step_kernels(state, dt, state.lanes)
    return step_end(state, dt)


def step_begin(state, dt: float) -> None:
    """The IDM timers, and ``clip_actions`` of the vehicles that keep their own attributes."""
    state.timer[state.is_idm] += dt
    for row in state.plain_rows:
        v = state.vehicles[row]
        v.clip_actions()
        state.steer[row] = v.action["steering"]
        state.acc[row] = v.action["acceleration"]


def step_kernels(x, dt: float, lanes: list) -> None:
    """The element-wise part of ``Vehicle.step`` on ``STEP_ARRAYS`` (a RoadState, or several
    concatenated), in place: the IDM vehicles' ``clip_actions`` (a crashed vehicle steers 0
    and brakes by its speed; ``min``/``max`` against the speed bounds keep the action unless
    the bound is beyond it), the bicycle model, impacts, and the closest lanes."""
    idm, speed = x.is_idm, x.speed
    with np.errstate(all="ignore"):
        crashed = idm & x.crashed
        x.steer[crashed] = 0.0
        x.acc[crashed] = -1.0 * speed[crashed]
        above = 1.0 * (x.max_speed - speed)
        below = 1.0 * (x.min_speed - speed)
        fast, slow = speed > x.max_speed, speed < x.min_speed
        acc = x.acc
        acc[:] = np.where(idm & fast & (above < acc), above, acc)
        acc[:] = np.where(idm & ~fast & slow & (below > acc), below, acc)
        dx, dy, heading = fast_kernels.bicycle_steps(x.steer, x.heading, speed, x.half_length, dt)
        position = x.position
        position[:, 0] += dx
        position[:, 1] += dy
    hit = idm & x.has_impact
    if hit.any():
        position[hit] += x.impact[hit]
        x.crashed[hit] = True
        x.has_impact[hit] = False
    x.heading[:] = heading
    speed += acc * dt
    with np.errstate(all="ignore"):
        x.lane[:] = fast_kernels.closest_axis_lanes(
            position[:, 0], position[:, 1], heading, [entry[2:] for entry in lanes])


def step_end(state, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``Vehicle.step``'s writes for the vehicles that keep their own attributes, in its order
    (no history: checked); returns the positions and speeds."""
    vehicles, position, speed, lanes = state.vehicles, state.position, state.speed, state.lanes
    for row in state.plain_rows:
        v = vehicles[row]
        v.position[0] = position[row, 0]
        v.position[1] = position[row, 1]
        if v.impact is not None:
            v.position += v.impact
            v.crashed = True
            v.impact = None
            position[row] = v.position
            state.crashed[row] = True
        v.heading = state.heading[row]
        v.speed += v.action["acceleration"] * dt
        speed[row] = v.speed
        v.lane_index = lanes[state.lane[row]][0]
        v.lane = lanes[state.lane[row]][1]
    return position, speed
