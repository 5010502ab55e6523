"""Rotations between the simulator's frames.

World is local NED (x north, y east, z down, origin on the ground at the UGV's
start). Body is FRD. Attitude is ZYX Euler (yaw, then pitch, then roll), as
MAVLink's ATTITUDE message reports it.
"""
from __future__ import annotations

import math

import numpy as np


def rot_world_body(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R such that v_world = R @ v_body (ZYX Euler, radians)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def rot_world_level(yaw: float) -> np.ndarray:
    """R such that v_world = R @ v_level, where level is body with roll and pitch removed."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])


def level_to_world_xy(fwd: float, right: float, yaw: float) -> tuple[float, float]:
    """Rotate a horizontal level-frame vector into world north/east."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    return cy * fwd - sy * right, sy * fwd + cy * right


def world_to_level_xy(north: float, east: float, yaw: float) -> tuple[float, float]:
    """Rotate a horizontal world vector into level-frame forward/right."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    return cy * north + sy * east, -sy * north + cy * east


def wrap_pi(angle: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


# Camera frame: x right in the image, y down in the image, z along the optical
# axis. Looking straight down with the image top towards the nose, that is
# x_cam = body right, y_cam = body backward, z_cam = body down.
R_BODY_CAM_DOWN = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
