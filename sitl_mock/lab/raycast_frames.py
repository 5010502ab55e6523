"""A second camera renderer, independent of sitl_mock.sim.camera, and the deck detector scored on its frames.

The detector must not depend on how one renderer draws decks. sitl_mock's renderer warps a ground texture
and fills polygons in 8-bit BGR, with the deck's sides at a fixed 0.7 of the top. This one works like a
camera instead:

* a ray through every pixel into a scene of a ground plane and a deck box (or a deck at ground level),
  the sides of the box and its shadow lit by a sun whose elevation and azimuth change from frame to frame;
* surfaces shaded in linear light from reflectances of its own (a red paint, a white and a black paint,
  grass and soil), with the exposure metered on the whole frame, so bright reds clip as they do;
* the pixels that straddle an edge supersampled 4 x 4, so an edge pixel is a blend by coverage;
* a sensor: vignetting, an RGGB Bayer mosaic with shot and read noise, OpenCV's edge-aware demosaicing,
  the sRGB curve, 8 bits, and JPEG with 4:2:0 chroma as a camera streams it.

The case it was written for is the issue's miss: the drone in a steady hover with its heading along the
deck's (sides exactly along the image axes, no tilt), a light border, no visible sides, JPEG.

`score` runs the companion's detector on a cell's frames; `python -m sitl_mock.lab.raycast_frames` prints
every cell of the bench's grid (add `--frames N`).
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from companion.core.detection import DetectionConfig, PlatformDetector
from companion.core.geometry import CameraModel, Geometry
from sitl_mock.lab.detection_matrix import Score

WIDTH, HEIGHT, HFOV_DEG = 640, 480, 100.0
DECK_M = 1.0
BORDER_M = 0.06
# Linear RGB reflectances.
RED_PAINT = (0.47, 0.035, 0.030)
PAINTS = {"light": (0.60, 0.59, 0.55), "dark": (0.035, 0.035, 0.040)}
GRASS = (0.055, 0.100, 0.030)
SOIL = (0.140, 0.100, 0.065)
AMBIENT = 0.35                                    # sky light, as a share of the sun's on a level surface at 90 deg
FULL_WELL_E = 4000.0                              # electrons at full scale
READ_NOISE_E = 5.0
VIGNETTING = 0.35                                 # light lost in the image corners
GROUND, TOP, BORDER, SIDE = 0, 1, 2, 3
_SUB = 4                                          # supersamples per edge pixel along each axis


@dataclass(frozen=True)
class Cell:
    yaw_rel_deg: float = 0.0                      # the deck's yaw relative to the image axes
    border: str = "light"                         # "none", "light" or "dark"
    deck_height_m: float = 0.0                    # 0: a deck at ground level (no sides)
    jpeg_quality: int = 75                        # 0: no JPEG
    tilt_deg: float = 0.0                         # drone roll and pitch, each drawn within +-tilt
    height_m: float = 4.0                         # camera above the deck top
    exposure: float = 1.0                         # on top of the metered exposure

    def label(self) -> str:
        changed = [f"{f.name}={getattr(self, f.name)}" for f in dataclasses.fields(self)
                   if getattr(self, f.name) != getattr(HOVER, f.name)]
        return ", ".join(changed) or "hover (yaw 0, light border, no sides, JPEG 75, 4 m)"


HOVER = Cell()
ONE_AT_A_TIME = (
    [HOVER]
    + [Cell(yaw_rel_deg=y) for y in (1.0, 30.0, 45.0, 90.0)]
    + [Cell(border=b) for b in ("none", "dark")]
    + [Cell(deck_height_m=0.5), Cell(jpeg_quality=0), Cell(jpeg_quality=50), Cell(jpeg_quality=95)]
    + [Cell(tilt_deg=3.0), Cell(exposure=0.6), Cell(exposure=1.4), Cell(exposure=0.6, jpeg_quality=50)]
    + [Cell(height_m=h) for h in (1.5, 8.0)]
)


def full_grid():
    for yaw, border, deck_h, q, tilt, h in itertools.product(
            (0.0, 1.0, 45.0, 90.0), ("none", "light", "dark"), (0.0, 0.5), (0, 50, 75, 95), (0.0, 3.0), (1.5, 4.0, 8.0)):
        yield Cell(yaw, border, deck_h, q, tilt, h)


def focal_px() -> float:
    return (WIDTH / 2) / math.tan(math.radians(HFOV_DEG) / 2)


def camera_model() -> CameraModel:
    """What the companion is told about this camera (a pinhole at the body's origin, looking down)."""
    f, cx, cy = focal_px(), (WIDTH - 1) / 2, (HEIGHT - 1) / 2
    return CameraModel(width=WIDTH, height=HEIGHT, hfov_rad=math.radians(HFOV_DEG),
                       K=(f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0), dist=(), mount_body_m=(0.0, 0.0, 0.0))


@dataclass(frozen=True)
class Scene:
    """Camera axes: x along the image's u, y along v, z down. The deck top is height_m below the camera."""
    cell: Cell
    centre: tuple[float, float]                   # the deck's centre (x, y)
    R: np.ndarray                                 # camera rays to the scene's axes (the drone's tilt)
    sun: np.ndarray                               # unit vector towards the sun (z down, so its z < 0)
    seed: int

    def truth_px(self) -> tuple[float, float]:
        """The deck top's centre in the image."""
        p = self.R.T @ np.array([self.centre[0], self.centre[1], self.cell.height_m])
        f = focal_px()
        return (f * p[0] / p[2] + (WIDTH - 1) / 2, f * p[1] / p[2] + (HEIGHT - 1) / 2)


def random_scene(cell: Cell, rng: np.random.Generator, seed: int) -> Scene:
    """A scene with the whole deck in view (6 px inside the image)."""
    f = focal_px()
    for _ in range(200):
        roll, pitch = np.radians(rng.uniform(-cell.tilt_deg, cell.tilt_deg, 2))
        cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
        R = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]]) @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        centre = tuple(rng.uniform(-0.15, 0.15, 2) * cell.height_m)
        elevation, azimuth = math.radians(rng.uniform(35.0, 70.0)), rng.uniform(0.0, 2 * math.pi)
        sun = np.array([math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), -math.sin(elevation)])
        scene = Scene(cell, centre, R, sun, seed)
        ok = True
        for corner in _deck_corners(cell, centre):
            p = R.T @ np.array([corner[0], corner[1], cell.height_m])
            u, v = f * p[0] / p[2] + (WIDTH - 1) / 2, f * p[1] / p[2] + (HEIGHT - 1) / 2
            ok &= 6 <= u <= WIDTH - 7 and 6 <= v <= HEIGHT - 7
        if ok:
            return scene
    raise ValueError(f"{cell.label()}: the deck does not fit in the view")


def _deck_corners(cell: Cell, centre):
    c, s = math.cos(math.radians(cell.yaw_rel_deg)), math.sin(math.radians(cell.yaw_rel_deg))
    h = DECK_M / 2
    return [(centre[0] + c * x - s * y, centre[1] + s * x + c * y) for x, y in ((-h, -h), (h, -h), (h, h), (-h, h))]


def render(scene: Scene, rng: np.random.Generator) -> np.ndarray:
    """The frame, 8-bit BGR as a camera driver gives it."""
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    radiance, material = _shade(scene, u.ravel(), v.ravel())
    radiance = radiance.reshape(HEIGHT, WIDTH, 3)
    material = material.reshape(HEIGHT, WIDTH)
    # Pixels where the material changes to a neighbour's: average 4 x 4 rays over the pixel's area.
    edge = np.zeros_like(material, bool)
    edge[:, 1:] |= material[:, 1:] != material[:, :-1]
    edge[:, :-1] |= material[:, 1:] != material[:, :-1]
    edge[1:, :] |= material[1:, :] != material[:-1, :]
    edge[:-1, :] |= material[1:, :] != material[:-1, :]
    ev, eu = np.nonzero(edge)
    offsets = (np.arange(_SUB) + 0.5) / _SUB - 0.5
    du, dv = (a.ravel() for a in np.meshgrid(offsets, offsets))
    sub, _ = _shade(scene, (eu[:, None] + du).ravel(), (ev[:, None] + dv).ravel())
    radiance[ev, eu] = sub.reshape(len(ev), _SUB * _SUB, 3).mean(axis=1)
    return _sensor(radiance, scene.cell, rng)


def _shade(scene: Scene, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear radiance (N x 3, RGB) and material of the rays through image points (u, v)."""
    cell, f = scene.cell, focal_px()
    d = np.stack([(u - (WIDTH - 1) / 2) / f, (v - (HEIGHT - 1) / 2) / f, np.ones_like(u)], axis=1) @ scene.R.T
    ground_z = cell.height_m + cell.deck_height_m
    t_ground = ground_z / d[:, 2]
    material = np.full(len(u), GROUND, np.int8)
    local, t_box, face = _box_hit(scene, np.zeros(3), d, top_z=cell.height_m, bottom_z=ground_z)
    on_box = np.isfinite(t_box) & (t_box <= t_ground + 1e-9)
    inner = DECK_M / 2 - (BORDER_M if cell.border != "none" else 0.0)
    on_top = on_box & (face == 2)
    is_red_top = on_top & (np.maximum(np.abs(local[:, 0]), np.abs(local[:, 1])) <= inner)
    material[on_top] = BORDER
    material[is_red_top] = TOP
    material[on_box & (face != 2)] = SIDE

    sun = scene.sun
    up_light = AMBIENT + max(0.0, -sun[2])          # a level surface
    radiance = np.empty((len(u), 3))
    ground = material == GROUND
    hit = d[ground] * t_ground[ground, None]
    lit = np.full(len(hit), up_light)
    if cell.deck_height_m > 0:                       # the box's shadow on the ground
        _, t_sun, _ = _box_hit(scene, hit, np.broadcast_to(sun, hit.shape), top_z=cell.height_m, bottom_z=ground_z)
        lit[np.isfinite(t_sun) & (t_sun > 1e-6)] = AMBIENT
    radiance[ground] = _ground_reflectance(hit[:, 0], hit[:, 1], scene.seed) * lit[:, None]
    radiance[material == TOP] = np.array(RED_PAINT) * up_light
    if cell.border != "none":
        radiance[material == BORDER] = np.array(PAINTS[cell.border]) * up_light
    side = material == SIDE
    if side.any():
        normals = _side_normals(scene, d[side], face[side])
        radiance[side] = np.array(RED_PAINT) * (AMBIENT * 0.5 + np.maximum(0.0, normals @ sun))[:, None]
    return radiance, material


def _box_hit(scene: Scene, origin: np.ndarray, d: np.ndarray, top_z: float, bottom_z: float):
    """Where rays from origin (3 or N x 3) meet the deck box: the hit in the deck's level axes (N x 2), the
    ray parameter (inf for a miss) and the face entered (0 and 1: sides across x and y, 2: the top)."""
    cell = scene.cell
    c, s = math.cos(math.radians(cell.yaw_rel_deg)), math.sin(math.radians(cell.yaw_rel_deg))
    to_local = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    o = (np.atleast_2d(origin) - np.array([scene.centre[0], scene.centre[1], 0.0])) @ to_local.T
    dl = d @ to_local.T
    h = DECK_M / 2
    lo = np.array([-h, -h, top_z - 1e-9 if bottom_z <= top_z else top_z])
    hi = np.array([h, h, max(bottom_z, top_z + 1e-9)])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / dl, (hi - o) / dl
    near, far = np.minimum(t1, t2), np.maximum(t1, t2)
    near = np.where(np.isnan(near), -np.inf, near)
    far = np.where(np.isnan(far), np.inf, far)
    t_near, t_far = near.max(axis=1), far.min(axis=1)
    face = near.argmax(axis=1)
    t = np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)
    p = o + dl * np.where(np.isfinite(t), t, 0.0)[:, None]
    return p[:, :2], t, face


def _side_normals(scene: Scene, d: np.ndarray, face: np.ndarray) -> np.ndarray:
    """Outward normals (scene axes) of the side faces that rays d entered."""
    c, s = math.cos(math.radians(scene.cell.yaw_rel_deg)), math.sin(math.radians(scene.cell.yaw_rel_deg))
    axes = np.array([[c, s, 0.0], [-s, c, 0.0]])   # the deck's local x and y in scene axes
    along = axes[face]
    sign = -np.sign(np.einsum("ij,ij->i", d, along))
    return along * sign[:, None]


def _ground_reflectance(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Grass with patches of soil: octaves of hashed value noise in metres (N x 3, linear RGB)."""
    n1, n2, n3, n4 = (_value_noise(x / cell, y / cell, seed * 4 + k) for k, cell in enumerate((2.0, 0.45, 0.11, 0.03)))
    soil = _smooth(0.58, 0.72, 0.7 * n1 + 0.3 * n2)[:, None]
    grass = np.array(GRASS) * (0.55 + 0.3 * n2 + 0.3 * n3 + 0.25 * n4)[:, None]
    return grass * (1 - soil) + np.array(SOIL) * (0.7 + 0.5 * n4)[:, None] * soil


def _value_noise(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = _smooth(0.0, 1.0, x - ix), _smooth(0.0, 1.0, y - iy)
    ix, iy = ix.astype(np.int64), iy.astype(np.int64)
    a, b = _lattice(ix, iy, seed), _lattice(ix + 1, iy, seed)
    c, d = _lattice(ix, iy + 1, seed), _lattice(ix + 1, iy + 1, seed)
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def _lattice(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """A hash of integer lattice points to [0, 1)."""
    h = (ix * 374761393 + iy * 668265263 + seed * 2246822519) & 0xFFFFFFFF
    h = ((h ^ (h >> 13)) * 1274126177) & 0xFFFFFFFF
    return ((h ^ (h >> 16)) & 0xFFFFFF) / float(1 << 24)


def _smooth(lo: float, hi: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _sensor(radiance: np.ndarray, cell: Cell, rng: np.random.Generator) -> np.ndarray:
    """Linear radiance (H x W x 3, RGB) to the 8-bit BGR frame of a small camera module."""
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH]
    r2 = ((u - WIDTH / 2) ** 2 + (v - HEIGHT / 2) ** 2) / ((WIDTH / 2) ** 2 + (HEIGHT / 2) ** 2)
    image = radiance * (1.0 - VIGNETTING * r2)[:, :, None]
    luminance = image @ np.array([0.2126, 0.7152, 0.0722])
    image *= 0.18 / max(float(luminance.mean()), 1e-6) * cell.exposure   # metered on the whole frame
    raw = np.empty((HEIGHT, WIDTH))
    raw[0::2, 0::2] = image[0::2, 0::2, 0]         # RGGB
    raw[0::2, 1::2] = image[0::2, 1::2, 1]
    raw[1::2, 0::2] = image[1::2, 0::2, 1]
    raw[1::2, 1::2] = image[1::2, 1::2, 2]
    electrons = np.clip(raw, 0.0, 1.0) * FULL_WELL_E
    electrons += rng.standard_normal(raw.shape) * np.sqrt(electrons + READ_NOISE_E ** 2)
    raw16 = np.clip(electrons / FULL_WELL_E * 65535.0, 0, 65535).astype(np.uint16)
    # OpenCV names a Bayer pattern by its second row's second and third pixels: RGGB is its "BayerBG".
    rgb = cv2.cvtColor(raw16, cv2.COLOR_BayerBG2RGB_EA).astype(np.float64) / 65535.0
    srgb = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * np.power(rgb, 1 / 2.4) - 0.055)
    bgr = np.ascontiguousarray(np.clip(np.round(srgb * 255.0), 0, 255).astype(np.uint8)[:, :, ::-1])
    if cell.jpeg_quality:
        ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, cell.jpeg_quality,
                                              cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420])
        bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
    return bgr


def score(cell: Cell, n: int = 20, seed: int = 0, detection: DetectionConfig | None = None) -> Score:
    """The detector on n frames of a cell: how many whole decks it found, and its centre error in pixels."""
    detector = PlatformDetector(detection or DetectionConfig())
    expected = Geometry(camera_model()).expected_area_px(cell.height_m, DECK_M)
    rng = np.random.default_rng([seed, int(cell.height_m * 100), int(cell.yaw_rel_deg * 10)])
    errors = []
    for k in range(n):
        scene = random_scene(cell, rng, seed * 1000 + k)
        found = detector.detect(render(scene, rng), expected_area_px=expected)
        if found is not None and not found.clipped:
            errors.append(math.dist(found.centroid_px, scene.truth_px()))
    p = (lambda q: float(np.percentile(errors, q)) if errors else math.inf)
    return Score(cell, n, len(errors), p(50), p(95))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=20, help="frames a cell (default 20)")
    parser.add_argument("--grid", action="store_true", help="every combination of the factors, not one at a time")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    cells = list(full_grid()) if args.grid else ONE_AT_A_TIME
    print(f"the deck detector on a ray-cast camera's frames ({WIDTH}x{HEIGHT}, {HFOV_DEG:.0f} deg, "
          f"{args.frames} frames a cell, whole deck in view)")
    print(f"{'cell':<64} {'detected':>9} {'p50 px':>7} {'p95 px':>7}")
    worst = None
    for cell in cells:
        s = score(cell, args.frames)
        worst = s if worst is None or s.rate < worst.rate else worst
        print(f"{cell.label():<64} {s.detected:>4}/{s.frames:<4} {s.p50_px:>7.2f} {s.p95_px:>7.2f}")
    print(f"worst cell: {worst.cell.label()}, {100 * worst.rate:.1f} % detected")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
