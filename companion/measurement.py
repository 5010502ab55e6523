"""A detection and the telemetry of its frame's time -> the platform relative to the UAV.

Section 3.2: Z from the height above the deck, eq. 3 (inverse pinhole), eq. 5
(camera -> body); then level and world frames with the attitude and local
position of the frame's timestamp (eq. 8). The paper discards frames tilted
beyond a threshold; the default compensates roll and pitch instead. A
platform cut by the image border has a biased centroid: the default does not
measure from it (it still counts as seen).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.geometry import Geometry, level_to_world, tilt_rad


@dataclass(frozen=True)
class MeasurementConfig:
    compensate_tilt: bool = True
    max_tilt_rad: float = math.radians(30.0)   # frames tilted more are discarded
    use_clipped: bool = False                  # measure from a platform cut by the image border


@dataclass(frozen=True)
class Measurement:
    t: float
    p_level: tuple[float, float, float]        # platform centre relative to the body origin (fwd, right, down)
    p_world: tuple[float, float] | None        # platform centre in world (north, east); None without a local position


def measure(config: MeasurementConfig, geometry: Geometry, t: float, centroid_px: tuple[float, float],
            clipped: bool, height_m: float, roll: float, pitch: float, yaw: float,
            p_uav_world: tuple[float, float, float] | None) -> Measurement | None:
    if clipped and not config.use_clipped:
        return None
    if tilt_rad(roll, pitch) > config.max_tilt_rad:
        return None
    try:
        p_level = geometry.platform_level(centroid_px, height_m, roll, pitch, config.compensate_tilt)
    except ValueError:
        return None
    p_world = None
    if p_uav_world is not None:
        d = level_to_world(p_level, yaw)
        p_world = (p_uav_world[0] + d[0], p_uav_world[1] + d[1])
    return Measurement(t, tuple(float(v) for v in p_level), p_world)


def horizontal_error(p_level: np.ndarray | tuple) -> float:
    """Eq. 6: distance in the horizontal plane."""
    return math.hypot(p_level[0], p_level[1])
