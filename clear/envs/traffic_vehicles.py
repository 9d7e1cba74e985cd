"""The vehicles of the traffic: background IDM/MOBIL drivers and the scripted scenario actors.

``NpcVehicle`` is background traffic with a route-local lane lookup and lane-end awareness;
``CutInVehicle`` and ``HardBrakeVehicle`` act out the cut-in and hard-brake events of ``RouteSpec``.
``TrafficManager`` (clear.envs.scenarios) spawns and recycles them.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from clear.envs.idm import idm_stop_acceleration
from clear.envs.roads import RouteGeometry


class NonReversing(Vehicle):
    """Mixin: highway-env lets a braking vehicle's speed go negative (it reverses); ours stop instead.

    It derives from ``Vehicle`` so ``super().step`` is typed; listed before a highway-env vehicle class
    (``class V(NonReversing, IDMVehicle)``) it still runs first and defers to that class's ``step``.
    """

    speed: float

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0:
            self.speed = 0.0


class NpcVehicle(NonReversing, IDMVehicle):
    """IDM + MOBIL traffic with a route-local lane lookup and lane-end awareness (lane drops, ramps)."""

    # LB2.0 splits actors by role: "scenario" actors (scripted events, the crossing stream) are left
    # out of the background-traffic speed that the minimum-speed infraction compares the ego with.
    role = "background"
    lane_index: LaneIndex
    target_lane_index: LaneIndex

    def __init__(
        self,
        road: Road,
        position,
        geometry: RouteGeometry,
        heading: float = 0.0,
        speed: float = 0.0,
        target_speed: float | None = None,
        enable_lane_change: bool = True,
    ):
        self.geometry = geometry
        super().__init__(
            road,
            np.array(position, dtype=float),
            heading,
            speed,
            target_speed=target_speed,
            enable_lane_change=enable_lane_change,
        )

    def on_state_update(self) -> None:
        candidates = self.geometry.lanes_near(self.lane_index) if getattr(self, "lane_index", None) else None
        if candidates is None:
            self.lane_index = self.road.network.get_closest_lane_index(self.position, self.heading)
        else:
            net = self.road.network
            self.lane_index = min(
                candidates, key=lambda i: net.get_lane(i).distance_with_heading(self.position, self.heading)
            )
        self.lane = self.road.network.get_lane(self.lane_index)

    def _distance_to_lane_end(self) -> float | None:
        """Metres to the end of the current lane when it does not continue onto a next edge."""
        _from, _to, lane_id = self.lane_index
        successors = self.road.network.graph.get(_to, {})
        if not successors:  # end of the network: the window recycles the vehicle before it gets there
            return None
        # Lane ids carry over between main-road edges; the deceleration lane continues onto the exit.
        if "exit" in successors or any(len(lanes) > lane_id for lanes in successors.values()):
            return None
        s, _ = self.lane.local_coordinates(self.position)
        return self.lane.length - s

    def act(self, action=None) -> None:
        super().act(action)
        if self.crashed:
            return
        remaining = self._distance_to_lane_end()
        if remaining is None:
            return
        _from, _to, lane_id = self.lane_index
        if remaining < 160 and lane_id > 0 and self.target_lane_index == self.lane_index:
            left = (_from, _to, lane_id - 1)
            if self._safe_to_enter(left):
                self.target_lane_index = left
        if self.target_lane_index == self.lane_index:  # still stuck in the ending lane: stop at its end
            self.action["acceleration"] = min(
                self.action["acceleration"], idm_stop_acceleration(self.speed, remaining - 3)
            )

    def _safe_to_enter(self, lane_index: LaneIndex) -> bool:
        front, rear = self.road.neighbour_vehicles(self, lane_index)
        if front is not None and self.lane_distance_to(front) < 6 + 0.5 * self.speed:
            return False
        if rear is not None:
            gap = -self.lane_distance_to(rear)
            if gap < 6 + 0.5 * rear.speed:
                return False
            braking = self.acceleration(ego_vehicle=rear, front_vehicle=self)
            if braking < -4.0:
                return False
        return True


class ScriptedVehicle(NpcVehicle):
    """A scenario actor that keeps its lane and reacts to the ego once it comes within ``trigger_gap``."""

    def __init__(self, *args, ego: Vehicle, trigger_gap, **kwargs):
        super().__init__(*args, **kwargs)
        self.enable_lane_change = False  # what IDMVehicle(enable_lane_change=False) would have set
        self.ego = ego
        self.trigger_gap = trigger_gap


class CutInVehicle(ScriptedVehicle):
    """Drives in the lane next to the ego and cuts into the ego's lane when just ahead of it."""

    def __init__(self, *args, trigger_gap: tuple[float, float] = (10.0, 20.0), **kwargs):
        super().__init__(*args, trigger_gap=trigger_gap, **kwargs)
        self.triggered = False

    def act(self, action=None) -> None:
        if not self.triggered:
            # Pace the ego slightly slower so it closes in, and cut in only when the speed
            # difference leaves a careful driver time to react (a fair scenario, not a trap).
            self.target_speed = 0.9 * max(self.ego.speed, 8.0)
            gap = self.position[0] - self.ego.position[0]
            ego_lane = self.ego.lane_index
            same_edge = ego_lane[:2] == self.lane_index[:2]
            fair = self.ego.speed - self.speed < 4.0
            beside = abs(ego_lane[2] - self.lane_index[2]) == 1
            if same_edge and fair and beside and self.trigger_gap[0] < gap < self.trigger_gap[1]:
                self.target_lane_index = ego_lane
                self.triggered = True
        super().act(action)


class HardBrakeVehicle(ScriptedVehicle):
    """A lead vehicle that brakes hard to a stop when the ego follows closely, waits, then drives on."""

    BRAKE = 7.0  # m/s^2
    WAIT = 2.0  # s standing still

    def __init__(self, *args, trigger_gap: float = 30.0, **kwargs):
        super().__init__(*args, trigger_gap=trigger_gap, **kwargs)
        self.phase = "cruise"
        self.stopped_for = 0.0

    def act(self, action=None) -> None:
        super().act(action)
        gap = self.position[0] - self.ego.position[0]
        if self.phase == "cruise" and self.ego.lane_index == self.lane_index and 0 < gap < self.trigger_gap:
            self.phase = "brake"
        if self.phase == "brake":
            self.action["acceleration"] = -self.BRAKE
            if self.speed <= 0.05:
                self.phase = "wait"
        if self.phase == "wait":
            self.action["acceleration"] = -self.speed
            if self.stopped_for >= self.WAIT:
                self.phase = "resume"

    def step(self, dt: float) -> None:
        if self.phase == "wait":
            self.stopped_for += dt
        super().step(dt)
