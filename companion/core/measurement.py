"""A detection and the telemetry of its frame's time -> the platform relative to the UAV.

Section 3.2: Z from the height above the deck, eq. 3 (inverse pinhole), eq. 5
(camera -> body); then level and world frames with the attitude and local
position of the frame's timestamp (eq. 8). The paper discards frames tilted
beyond a threshold; the default compensates roll and pitch instead. A
platform cut by the image border has a biased centroid (the centre of what is
visible): the default rebuilds the true centre from the deck corners that are
still in view and the deck's known size, and measures nothing from a clipped
platform when no corner is visible (it still counts as seen).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.detection import Detection
from companion.core.geometry import Geometry, level_to_world, tilt_rad


@dataclass(frozen=True)
class MeasurementConfig:
    compensate_tilt: bool = True
    max_tilt_rad: float = math.radians(30.0)   # frames tilted more are discarded
    use_clipped: bool = False                  # measure from the visible part's centroid of a clipped platform
    rebuild_clipped: bool = True               # rebuild a clipped platform's centre from its visible corners
    corner_margin_px: float = 4.0              # a polygon vertex this close to the border is a cut, not a corner
    corner_angle_tol_rad: float = math.radians(20.0)   # a deck corner is square within this


@dataclass(frozen=True)
class Measurement:
    t: float
    p_level: tuple[float, float, float]        # platform centre relative to the body origin (fwd, right, down)
    p_world: tuple[float, float] | None        # platform centre in world (north, east); None without a local position


def measure(config: MeasurementConfig, geometry: Geometry, t: float, detection: Detection, size_m: float,
            height_m: float, roll: float, pitch: float, yaw: float,
            p_uav_world: tuple[float, float, float] | None) -> Measurement | None:
    if tilt_rad(roll, pitch) > config.max_tilt_rad:
        return None
    try:
        p_level = None
        if detection.clipped and config.rebuild_clipped:
            p_level = _rebuild_centre(config, geometry, detection.visible_px, size_m, height_m, roll, pitch)
        if p_level is None:
            if detection.clipped and not config.use_clipped:
                return None
            p_level = geometry.platform_level(detection.centroid_px, height_m, roll, pitch, config.compensate_tilt)
    except ValueError:
        return None
    p_world = None
    if p_uav_world is not None:
        d = level_to_world(p_level, yaw)
        p_world = (p_uav_world[0] + d[0], p_uav_world[1] + d[1])
    return Measurement(t, tuple(float(v) for v in p_level), p_world)


def _rebuild_centre(config: MeasurementConfig, geometry: Geometry, visible_px, size_m: float, height_m: float,
                    roll: float, pitch: float) -> np.ndarray | None:
    """The deck centre from the corners of its visible part (level frame), or None without one.

    Each vertex of the visible outline that is clear of the image border and
    square in the deck plane is a deck corner; its two sides point along the
    deck's edges, so the centre lies half a side along each of them.
    """
    n = len(visible_px)
    if n < 3:
        return None
    w, h, margin = geometry.camera.width, geometry.camera.height, config.corner_margin_px
    pts = [geometry.platform_level(uv, height_m, roll, pitch, config.compensate_tilt)[:2] for uv in visible_px]
    centres = []
    for i, (u, v) in enumerate(visible_px):
        if not (margin <= u <= w - 1 - margin and margin <= v <= h - 1 - margin):
            continue
        a, b = pts[i - 1] - pts[i], pts[(i + 1) % n] - pts[i]
        la, lb = np.linalg.norm(a), np.linalg.norm(b)
        if la < 1e-6 or lb < 1e-6:
            continue
        a, b = a / la, b / lb
        if abs(math.acos(max(-1.0, min(1.0, float(a @ b)))) - math.pi / 2) > config.corner_angle_tol_rad:
            continue
        centres.append(pts[i] + (a + b) * size_m / 2.0)
    if not centres:
        return None
    c = np.mean(centres, axis=0)
    return np.array([c[0], c[1], height_m])


def horizontal_error(p_level: np.ndarray | tuple) -> float:
    """Eq. 6: distance in the horizontal plane."""
    return math.hypot(p_level[0], p_level[1])
