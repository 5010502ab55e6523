"""The landing platform carried by the UGV: a coloured box with a square top."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PlatformConfig:
    """Size and look of the deck (the paper's simulated platform: 1.0 x 1.0 m red box, 0.497 m up)."""

    size_m: float = 1.0
    height_m: float = 0.5
    color_bgr: tuple[int, int, int] = (30, 30, 200)
    border_m: float = 0.0                  # a frame of another colour around the red top (a landing pad's edge)
    border_bgr: tuple[int, int, int] = (225, 225, 225)
    # Two AprilTag 36h11 tags on a white panel on the top (companion.core.markers reads them): sizes of the
    # black border's outer edge and centres (forward, right) from the top's centre, in the deck's frame.
    markers: bool = False
    marker_large_id: int = 0
    marker_large_size_m: float = 0.30
    marker_large_centre_m: tuple[float, float] = (0.0, 0.24)
    marker_small_id: int = 1
    marker_small_size_m: float = 0.10
    marker_small_centre_m: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class PlatformPose:
    """Where the deck is: centre of its top face in world NED, and its heading."""

    north: float
    east: float
    yaw: float
    height_m: float = 0.5

    @property
    def p_world_top(self) -> np.ndarray:
        return np.array([self.north, self.east, -self.height_m])

    def corners_world(self, size_m: float) -> np.ndarray:
        """4x3 array of the top face's corners in world NED, counter-clockwise seen from above."""
        h = size_m / 2.0
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        pts = []
        for fwd, right in ((h, h), (h, -h), (-h, -h), (-h, h)):
            pts.append([self.north + c * fwd - s * right, self.east + s * fwd + c * right, -self.height_m])
        return np.array(pts)

    def contains(self, north: float, east: float, size_m: float, margin_m: float = 0.0) -> bool:
        """Is the world point (north, east) above the deck's footprint (shrunk by margin)?"""
        dn, de = north - self.north, east - self.east
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        fwd, right = c * dn + s * de, -s * dn + c * de
        h = size_m / 2.0 - margin_m
        return abs(fwd) <= h and abs(right) <= h
