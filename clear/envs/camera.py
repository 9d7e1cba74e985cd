"""The ego's RGB "camera": a top-down view around the ego drawn with highway-env's road graphics.

The view is world-aligned (the main road runs left to right) with the ego placed left of centre so the
image shows more road ahead than behind. Only lanes that intersect the view are drawn: highway-env's
own ``RoadGraphics.display`` draws every lane of the network, which costs more than the simulation on
long routes. Rendering is headless (pygame's dummy video driver).
"""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
# SDL's video init otherwise installs C handlers that turn SIGINT/SIGTERM into a quit event nobody reads:
# a simulator process that had rendered once then outlived `ray stop`, a preemption or Pool.terminate()
# (a CI run hung 10 minutes joining one).
os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")

import numpy as np  # noqa: E402
import pygame  # noqa: E402
from highway_env.road.graphics import LaneGraphics, RoadGraphics, WorldSurface  # noqa: E402
from highway_env.road.road import Road  # noqa: E402
from highway_env.vehicle.kinematics import Vehicle  # noqa: E402

from clear.envs.controller import ego_to_world  # noqa: E402

EGO_COLOR = (50, 200, 0)
WAYPOINT_COLORS = {"plan": (255, 80, 80), "base": (255, 220, 0)}


class BevCamera:
    def __init__(self, width: int, height: int, pixels_per_metre: float, ego_at: float = 0.3):
        pygame.display.init()
        self.width, self.height = width, height
        self.surface = WorldSurface((width, height), 0, pygame.Surface((width, height)))
        self.surface.scaling = pixels_per_metre
        self.surface.centering_position = [ego_at, 0.5]

    def _visible(self, lane, x0: float, x1: float, y0: float, y1: float) -> bool:
        (ax, ay), (bx, by) = lane.position(0, 0), lane.position(lane.length, 0)
        margin = 6.0
        return not (
            max(ax, bx) < x0 - margin
            or min(ax, bx) > x1 + margin
            or max(ay, by) < y0 - margin
            or min(ay, by) > y1 + margin
        )

    def render(self, road: Road, ego: Vehicle, simulation_frequency: int) -> np.ndarray:
        """An H x W x 3 uint8 image of the scene around ``ego``."""
        surface = self.surface
        surface.move_display_window_to(ego.position)
        x0, y0 = surface.origin
        x1, y1 = x0 + self.width / surface.scaling, y0 + self.height / surface.scaling
        surface.fill(surface.GREY)
        for tos in road.network.graph.values():
            for lanes in tos.values():
                for lane in lanes:
                    if self._visible(lane, x0, x1, y0, y1):
                        LaneGraphics.display(lane, surface)
        RoadGraphics.display_traffic(road, surface, simulation_frequency=simulation_frequency, offscreen=True)
        return np.ascontiguousarray(pygame.surfarray.array3d(surface).transpose(1, 0, 2))

    def draw_waypoints(
        self, image: np.ndarray, ego: Vehicle, waypoints_ego: np.ndarray, color: tuple[int, int, int], radius: int = 1
    ) -> np.ndarray:
        """Mark ego-frame waypoints (x forward, y left) on a rendered image (a copy is returned)."""
        out = image.copy()
        world = ego_to_world(np.asarray(waypoints_ego, dtype=float), ego.position, ego.heading)
        for wx, wy in world:
            px, py = self.surface.pos2pix(wx, wy)
            out[max(py - radius, 0) : py + radius + 1, max(px - radius, 0) : px + radius + 1] = color
        return out
