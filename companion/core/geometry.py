"""From a pixel to the platform's position relative to the UAV (paper section 3.2, eqs. 1-3, 5, 8).

Frames: camera (x right in the image, y down in the image, z along the
optical axis), body FRD, level (body with roll and pitch removed: forward,
right, down) and world (local NED, as LOCAL_POSITION_NED). The paper's UAV
x/y axes are forward/right.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics, distortion and mounting of the downward camera.

    K and the distortion coefficients are OpenCV's (as its calibration files
    store them); without a calibration, K follows from the horizontal field of
    view with cx = width / 2, cy = height / 2 (the pixel-centre convention of
    OpenCV: integer (u, v) is the centre of pixel img[v, u]).
    """

    width: int = 640
    height: int = 480
    hfov_rad: float = math.radians(100.0)
    K: tuple[float, ...] | None = None                  # row-major 3x3; None: from hfov
    dist: tuple[float, ...] = ()                        # k1, k2, p1, p2[, k3...]; empty: none
    mount_body_m: tuple[float, float, float] = (0.15, 0.0, 0.0)
    # Rotation camera -> body, row-major. Default: looking straight down with
    # the image top towards the nose (x_cam = right, y_cam = backward, z_cam = down).
    R_body_cam: tuple[float, ...] = (0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera width/height must be > 0, got {self.width}x{self.height}")
        if not 0.0 < self.hfov_rad < math.pi:
            raise ValueError(f"camera hfov must be between 0 and 180 deg, got {math.degrees(self.hfov_rad):g}")
        if self.K is not None and len(self.K) != 9:
            raise ValueError(f"camera K must have 9 entries (row-major 3x3), got {len(self.K)}")
        if len(self.R_body_cam) != 9:
            raise ValueError(f"camera R_body_cam must have 9 entries, got {len(self.R_body_cam)}")

    def matrix(self) -> np.ndarray:
        if self.K is not None:
            return np.array(self.K, dtype=float).reshape(3, 3)
        f = (self.width / 2.0) / math.tan(self.hfov_rad / 2.0)
        return np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]])

    def lens(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, distortion coefficients) as OpenCV takes them, e.g. for the detector's lens-aware fit."""
        return self.matrix(), np.array(self.dist, dtype=float)

    def rotation_body_cam(self) -> np.ndarray:
        return np.array(self.R_body_cam, dtype=float).reshape(3, 3)


class Geometry:
    """Back-projection of detections with one camera model (matrices computed once)."""

    def __init__(self, camera: CameraModel):
        self.camera = camera
        self.K = camera.matrix()
        self.K_inv = np.linalg.inv(self.K)
        self.dist = np.array(camera.dist, dtype=float) if camera.dist else None
        self.R_bc = camera.rotation_body_cam()
        self.t_bc = np.array(camera.mount_body_m, dtype=float)

    def normalized(self, uv: tuple[float, float]) -> np.ndarray:
        """Pixel -> normalized camera ray (x/z, y/z, 1), undistorted (the paper assumes this, section 3.2)."""
        if self.dist is not None:
            pts = cv2.undistortPoints(np.array([[uv]], dtype=float), self.K, self.dist)
            return np.array([pts[0, 0, 0], pts[0, 0, 1], 1.0])
        return self.K_inv @ np.array([uv[0], uv[1], 1.0])

    def camera_point(self, uv: tuple[float, float], Z: float) -> np.ndarray:
        """Eq. 3: the point at depth Z along the optical axis that images at uv (camera frame)."""
        return Z * self.normalized(uv)

    def platform_level(self, uv: tuple[float, float], height_m: float, roll: float, pitch: float,
                       compensate_tilt: bool) -> np.ndarray:
        """Platform centre relative to the body origin, level frame (fwd, right, down).

        height_m is the vertical distance from the body origin down to the deck
        top. With compensate_tilt the camera ray is rotated by the frame's roll
        and pitch and intersected with the horizontal deck plane; without it,
        the paper's route: eq. 3 with Z = height, then eq. 5 (camera -> body),
        taking body as level (the paper discards tilted frames instead).
        """
        if not compensate_tilt:
            p_cam = self.camera_point(uv, height_m - self.t_bc[2])
            return self.R_bc @ p_cam + self.t_bc                      # eq. 5
        R_lb = rot_level_body(roll, pitch)
        ray_level = R_lb @ (self.R_bc @ self.normalized(uv))
        cam_level = R_lb @ self.t_bc
        if ray_level[2] <= 1e-6:
            raise ValueError("the pixel's ray does not point down: cannot meet the deck")
        s = (height_m - cam_level[2]) / ray_level[2]
        return cam_level + s * ray_level

    def height_of(self, p_cam: tuple[float, float, float], roll: float, pitch: float) -> float:
        """The height above the deck of the body origin, from the deck centre's position in the camera frame
        (from its tags) and the attitude: the level frame's down component of the deck centre."""
        return float((rot_level_body(roll, pitch) @ (self.R_bc @ np.asarray(p_cam, float) + self.t_bc))[2])

    def heading_of(self, centre_px: tuple[float, float], ahead_px: tuple[float, float], height_m: float,
                   roll: float, pitch: float) -> float:
        """The deck's heading relative to the UAV's (level frame, positive to the right) from the pixels of its
        centre and of a point ahead of it on the deck top."""
        a = self.platform_level(centre_px, height_m, roll, pitch, compensate_tilt=True)
        b = self.platform_level(ahead_px, height_m, roll, pitch, compensate_tilt=True)
        return math.atan2(b[1] - a[1], b[0] - a[0])

    def beam_pixel(self, height_m: float) -> tuple[float, float]:
        """Where the body-down axis (the rangefinder's beam) meets the deck plane, in pixels (level flight)."""
        p_cam = self.R_bc.T @ (np.array([0.0, 0.0, height_m]) - self.t_bc)
        uvw = self.K @ p_cam
        return uvw[0] / uvw[2], uvw[1] / uvw[2]

    def expected_area_px(self, height_m: float, size_m: float) -> float:
        """Image area of a level square deck of side size_m seen from height_m above it."""
        Z = height_m - self.t_bc[2]
        f = self.K[0, 0] * self.K[1, 1]
        return f * (size_m / Z) ** 2 if Z > 0 else math.inf


def rot_level_body(roll: float, pitch: float) -> np.ndarray:
    """R such that v_level = R @ v_body (pitch then roll of ZYX Euler, yaw removed)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    return np.array([[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]])


def level_to_world(p_level: np.ndarray, yaw: float) -> np.ndarray:
    """Rotate a level-frame vector into world NED (eq. 8 without the translation)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * p_level[0] - s * p_level[1], s * p_level[0] + c * p_level[1], p_level[2]])


def world_to_level(v_world: np.ndarray, yaw: float) -> np.ndarray:
    """Rotate a world NED vector into the level frame (eq. 9 without the translation)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * v_world[0] + s * v_world[1], -s * v_world[0] + c * v_world[1], v_world[2]])


def tilt_rad(roll: float, pitch: float) -> float:
    """Angle between the body's down axis and the vertical."""
    return math.acos(max(-1.0, min(1.0, math.cos(roll) * math.cos(pitch))))


def whole_deck_fits_below_m(camera: CameraModel, deck_size_m: float, yaw_rel_rad: float,
                            offset_level_m: tuple[float, float] = (0.0, 0.0), roll: float = 0.0, pitch: float = 0.0,
                            h_max_m: float = 20.0) -> float:
    """The height above the deck top below which the whole deck no longer fits in the image (section
    3.3.1's "while the whole platform is in view"): the deck turned by yaw_rel_rad from the UAV's heading,
    its centre offset_level_m (forward, right) from the UAV's, the UAV at roll and pitch. From the
    intrinsics, the mounting (its offset moves the deck off the image centre) and the deck's size; lens
    distortion is left out. inf if it does not fit even at h_max_m; otherwise rounded up to a grid of
    h_max_m / 2^n, the first such step finer than 1 mm."""
    K = camera.matrix()
    R_level_body = rot_level_body(roll, pitch)
    R_cam_level = camera.rotation_body_cam().T @ R_level_body.T
    mount_level = R_level_body @ np.asarray(camera.mount_body_m, dtype=float)
    c, s, half = math.cos(yaw_rel_rad), math.sin(yaw_rel_rad), deck_size_m / 2.0
    corners = np.array([[offset_level_m[0] + c * x - s * y, offset_level_m[1] + s * x + c * y, 0.0]
                        for x, y in ((half, half), (half, -half), (-half, -half), (-half, half))]) - mount_level
    # A corner at height h is p(h) = a + h b in the camera frame (b: the level frame's down axis). In
    # front of the camera (p_z > 0), each image bound (u >= 0, u <= width - 1, v likewise) is then linear
    # in h: the rows of `bounds` dotted with p(h) must be >= 0 (the first, p_z, > 0).
    fx, cx, fy, cy = K[0, 0], K[0, 2], K[1, 1], K[1, 2]
    bounds = np.array([[0.0, 0.0, 1.0], [fx, 0.0, cx], [-fx, 0.0, camera.width - 1 - cx],
                       [0.0, fy, cy], [0.0, -fy, camera.height - 1 - cy]])
    alpha = corners @ R_cam_level.T @ bounds.T            # per corner and bound, at h = 0
    beta = bounds @ R_cam_level[:, 2]                     # the change per metre of height
    at_max = alpha + h_max_m * beta
    if np.any(at_max[:, 0] <= 0.0) or np.any(at_max[:, 1:] < 0.0):
        return math.inf
    # For a downward camera a bound that tightens with height (beta < 0) holds below h_max_m since it
    # holds there; those that loosen set the lowest height, the largest of their -alpha / beta.
    rising = beta > 0.0
    h_low = float(np.max(-alpha[:, rising] / beta[rising])) if rising.any() else 0.0
    step = h_max_m
    while step > 1e-3:
        step /= 2.0
    return max(1, math.ceil(h_low / step)) * step
