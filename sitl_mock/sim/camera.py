"""Downward camera: a pinhole renderer fixed to the drone's body.

Conventions
-----------
* Camera frame: x right in the image, y down in the image, z along the optical
  axis (see ``frames.R_BODY_CAM_DOWN``). The camera sits at ``mount_body_m`` in
  body FRD, so p_world_cam = p_world_body + R_wb @ mount and
  R_world_cam = R_wb @ R_BODY_CAM_DOWN.
* Pixel coordinates follow OpenCV: (u, v) = (column, row), and the integer
  coordinate (u, v) is the *centre* of pixel ``img[v, u]``.
* Intrinsics: fx = fy = (width / 2) / tan(hfov / 2), cx = width / 2,
  cy = height / 2. The principal point is therefore half a pixel right of and
  below the geometric image centre ((width - 1) / 2); that is the convention the
  companion's intrinsics must use too, and it is what ``project`` returns.
* Ground texture: level-0 texture pixel (tx, ty) covers the ground point
  north = -ty * m_per_px, east = tx * m_per_px (a north-up map), repeated with
  a period of texture_size_px * m_per_px metres in both directions.

A frame is drawn back to front: ground (texture warped with the ground-plane
homography), optional distractor lying on the ground, the visible faces of the
platform box, then the sensor model (light gain, motion blur, pixel noise).
Everything is computed from the arguments and the seed; no clocks or I/O.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from sitl_mock.sim.frames import R_BODY_CAM_DOWN, rot_world_body
from sitl_mock.sim.platform import PlatformConfig, PlatformPose

GROUND_TEXTURES = ("grass", "asphalt")

_SKY_BGR = (215, 190, 170)
_SIDE_SHADE = 0.7  # box sides face away from the (overhead) light
_INTERIOR_SHADE = 0.35  # inside the box: only light leaking through the walls
_NEAR_M = 1e-3  # near clip plane; anything closer is treated as behind the camera
_MIN_CLEARANCE_M = 1e-3  # a camera closer than this to the ground sees nothing
_CLIP_MARGIN_PX = 2.0  # keep polygons a little beyond the image so AA edges stay outside
_SUBPIXEL_SHIFT = 4  # polygon vertices are passed to OpenCV in 1/16 px
_AA_FILL_GROWTH_PX = 0.65  # measured outward bias of cv2.fillConvexPoly(LINE_AA) edges
_MIP_LEVELS = 4
_DETAIL_MAX_SHARE = 0.4  # bilinear boxes covering more of the frame than this: the whole frame is (measured)
_NOISE_BANK_SIZE = 4
_NOISE_PAD_PX = 32  # bank images are larger than a frame; each frame uses a random crop
_TEXTURE_STREAM, _NOISE_STREAM, _FRAME_STREAM = range(3)  # independent RNG streams per seed
_PANEL_M_PER_PX = 0.00125  # the marker panel's texture: 1.25 mm a texel (a 0.10 m tag's cell is 10 texels)
_PANEL_WHITE, _PANEL_BLACK = 235, 25


@dataclass(frozen=True)
class GroundDistractor:
    """A flat coloured rectangle lying on the ground, e.g. a red tarp to tempt the deck detector: size_m along its
    heading, size_m * aspect across it."""

    north_m: float
    east_m: float
    size_m: float = 1.0
    yaw_rad: float = 0.0
    color_bgr: tuple[int, int, int] = (40, 40, 190)
    aspect: float = 1.0

    def corners_world(self) -> np.ndarray:
        """4x3 corners in world NED, on the ground plane."""
        pose = PlatformPose(self.north_m, self.east_m, self.yaw_rad, height_m=0.0)
        square = pose.corners_world(self.size_m)
        centre = np.array([self.north_m, self.east_m, 0.0])
        across = np.array([-math.sin(self.yaw_rad), math.cos(self.yaw_rad), 0.0])
        return square + np.outer((square - centre) @ across, across) * (self.aspect - 1.0)


@dataclass(frozen=True)
class CameraConfig:
    """Image geometry, timing and sensor model of the downward camera (AR.Drone bottom camera-like)."""

    width: int = 640
    height: int = 480
    hfov_deg: float = 100.0
    rate_hz: float = 60.0
    mount_body_m: tuple[float, float, float] = (0.15, 0.0, 0.0)
    latency_s: float = 0.03  # capture-to-delivery delay, applied by the frame stream / world
    noise_std: float = 4.0  # per-channel Gaussian pixel noise, 8-bit units
    ground_texture: str = "grass"
    texture_m_per_px: float = 0.01
    texture_size_px: int = 2048  # one tile: 20.48 m at 1 cm/px, wider than a 5 m-high view
    distractor: GroundDistractor | None = None
    light_gain: float = 1.0
    motion_blur_px: float = 0.0  # blur streak length; 0 disables it
    motion_blur_angle_deg: float = 0.0  # streak direction from image +x towards image +y
    white_balance_bgr: tuple[float, float, float] = (1.0, 1.0, 1.0)  # per-channel gains of the scene
    distortion: tuple[float, ...] = ()  # OpenCV's k1, k2, p1, p2[, k3]: the lens; empty is a pinhole
    jpeg_quality: int = 0  # 1..100: each frame JPEG-coded (4:2:0 chroma) as a camera streams it; 0: raw
    # The ground is sampled bilinearly within detail_margin_px of the deck's box and of the distractor, where
    # their edges blend into it and a detector looks, and nearest-neighbour elsewhere (half the cost of the
    # frame's largest step; the mip level keeps a texel near a pixel, so it is no blurrier, only blockier).
    # False: bilinear everywhere.
    nearest_background: bool = True
    detail_margin_px: int = 24

    def __post_init__(self) -> None:
        if self.ground_texture not in GROUND_TEXTURES:
            raise ValueError(f"ground_texture must be one of {GROUND_TEXTURES}, got {self.ground_texture!r}")
        if not 0 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be 0 (raw) or 1..100, got {self.jpeg_quality}")
        if self.distortion and len(self.distortion) not in (4, 5):
            raise ValueError(f"distortion must be k1, k2, p1, p2[, k3], got {self.distortion}")
        if self.detail_margin_px < 0:
            raise ValueError(f"detail_margin_px must be >= 0, got {self.detail_margin_px}")
        if self.texture_size_px <= 0 or self.texture_size_px % 512:
            # The noise octaves use cells of up to 512 px and must tile exactly.
            raise ValueError("texture_size_px must be a positive multiple of 512")

    @property
    def focal_px(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    def intrinsics(self) -> np.ndarray:
        """3x3 pinhole matrix K (fx = fy, cx = width / 2, cy = height / 2)."""
        f = self.focal_px
        return np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------
# The marker deck's panel


def _marker_panel(platform: PlatformConfig) -> tuple[np.ndarray, tuple[float, float]]:
    """The white panel holding the deck's two tags, as a grey texture (rows from the deck's front, columns
    from its left, _PANEL_M_PER_PX a texel), with the deck coordinates (forward of its first row, right of its
    first column). Each tag keeps a white margin of one of its cells around it."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    cells = dictionary.markerSize + 2                       # the data bits and the black border
    tags = ((platform.marker_large_id, platform.marker_large_centre_m, platform.marker_large_size_m),
            (platform.marker_small_id, platform.marker_small_centre_m, platform.marker_small_size_m))
    margin = [size / cells for _, _, size in tags]
    x_max = max(cx + size / 2 + m for (_, (cx, _), size), m in zip(tags, margin))
    x_min = min(cx - size / 2 - m for (_, (cx, _), size), m in zip(tags, margin))
    y_max = max(cy + size / 2 + m for (_, (_, cy), size), m in zip(tags, margin))
    y_min = min(cy - size / 2 - m for (_, (_, cy), size), m in zip(tags, margin))
    s = _PANEL_M_PER_PX
    texture = np.full((round((x_max - x_min) / s), round((y_max - y_min) / s)), _PANEL_WHITE, np.uint8)
    for tag_id, (cx, cy), size in tags:
        n = round(size / s)
        tag = cv2.aruco.generateImageMarker(dictionary, tag_id, n)
        row, col = round((x_max - (cx + size / 2)) / s), round((cy - size / 2 - y_min) / s)
        texture[row:row + n, col:col + n] = np.where(tag > 127, _PANEL_WHITE, _PANEL_BLACK)
    return texture, (x_max, y_min)


# --------------------------------------------------------------------------
# Procedural ground texture


def _tileable_noise(rng: np.random.Generator, size_px: int, cell_px: int) -> np.ndarray:
    """Value noise with features of about cell_px, periodic over size_px (float32, ~[0, 1])."""
    cells = size_px // cell_px
    grid = rng.random((cells, cells), dtype=np.float32)
    if cell_px == 1:
        return grid
    # Wrap-pad the grid so the interpolation at the seams sees the opposite edge;
    # cropping whole cells back off keeps the result exactly periodic.
    pad = 2
    padded = np.pad(grid, pad, mode="wrap")
    n = (cells + 2 * pad) * cell_px
    up = cv2.resize(padded, (n, n), interpolation=cv2.INTER_CUBIC)
    o = pad * cell_px
    return up[o : o + size_px, o : o + size_px]


def _fbm(rng: np.random.Generator, size_px: int, cells_px: tuple[int, ...]) -> np.ndarray:
    """Sum of noise octaves (amplitude proportional to feature size), normalised to zero mean, unit std."""
    acc = np.zeros((size_px, size_px), np.float32)
    for cell in cells_px:
        acc += math.sqrt(cell) * _tileable_noise(rng, size_px, cell)
    return (acc - acc.mean()) / acc.std()


def _smoothstep(lo: float, hi: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def make_ground_texture(name: str, size_px: int, rng: np.random.Generator) -> np.ndarray:
    """A tileable size_px x size_px BGR8 ground texture with structure from metres down to single pixels."""
    patches = _fbm(rng, size_px, (512, 256, 128))  # 1-5 m: bare patches / stains
    clumps = _fbm(rng, size_px, (64, 32, 16))  # 15-60 cm: tufts, cracks
    grain = _fbm(rng, size_px, (8, 4, 2, 1))  # 1-8 cm: blades, gravel
    if name == "grass":
        grass_bgr = np.array([38, 105, 62], np.float32)
        dirt_bgr = np.array([62, 92, 112], np.float32)  # dry, yellowish brown: hue well away from the deck's red
        dirt = _smoothstep(0.9, 1.7, patches + 0.3 * clumps)[..., None]
        base = grass_bgr * (1.0 - dirt) + dirt_bgr * dirt
        lum = 1.0 + 0.10 * patches + 0.18 * clumps + 0.16 * grain
    elif name == "asphalt":
        base = np.broadcast_to(np.array([96, 92, 90], np.float32), (size_px, size_px, 3))
        lum = 1.0 + 0.08 * patches + 0.10 * clumps + 0.14 * grain
    else:
        raise ValueError(f"unknown ground texture {name!r}")
    return np.clip(base * lum[..., None], 0, 255).astype(np.uint8)


@functools.lru_cache(maxsize=2)
def _ground_mips(name: str, size_px: int, seed: int) -> tuple[np.ndarray, ...]:
    """Mip levels of the ground tile, each stored as 2 x 2 copies of itself in BGRA (read-only, shared by cameras).

    Generating the tile takes most of a second, hence the cache. The 2 x 2 layout
    is still exactly periodic, so BORDER_WRAP stays correct on it, while a view
    centred in it never reaches its border and can use OpenCV's much faster
    non-wrapping warp. BGRA: OpenCV warps four channels faster than three (0.35
    against 0.46 ms for a 640 x 480 nearest-neighbour view, one thread), more
    than the conversion back to BGR costs (0.03 ms); each channel's value is the same.
    """
    level = make_ground_texture(name, size_px, np.random.default_rng([seed, _TEXTURE_STREAM]))
    mips = []
    for _ in range(_MIP_LEVELS):
        tiled = cv2.cvtColor(np.tile(level, (2, 2, 1)), cv2.COLOR_BGR2BGRA)
        tiled.flags.writeable = False
        mips.append(tiled)
        # Exact 2x2 box averages (INTER_AREA at factor 2) never mix opposite
        # edges, so every level stays tileable.
        n = level.shape[0] // 2
        level = cv2.resize(level, (n, n), interpolation=cv2.INTER_AREA)
    return tuple(mips)


# --------------------------------------------------------------------------
# Geometry helpers


def _clip_convex(poly: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """Keep the part of a convex polygon (N x d points) where plane[:d] . p + plane[d] >= 0."""
    dist = poly @ plane[:-1] + plane[-1]
    out = []
    n = len(poly)
    for i in range(n):
        j = (i + 1) % n
        if dist[i] >= 0.0:
            out.append(poly[i])
        if (dist[i] >= 0.0) != (dist[j] >= 0.0):
            out.append(poly[i] + (poly[j] - poly[i]) * (dist[i] / (dist[i] - dist[j])))
    return np.array(out, dtype=float).reshape(-1, poly.shape[1])


def _shade(color_bgr: tuple[int, int, int], gain: float) -> tuple[int, int, int]:
    return tuple(int(round(c * gain)) for c in color_bgr)


def _motion_blur_kernel(length_px: float, angle_deg: float) -> np.ndarray:
    """Normalised kernel of a thin straight streak: bilinear splats of points along the segment."""
    half = int(math.ceil(length_px / 2.0)) + 1
    k = np.zeros((2 * half + 1, 2 * half + 1), np.float32)
    a = math.radians(angle_deg)
    for t in np.linspace(-length_px / 2.0, length_px / 2.0, int(math.ceil(4 * length_px)) + 1):
        x, y = half + t * math.cos(a), half + t * math.sin(a)
        x0, y0 = int(math.floor(x)), int(math.floor(y))
        fx, fy = x - x0, y - y0
        k[y0 : y0 + 2, x0 : x0 + 2] += np.array([[(1 - fx) * (1 - fy), fx * (1 - fy)], [(1 - fx) * fy, fx * fy]], np.float32)
    return k / k.sum()


def _inset_convex(uv, inset_px: float) -> list[tuple[float, float]]:
    """Move every edge of a convex image polygon (rows of u, v) inwards by inset_px (polygons too thin for it are
    kept as they are). In plain floats: with 3 to 9 vertices, numpy's cost per call would dominate a frame's."""
    pts = [(float(u), float(v)) for u, v in uv]
    # Clipping can repeat a vertex: drop those followed by (almost) the same one.
    pts = [p for p, q in zip(pts, pts[1:] + pts[:1]) if math.hypot(q[0] - p[0], q[1] - p[1]) > 1e-6]
    n = len(pts)
    if n < 3:
        return pts
    nxt = pts[1:] + pts[:1]
    edges = [(q[0] - p[0], q[1] - p[1]) for p, q in zip(pts, nxt)]
    lengths = [math.hypot(ex, ey) for ex, ey in edges]
    twice_area = math.fsum(p[0] * q[1] - q[0] * p[1] for p, q in zip(pts, nxt))
    if abs(twice_area) < 4.0 * inset_px * sum(lengths):  # narrower than ~4 insets: would collapse
        return pts
    sign = math.copysign(1.0, twice_area)
    inward = [(sign * -ey / length, sign * ex / length) for (ex, ey), length in zip(edges, lengths)]
    out = []
    for (u, v), (bx, by), (ix, iy) in zip(pts, inward[-1:] + inward[:-1], inward):
        # Miter offset: the vertex moves to where both neighbouring edges, shifted, meet.
        miter = 1.0 + (bx * ix + by * iy)
        out.append((u + inset_px * (bx + ix) / miter, v + inset_px * (by + iy) / miter))
    return out


def _ground_homography(K: np.ndarray, p_world_cam: np.ndarray, R_world_cam: np.ndarray) -> np.ndarray:
    """3x3 H mapping a ground point (north, east, 1) to homogeneous pixel coordinates of intrinsics K."""
    # For p = (n, e, 0): p_cam = R_cw @ p + t = n * R_cw[:, 0] + e * R_cw[:, 1] + t.
    R_cw = R_world_cam.T
    t = -R_cw @ p_world_cam
    return K @ np.column_stack((R_cw[:, 0], R_cw[:, 1], t))


# --------------------------------------------------------------------------
# Camera


class DownwardCamera:
    """Renders what the body-fixed downward camera sees of the ground and the platform box."""

    def __init__(self, config: CameraConfig = CameraConfig(), platform: PlatformConfig = PlatformConfig(), seed: int = 0):
        self.config = config
        self.platform = platform
        self._K = config.intrinsics()
        self._mount_body = np.asarray(config.mount_body_m, dtype=float)
        # Separate streams so e.g. a change in the noise bank never changes the ground.
        self._mips = _ground_mips(config.ground_texture, config.texture_size_px, seed)
        self._noise_bank = (
            self._make_noise_bank(np.random.default_rng([seed, _NOISE_STREAM])) if config.noise_std > 0.0 else None
        )
        self._frame_rng = np.random.default_rng([seed, _FRAME_STREAM])
        self._blur_kernel = (
            _motion_blur_kernel(config.motion_blur_px, config.motion_blur_angle_deg) if config.motion_blur_px > 0 else None
        )
        # The scene is drawn on a pinhole canvas: the image itself, or with a lens, the image grown by what
        # the lens brings into view beyond its corners (else the remap would smear the canvas's border there).
        self._distort_maps, pad = self._distortion_maps() if config.distortion else (None, (0, 0, 0, 0))
        self._canvas_wh = (config.width + pad[0] + pad[2], config.height + pad[1] + pad[3])
        self._K_canvas = self._K + np.array([[0.0, 0.0, pad[0]], [0.0, 0.0, pad[1]], [0.0, 0.0, 0.0]])
        self._frustum = self._frustum_planes()
        self._panel = _marker_panel(platform) if platform.markers else None
        self._distractor_world = config.distractor.corners_world() if config.distractor is not None else None
        self._panel_bgr = cv2.cvtColor(self._panel[0], cv2.COLOR_GRAY2BGR) if self._panel is not None else None
        # Per-frame constants: the ray of canvas pixel (u, v, 1) in the camera frame is K^-1 (u, v, 1), the
        # canvas's corner pixels (homogeneous), and the canvas grown by the clip margin (for the sky).
        self._K_inv = np.linalg.inv(self._K_canvas)
        (w, h), m = self._canvas_wh, _CLIP_MARGIN_PX
        self._corner_pixels = np.array([[0, 0, 1], [w - 1, 0, 1], [w - 1, h - 1, 1], [0, h - 1, 1]], float)
        self._margin_rect = np.array([[-m, -m], [w - 1 + m, -m], [w - 1 + m, h - 1 + m], [-m, h - 1 + m]])
        self._black = np.zeros((h, w, 3), np.uint8)   # constant frames, copied (a numpy fill would cost 2 ms)
        self._ground_bgra = np.empty((h, w, 4), np.uint8)   # the warped ground, before its conversion to BGR
        self._interior = np.full((h, w, 3), _shade(platform.color_bgr, _INTERIOR_SHADE), np.uint8)

    @property
    def ground_texture_bgr(self) -> np.ndarray:
        """The full-resolution ground tile (see module docstring for its mapping to the ground)."""
        n = self.config.texture_size_px
        return self._mips[0][:n, :n, :3]

    # ---- geometry -------------------------------------------------------

    def camera_pose(self, p_world_body, roll: float, pitch: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """(p_world_cam, R_world_cam) for a body pose; v_world = R_world_cam @ v_cam."""
        R_wb = rot_world_body(roll, pitch, yaw)
        p_world_cam = np.asarray(p_world_body, dtype=float) + R_wb @ self._mount_body
        return p_world_cam, R_wb @ R_BODY_CAM_DOWN

    def project(self, p_world_point, p_world_body, roll: float, pitch: float, yaw: float) -> tuple[float, float] | None:
        """Pixel (u, v) of a world point, or None if it is not in front of the camera.

        Points in front of the camera but outside the image still get (u, v).
        """
        p_world_cam, R_world_cam = self.camera_pose(p_world_body, roll, pitch, yaw)
        p_cam = R_world_cam.T @ (np.asarray(p_world_point, dtype=float) - p_world_cam)
        if p_cam[2] <= _NEAR_M:
            return None
        uvw = self._K @ p_cam
        return float(uvw[0] / uvw[2]), float(uvw[1] / uvw[2])

    def ground_homography(self, p_world_body, roll: float, pitch: float, yaw: float) -> np.ndarray:
        """3x3 H mapping a ground point (north, east, 1) to homogeneous pixel coordinates."""
        return _ground_homography(self._K, *self.camera_pose(p_world_body, roll, pitch, yaw))

    def _frustum_planes(self) -> np.ndarray:
        """Rows (a, b, c, d) of half-spaces a x + b y + c z + d >= 0 in camera coordinates: the canvas plus a margin."""
        (w, h), m = self._canvas_wh, _CLIP_MARGIN_PX
        f, cx, cy = self.config.focal_px, self._K_canvas[0, 2], self._K_canvas[1, 2]
        return np.array(
            [
                [0.0, 0.0, 1.0, -_NEAR_M],
                [f, 0.0, cx + m, 0.0],  # u >= -m
                [-f, 0.0, w - 1 + m - cx, 0.0],  # u <= width - 1 + m
                [0.0, f, cy + m, 0.0],  # v >= -m
                [0.0, -f, h - 1 + m - cy, 0.0],  # v <= height - 1 + m
            ]
        )

    # ---- rendering ------------------------------------------------------

    def render(self, p_world_body, roll: float, pitch: float, yaw: float, platform_pose: PlatformPose) -> np.ndarray:
        """H x W x 3 BGR8 image seen from the body pose; advances the noise RNG by one frame."""
        c = self.config
        p_world_cam, R_world_cam = self.camera_pose(p_world_body, roll, pitch, yaw)
        frame = np.empty((self._canvas_wh[1], self._canvas_wh[0], 3), np.uint8)
        cam_z = p_world_cam[2]
        # A camera touching the deck top counts as inside: it sees the top edge-on.
        inside_box = -platform_pose.height_m <= cam_z and platform_pose.contains(
            p_world_cam[0], p_world_cam[1], self.platform.size_m
        )
        if cam_z > -_MIN_CLEARANCE_M:
            np.copyto(frame, self._black)  # in (or under) the ground
        elif inside_box:
            np.copyto(frame, self._interior)
        else:
            top = platform_pose.corners_world(self.platform.size_m)
            outer = (platform_pose.corners_world(self.platform.size_m + 2.0 * self.platform.border_m)
                     if self.platform.border_m > 0.0 else top)
            self._draw_ground(frame, p_world_cam, R_world_cam, self._detail_boxes(outer, p_world_cam, R_world_cam))
            if c.distractor is not None:
                self._fill_world_polygon(frame, self._distractor_world, c.distractor.color_bgr, p_world_cam, R_world_cam)
            self._draw_box(frame, p_world_cam, R_world_cam, platform_pose, top, outer)
        return self._apply_sensor(frame)

    def _detail_boxes(self, deck_outer: np.ndarray, p_world_cam: np.ndarray,
                      R_world_cam: np.ndarray) -> list[tuple[int, int, int, int]] | None:
        """Image boxes (u0, v0, u1, v1) where the ground is sampled bilinearly: around the deck's box (its outer
        top corners and their feet on the ground) and the distractor, grown by detail_margin_px. None: the
        whole frame (nearest_background off, or a corner behind the camera)."""
        c = self.config
        if not c.nearest_background:
            return None
        width, height = self._canvas_wh
        feet = deck_outer.copy()
        feet[:, 2] = 0.0
        groups = [np.vstack((deck_outer, feet))]
        if self._distractor_world is not None:
            groups.append(self._distractor_world)
        boxes = []
        for points in groups:
            p_cam = (points - p_world_cam) @ R_world_cam          # rows: R_cw @ (p - c)
            if np.any(p_cam[:, 2] <= _NEAR_M):
                return None
            uv = p_cam[:, :2] / p_cam[:, 2:3] * c.focal_px + self._K_canvas[:2, 2]
            m = c.detail_margin_px
            u0, v0 = max(int(uv[:, 0].min()) - m, 0), max(int(uv[:, 1].min()) - m, 0)
            u1, v1 = min(int(uv[:, 0].max()) + m + 2, width), min(int(uv[:, 1].max()) + m + 2, height)
            if u0 < u1 and v0 < v1:
                boxes.append((u0, v0, u1, v1))
        if sum((u1 - u0) * (v1 - v0) for u0, v0, u1, v1 in boxes) > _DETAIL_MAX_SHARE * width * height:
            return None                              # one bilinear warp of the whole frame costs less
        return boxes

    def _draw_ground(self, frame: np.ndarray, p_world_cam: np.ndarray, R_world_cam: np.ndarray,
                     detail_boxes: list[tuple[int, int, int, int]] | None = None) -> None:
        """The ground texture warped into the frame: bilinear in detail_boxes and nearest-neighbour elsewhere,
        or bilinear everywhere if detail_boxes is None."""
        c = self.config
        height_agl_m = -p_world_cam[2]
        # Pick the mip level whose texel is closest to the footprint of an image
        # pixel at nadir, so the warp neither aliases at altitude nor blurs low down.
        texel_per_px = height_agl_m / (c.focal_px * c.texture_m_per_px)
        level = min(max(round(math.log2(max(texel_per_px, 1e-9))), 0), _MIP_LEVELS - 1)
        texture = self._mips[level]
        # Shift the ground by whole tile periods so the camera's nadir lies in the
        # central tile of the 2 x 2 layout: a view then stays inside the texture,
        # and OpenCV's warp (which stores source coordinates as int16) never sees
        # coordinates far from the origin.
        period_m = c.texture_size_px * c.texture_m_per_px
        n0 = math.ceil((p_world_cam[0] + period_m / 2.0) / period_m) * period_m
        e0 = math.floor((p_world_cam[1] - period_m / 2.0) / period_m) * period_m
        # Level-k texel (x, y) has its centre at level-0 coordinate 2^k x + (2^k - 1) / 2.
        s = c.texture_m_per_px
        k = 2.0**level
        o = (k - 1.0) / 2.0
        world_from_texel = np.array([[0.0, -s * k, n0 - s * o], [s * k, 0.0, e0 + s * o], [0.0, 0.0, 1.0]])
        texel_from_img = np.linalg.inv(_ground_homography(self._K_canvas, p_world_cam, R_world_cam) @ world_from_texel)
        border = cv2.BORDER_REPLICATE if self._view_inside(texel_from_img, texture.shape[0]) else cv2.BORDER_WRAP
        flags = cv2.WARP_INVERSE_MAP | (cv2.INTER_LINEAR if detail_boxes is None else cv2.INTER_NEAREST)
        ground = self._ground_bgra
        cv2.warpPerspective(texture, texel_from_img, self._canvas_wh, dst=ground, flags=flags, borderMode=border)
        for u0, v0, u1, v1 in detail_boxes or ():
            # The box's pixel (x, y) is the frame's (u0 + x, v0 + y).
            from_box = texel_from_img @ np.array([[1.0, 0.0, u0], [0.0, 1.0, v0], [0.0, 0.0, 1.0]])
            cv2.warpPerspective(texture, from_box, (u1 - u0, v1 - v0), dst=ground[v0:v1, u0:u1],
                                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=border)
        cv2.cvtColor(ground, cv2.COLOR_BGRA2BGR, dst=frame)
        self._draw_sky(frame, R_world_cam)

    def _view_inside(self, texel_from_img: np.ndarray, texture_px: int) -> bool:
        """Does the whole image map inside the texture (so no border handling is needed)?

        With every corner ray hitting the ground, the image maps to a convex quad,
        so checking its corners suffices; the 1-texel margin is for bilinear taps.
        """
        t = self._corner_pixels @ texel_from_img.T
        if np.any(t[:, 2] <= 0.0):
            return False
        xy = t[:, :2] / t[:, 2:3]
        return bool(np.all((xy >= 0.0) & (xy <= texture_px - 2.0)))

    def _draw_sky(self, frame: np.ndarray, R_world_cam: np.ndarray) -> None:
        """Paint pixels whose ray does not go down (the warp maps them to ground behind the camera)."""
        # World-down component of the ray through (u, v): R_wc[2] . K^-1 (u, v, 1) = l . (u, v, 1).
        l = self._K_inv.T @ R_world_cam[2]
        rect = self._margin_rect
        if np.all(rect @ l[:2] + l[2] > 0.0):
            return                                   # every corner's ray goes down: no sky in the view
        sky = _clip_convex(rect, -l)
        if len(sky) >= 3:
            self._fill_image_polygon(frame, sky, _SKY_BGR)

    def _draw_box(self, frame: np.ndarray, p_world_cam: np.ndarray, R_world_cam: np.ndarray, pose: PlatformPose,
                  top: np.ndarray, outer: np.ndarray) -> None:
        """The box's visible faces; top and outer: its top's corners, without and with the border."""
        bottom = top.copy()
        bottom[:, 2] = 0.0
        side_bgr = _shade(self.platform.color_bgr, _SIDE_SHADE)
        cam_n, cam_e = float(p_world_cam[0]), float(p_world_cam[1])
        corners_ne = top[:, :2].tolist()
        # Faces of a convex box seen from outside never overlap, so draw order among them is irrelevant.
        for i in range(4):
            j = (i + 1) % 4
            mid_n, mid_e = 0.5 * (corners_ne[i][0] + corners_ne[j][0]), 0.5 * (corners_ne[i][1] + corners_ne[j][1])
            if (mid_n - pose.north) * (cam_n - mid_n) + (mid_e - pose.east) * (cam_e - mid_e) > 0.0:   # faces us
                self._fill_world_polygon(frame, np.array([top[i], top[j], bottom[j], bottom[i]]), side_bgr, p_world_cam, R_world_cam)
        if p_world_cam[2] < -pose.height_m:
            if self.platform.border_m > 0.0:
                self._fill_world_polygon(frame, outer, self.platform.border_bgr, p_world_cam, R_world_cam)
            self._fill_world_polygon(frame, top, self.platform.color_bgr, p_world_cam, R_world_cam)
            if self._panel is not None:
                self._draw_panel(frame, p_world_cam, R_world_cam, pose)

    def _draw_panel(self, frame: np.ndarray, p_world_cam: np.ndarray, R_world_cam: np.ndarray,
                    pose: PlatformPose) -> None:
        """The tags' white panel on the deck top: its texture warped with the top plane's homography, into the
        panel's bounding box only (pixels that map outside the texture keep the red top)."""
        texture, (x_max, y_min) = self._panel
        s = _PANEL_M_PER_PX
        c, sn = math.cos(pose.yaw), math.sin(pose.yaw)
        e_fwd, e_right = np.array([c, sn, 0.0]), np.array([-sn, c, 0.0])
        R_cw = R_world_cam.T
        # Texel (tx, ty) -> deck (forward, right) = (x_max - (ty + 1/2) s, y_min + (tx + 1/2) s) -> image.
        deck_from_texel = np.array([[0.0, -s, x_max - s / 2], [s, 0.0, y_min + s / 2], [0.0, 0.0, 1.0]])
        image_from_deck = self._K_canvas @ np.column_stack((R_cw @ e_fwd, R_cw @ e_right, R_cw @ (pose.p_world_top - p_world_cam)))
        H = image_from_deck @ deck_from_texel
        rows, cols = texture.shape
        corners = np.array([[0, 0, 1], [cols, 0, 1], [cols, rows, 1], [0, rows, 1]], float) @ H.T
        if np.any(corners[:, 2] <= _NEAR_M):
            return
        uv = corners[:, :2] / corners[:, 2:3]
        u0, v0 = max(int(np.floor(uv[:, 0].min())), 0), max(int(np.floor(uv[:, 1].min())), 0)
        u1, v1 = min(int(np.ceil(uv[:, 0].max())) + 1, frame.shape[1]), min(int(np.ceil(uv[:, 1].max())) + 1, frame.shape[0])
        if u1 <= u0 or v1 <= v0:
            return
        shift = np.array([[1.0, 0.0, -u0], [0.0, 1.0, -v0], [0.0, 0.0, 1.0]])
        region = np.ascontiguousarray(frame[v0:v1, u0:u1])
        cv2.warpPerspective(self._panel_bgr, shift @ H, (u1 - u0, v1 - v0), dst=region,
                            flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
        frame[v0:v1, u0:u1] = region

    def _fill_world_polygon(self, frame, poly_world: np.ndarray, color_bgr, p_world_cam: np.ndarray, R_world_cam: np.ndarray) -> None:
        """Fill a convex planar world polygon, clipped to the view frustum first (corners may be behind the camera)."""
        poly_cam = (poly_world - p_world_cam) @ R_world_cam  # rows: R_cw @ (p - c)
        outside = (poly_cam @ self._frustum[:, :3].T + self._frustum[:, 3] < 0.0).any(axis=0)
        for plane in self._frustum[outside]:
            poly_cam = _clip_convex(poly_cam, plane)
        if len(poly_cam) < 3:
            return
        uvw = poly_cam @ self._K_canvas.T
        self._fill_image_polygon(frame, (uvw[:, :2] / uvw[:, 2:3]).tolist(), color_bgr)

    @staticmethod
    def _fill_image_polygon(frame: np.ndarray, uv, color_bgr) -> None:
        # OpenCV's anti-aliased fill draws a 1-px AA line centred on each edge on top of
        # the filled interior, which grows the shape by ~0.65 px per edge; inset to
        # cancel that, or a 54 px deck seen from 5 m would look 2.5 % too close.
        scale = 1 << _SUBPIXEL_SHIFT
        pts = np.array([(round(u * scale), round(v * scale)) for u, v in _inset_convex(uv, _AA_FILL_GROWTH_PX)],
                       np.int32).reshape(-1, 2)
        cv2.fillConvexPoly(frame, pts, color_bgr, lineType=cv2.LINE_AA, shift=_SUBPIXEL_SHIFT)

    # ---- sensor ---------------------------------------------------------

    def _make_noise_bank(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Precomputed Gaussian noise split into positive and negative uint8 parts.

        Per pixel one of the two is zero, so saturating add-then-subtract equals
        clip(frame + noise); both are single fast OpenCV passes.
        """
        c = self.config
        shape = (_NOISE_BANK_SIZE, c.height + _NOISE_PAD_PX, c.width + _NOISE_PAD_PX, 3)
        noise = np.round(rng.standard_normal(shape, dtype=np.float32) * c.noise_std)
        return np.clip(noise, 0, 255).astype(np.uint8), np.clip(-noise, 0, 255).astype(np.uint8)

    def _apply_sensor(self, frame: np.ndarray) -> np.ndarray:
        # Order follows the physics: light scales the scene, blur happens during the
        # exposure, and sensor noise is added on readout (so it is neither scaled nor blurred).
        c = self.config
        if c.light_gain != 1.0:
            cv2.convertScaleAbs(frame, dst=frame, alpha=c.light_gain)
        if c.white_balance_bgr != (1.0, 1.0, 1.0):
            frame = cv2.multiply(frame, np.array([*c.white_balance_bgr, 0.0]), dtype=cv2.CV_8U)
        if self._distort_maps is not None:
            frame = cv2.remap(frame, *self._distort_maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if self._blur_kernel is not None:
            frame = cv2.filter2D(frame, -1, self._blur_kernel, borderType=cv2.BORDER_REFLECT)
        if self._noise_bank is not None:
            positive, negative = self._noise_bank
            i = int(self._frame_rng.integers(_NOISE_BANK_SIZE))
            dy, dx = (int(v) for v in self._frame_rng.integers(_NOISE_PAD_PX + 1, size=2))
            window = np.s_[i, dy : dy + c.height, dx : dx + c.width]
            cv2.add(frame, positive[window], dst=frame)
            cv2.subtract(frame, negative[window], dst=frame)
        if c.jpeg_quality:
            ok, jpeg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, c.jpeg_quality,
                                                     cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420])
            frame = cv2.imdecode(jpeg, cv2.IMREAD_COLOR)
        return frame

    def _distortion_maps(self) -> tuple[tuple[np.ndarray, np.ndarray], tuple[int, int, int, int]]:
        """For each pixel of the distorted image, where it is on the pinhole canvas (OpenCV's lens model), and the
        canvas's margins (left, top, right, bottom) beyond the pinhole image: what the lens brings into view (a
        barrel lens's corners), plus a pixel for the bilinear taps."""
        c = self.config
        u, v = np.meshgrid(np.arange(c.width, dtype=np.float32), np.arange(c.height, dtype=np.float32))
        pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        undistorted = cv2.undistortPoints(pts, self._K, np.array(c.distortion, float), P=self._K).reshape(c.height,
                                                                                                          c.width, 2)
        x, y = undistorted[..., 0], undistorted[..., 1]
        pad = (max(math.ceil(-x.min()) + 1, 0), max(math.ceil(-y.min()) + 1, 0),
               max(math.ceil(x.max() - (c.width - 1)) + 1, 0), max(math.ceil(y.max() - (c.height - 1)) + 1, 0))
        return ((x + pad[0]).astype(np.float32), (y + pad[1]).astype(np.float32)), pad
