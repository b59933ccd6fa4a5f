"""One simulation frame for all vehicles at once: what IDM/MOBIL read (``BatchFrame``, ``LaneIndex``;
their steering and acceleration are trainer/envs/fastsim/idm.py's), the sequential decisions, the
bicycle kinematics and the closest-lane update, on arrays (trainer/envs/fastsim/kernels.py).

``FastRoad.act`` (through trainer/envs/fastsim/batch.py ``act_roads``: ``decide`` here, then
trainer/envs/fastsim/idm.py ``act``) and ``FastRoad.step`` (``step`` here) run these instead of
looping over the vehicles when ``FastRoad._frame_batchable`` allows it. Each function gathers the
per-vehicle inputs in road order, calls each kernel once, and writes every result back
with the type the stock code leaves (speed a Python float, heading a numpy float64,
position updated in place), so anything reading a vehicle sees what stock would show.
Per-vehicle code that stays in Python (decisions, neighbour lookups, ``clip_actions``) is
highway-env's own or the exact versions of trainer/envs/fastsim/road.py and trainer/envs/fastsim/vehicle.py.
"""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle

from trainer.envs.fastsim import kernels
from trainer.envs.fastsim.vehicle import FastIDMVehicle, scalar_clip

FRAME_ERRORS = np.errstate(all="ignore")
"""numpy's floating-point warnings during a frame (``batch.act_roads``, ``batch.step_roads``,
``step``): off, once for the whole frame. Stock numpy scalars warn on the same NaN and inf
and go on alike; the numbers do not depend on it."""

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



def on_lane_sorted(bounds: tuple, s: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """Rows whose coordinates on one lane pass its ``on_lane(..., margin=1)``, sorted by (s,
    row): ``on_lanes`` with that lane's ``lane_bounds``, and ``lexsort`` is stable with -0.0
    tying 0.0 as in Python's sort."""
    rows = np.flatnonzero(on_lanes(bounds, s, lateral))
    return rows[np.lexsort((rows, s[rows]))]


def on_lanes(bounds: tuple, s: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """``lane.on_lane(..., margin=1)``'s own comparisons, from the (vehicle, lane) coordinate
    tables ``s`` and ``lateral`` and the lanes' ``lane_bounds``."""
    half_width, back, end = bounds
    return (np.abs(lateral) <= half_width) & (back <= s) & (s < end)


class BatchFrame:
    """What the vehicles' act() read in one frame, computed once for all vehicles of one or
    several roads (``RoadState``s, trainer/envs/fastsim/state.py, of roads with the same lanes).

    Positions, speeds, headings, lanes and target speeds do not change while vehicles act
    (an act() changes its own target lane, timer and action only), so the frame's
    directions and velocities (``RoadObject.direction``, ``Vehicle.velocity``), every
    vehicle's coordinates on every lane (``kernels.axis_lane_coordinates``, the
    expression of ``AxisAlignedLane.local_coordinates``) and IDM's free-road ratios are
    the numbers the stock per-vehicle calls would compute. Rows are the roads' rows one road
    after the other; ``frames[k]`` is road k's own view (``Frame``).
    """

    def __init__(self, states: list) -> None:
        self.states = states
        if len(states) == 1:
            n = len(states[0].vehicles)
            self.offsets, self.road_of = np.array([0, n], dtype=np.intp), np.zeros(n, dtype=np.intp)
        else:
            sizes = [len(state.vehicles) for state in states]
            self.offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.intp)
            self.road_of = np.repeat(np.arange(len(states)), sizes)
        join = (lambda name: getattr(states[0], name)) if len(states) == 1 else (
            lambda name: np.concatenate([getattr(state, name) for state in states]))
        for name in ("heading", "speed", "position", "lane", "is_idm", "crashed", "delta", "timer", "lane_change",
                     "has_route", "target_speed", "controlled"):
            setattr(self, name, join(name))
        self.direction = np.empty((len(self.heading), 2))
        self.direction[:, 0], self.direction[:, 1] = np.cos(self.heading), np.sin(self.heading)
        self.velocity = self.speed[:, None] * self.direction
        self.lanes = states[0].lanes
        start_x, start_y, _, self.lane_heading = states[0].geometry
        self.s, self.lateral = kernels.axis_lane_coordinates(  # (vehicle, lane) tables
            self.position[:, :1], self.position[:, 1:], start_x[None, :], start_y[None, :])
        self.ratio = self._free_ratios()
        self.frames = [Frame(self, k) for k in range(len(states))]
        self._index = None
        self._own = None
        self.asked: set = set()  # rows whose MOBIL answers idm.mobil_decisions computed, and
        self.plans: dict = {}  # their reachable side lanes with the answers

    def _free_ratios(self) -> np.ndarray:
        """``_free_ratio`` of every vehicle; in numpy when all lanes share one speed limit."""
        limit = self.states[0].shared_speed_limit
        if limit is None:
            return np.array([_free_ratio(v, scalar_clip) for state in self.states for v in state.vehicles], dtype=float)
        speed = self.speed
        clipped = self.target_speed.clip(0, limit)
        return np.where(0 > speed, 0.0, speed) / np.abs(kernels.not_zero(clipped))

    def targets(self) -> np.ndarray:
        """Every row's target lane column now (``frame.decide`` changes them during act())."""
        return np.concatenate([state.target for state in self.states])

    def vehicle(self, row: int):
        k = int(self.road_of[row])
        return self.states[k].vehicles[row - self.offsets[k]]

    def neighbours(self, columns: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``FastRoad.neighbour_vehicles(v, lane)`` as rows (-1 for None) for the vehicles at
        ``rows``, each on the lane at the same place of ``columns``: (fronts, rears)."""
        if self._index is None:
            self._index = LaneIndex(self)
        return self._index.neighbours(columns, rows)

    def neighbours_and_own(self, columns: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``neighbours(columns, rows)``, asked in one pass with every row's own lane, whose
        answers ``own_neighbours`` then gives without another (no act() changes a lane)."""
        n = len(self.lane)
        fronts, rears = self.neighbours(np.concatenate([self.lane, columns]), np.concatenate([np.arange(n), rows]))
        self._own = fronts[:n], rears[:n]
        return fronts[n:], rears[n:]

    def own_neighbours(self) -> tuple[np.ndarray, np.ndarray]:
        """``neighbours`` of every row on its own lane: (fronts, rears)."""
        if self._own is None:
            self._own = self.neighbours(self.lane, np.arange(len(self.lane)))
        return self._own


class LaneIndex:
    """Every (road, lane) table of a ``BatchFrame`` in one sorted array, for neighbour queries
    on all lanes of all roads at once.

    An entry is a vehicle on a lane (``on_lane``'s own comparisons, margin 1), keyed by
    (road, lane, rank of its s) in one integer: the ranks come from ``np.unique`` of every s
    of the frame, which ties -0.0 with 0.0 as Python's comparisons do, so the order is the
    stock (s, road order) sort of each lane table. A frame with a NaN coordinate keeps the
    lane tables one at a time (``Frame.fronts`` / ``rears``).
    """

    def __init__(self, batch: BatchFrame) -> None:
        self.batch = batch
        s = batch.s
        self.nan = bool(np.isnan(s).any())
        if self.nan:
            return
        n_lanes = len(batch.lanes)
        on = on_lanes(batch.states[0].bounds, s, batch.lateral)
        unique, rank = np.unique(s, return_inverse=True)
        self.span = len(unique) + 1
        group = batch.road_of[:, None] * n_lanes + np.arange(n_lanes)[None, :]
        self.key = group * self.span + rank.reshape(s.shape)
        rows, columns = np.nonzero(on)
        keys = self.key[rows, columns]
        order = np.lexsort((rows, keys))
        self.sorted_keys, self.on = keys[order], rows[order]
        self.n_lanes = n_lanes

    def neighbours(self, columns: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.nan:
            return self._one_lane_at_a_time(columns, rows)
        keys, on, m = self.sorted_keys, self.on, len(self.on)
        if m == 0:
            return np.full(len(rows), -1), np.full(len(rows), -1)
        group = self.batch.road_of[rows] * self.n_lanes + columns
        start = keys.searchsorted(self.key[rows, columns], side="left")
        begin = keys.searchsorted(group * self.span, side="left")
        end = keys.searchsorted((group + 1) * self.span, side="left")
        # front: the smallest s >= the vehicle's, the last of equal ones, skipping the vehicle
        itself = (start < end) & (on[np.minimum(start, m - 1)] == rows)
        j = start + itself
        last = keys.searchsorted(keys[np.minimum(j, m - 1)], side="right") - 1
        front = np.where(on[last] != rows, on[last], on[np.maximum(last - 1, 0)])
        front = np.where(j < end, front, -1)
        # rear: the largest s below the vehicle's, the first of equal ones
        first = keys.searchsorted(keys[np.maximum(start - 1, 0)], side="left")
        rear = np.where(start > begin, on[first], -1)
        return front, rear

    def _one_lane_at_a_time(self, columns, rows):
        batch = self.batch
        front, rear = np.empty(len(rows), dtype=np.intp), np.empty(len(rows), dtype=np.intp)
        for k, frame in enumerate(batch.frames):
            base = batch.offsets[k]
            for c in np.unique(columns).tolist():
                at = np.flatnonzero((columns == c) & (batch.road_of[rows] == k))
                if len(at):
                    f, r = frame.fronts(c, rows[at] - base), frame.rears(c, rows[at] - base)
                    front[at] = np.where(f >= 0, f + base, -1)
                    rear[at] = np.where(r >= 0, r + base, -1)
        return front, rear


class Frame:
    """One road's view of a ``BatchFrame``: its rows of every array (no copies), and its lane
    tables for the neighbour questions asked one vehicle at a time (``FastRoad.neighbour_vehicles``)."""

    def __init__(self, batch: BatchFrame | None = None, k: int = 0, road=None) -> None:
        if batch is None:  # one road alone
            batch = BatchFrame([road._state])
        lo, hi = batch.offsets[k], batch.offsets[k + 1]
        self.batch, self.offset = batch, lo
        state = self.state = batch.states[k]
        self.row_of = state.row_of
        self.lanes, self.column = state.lanes, state.column
        self.position, self.s, self.lateral = batch.position[lo:hi], batch.s[lo:hi], batch.lateral[lo:hi]
        self._tables: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._s_rows = None

    @property
    def s_rows(self) -> list:
        if self._s_rows is None:
            self._s_rows = self.s.tolist()
        return self._s_rows

    def table(self, column: int) -> tuple[np.ndarray, np.ndarray]:
        """The lane's on-lane vehicles as (s, row), sorted by (s, row): ``_lane_table``."""
        table = self._tables.get(column)
        if table is None:
            bounds = tuple(b[column:column + 1] for b in self.state.bounds)
            rows = on_lane_sorted(bounds, self.s[:, column], self.lateral[:, column])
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
        start = s_sorted.searchsorted(s, side="left")
        itself = np.zeros(len(rows), dtype=bool)
        inside = start < m
        itself[inside] = on[start[inside]] == rows[inside]
        j = start + itself
        found = j < m
        last = s_sorted.searchsorted(s_sorted[np.minimum(j, m - 1)], side="right") - 1
        front = np.where(on[last] != rows, on[last], on[np.maximum(last - 1, 0)])
        return np.where(found, front, -1)

    def rears(self, column: int, rows: np.ndarray) -> np.ndarray:
        """``FastRoad.neighbour_vehicles(v, lane)[1]`` as a row (-1 for None) for the vehicles at
        ``rows``: the largest s below the vehicle's, the *first* of equal ones (the vehicle
        itself, at its own s, is never below it)."""
        s_sorted, on = self.table(column)
        if len(on) == 0:
            return np.full(len(rows), -1)
        start = s_sorted.searchsorted(self.s[rows, column], side="left")
        first = s_sorted.searchsorted(s_sorted[np.maximum(start - 1, 0)], side="left")
        return np.where(start > 0, on[first], -1)


def decide(road, frame: Frame) -> None:
    """The sequential part of a frame's act(), in road order: the other vehicles' own act(),
    and for each IDM vehicle ``follow_road`` and ``change_lane_policy`` where they can
    change anything (``follow_road`` only past its lane's end; ``change_lane_policy``
    only during a lane change or when its timer is due, as ``utils.do_every``). During a
    lane change the call only checks for an abort, which needs another vehicle heading for
    the same lane from another one: the state's arrays hold every target lane as set so far
    this frame (the other vehicles' rows are refreshed after their act), so a change with no
    such vehicle is not called. A vehicle that is skipped would have changed nothing, so the
    others see the stock sequence."""
    state = frame.state
    vehicles, column = state.vehicles, state.column
    delay = FastIDMVehicle.LANE_CHANGE_DELAY
    live = state.is_idm & ~state.crashed
    rows = np.arange(len(vehicles))
    follow = live & (frame.s[rows, state.target] > state.lane_end[state.target])
    due = live & state.lane_change & ((state.lane != state.target) | (delay < state.timer))
    for row in (follow | due | ~state.is_idm).nonzero()[0].tolist():
        v = vehicles[row]
        if not state.is_idm[row]:
            if state.controlled[row]:
                v.follow_road()  # ControlledVehicle.act(None)'s first line; its control runs in idm.act
            else:
                v.act()
            state.target[row] = column[getattr(v, "target_lane_index", v.lane_index)]
            continue
        if follow[row]:
            v.follow_road()
        if not v.enable_lane_change:
            continue
        target = state.target[row]
        if state.lane[row] != target:
            others = (state.target == target) & (state.lane != target) & state.is_controlled
            others[row] = False
            if others.any():
                v.change_lane_policy()
        elif delay < v.timer:
            asked = frame.offset + row
            if asked not in frame.batch.asked:
                v.change_lane_policy()
                continue
            # change_lane_policy's timer branch with the frame's MOBIL answers: the timer
            # restarts, and each reachable side lane MOBIL recommends becomes the target
            state.timer[row] = 0
            for side, recommended in frame.batch.plans.get(asked, ()):
                if recommended:
                    state.target[row] = side


STEP_ARRAYS = ("steer", "acc", "speed", "heading", "half_length", "position", "max_speed", "min_speed", "is_idm",
               "crashed", "has_impact", "impact", "lane")
"""The RoadState arrays ``step_kernels`` reads and writes."""


@FRAME_ERRORS
def step(road, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``Vehicle.step`` (with ``IDMVehicle``'s timer and ``clip_actions``) for every vehicle
    of the road's ``RoadState``, then the closest lanes; the other vehicles' rows are
    written back to them. Returns the positions and speeds for the collision broad phase."""
    state = road._state
    step_begin(state, dt)
    step_kernels(state, dt, state.geometry)
    return step_end(state, dt)


def step_begin(state, dt: float) -> None:
    """The IDM timers, and ``clip_actions`` of the vehicles that keep their own attributes."""
    state.timer[state.is_idm] += dt
    for row in state.plain_rows:
        v = state.vehicles[row]
        v.clip_actions()
        state.steer[row] = v.action["steering"]
        state.acc[row] = v.action["acceleration"]


def step_kernels(x, dt: float, geometry: tuple) -> None:
    """The element-wise part of ``Vehicle.step`` on ``STEP_ARRAYS`` (a RoadState, or several
    concatenated), in place: the IDM vehicles' ``clip_actions`` (a crashed vehicle steers 0
    and brakes by its speed; ``min``/``max`` against the speed bounds keep the action unless
    the bound is beyond it), the bicycle model, impacts, and the closest lanes (``geometry``:
    the lanes' ``RoadState.geometry``)."""
    idm, speed = x.is_idm, x.speed
    crashed = idm & x.crashed
    x.steer[crashed] = 0.0
    x.acc[crashed] = -1.0 * speed[crashed]
    above = 1.0 * (x.max_speed - speed)
    below = 1.0 * (x.min_speed - speed)
    fast, slow = speed > x.max_speed, speed < x.min_speed
    acc = x.acc
    acc[:] = np.where(idm & fast & (above < acc), above, acc)
    acc[:] = np.where(idm & ~fast & slow & (below > acc), below, acc)
    dx, dy, heading = kernels.bicycle_steps(x.steer, x.heading, speed, x.half_length, dt)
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
    x.lane[:] = kernels.closest_axis_lanes(position[:, 0], position[:, 1], heading, geometry)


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
