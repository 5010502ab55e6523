"""The detector's robustness matrix: frames varied well beyond the renderer's defaults, and the detector scored.

Each `Cell` is one combination of the factors: the deck's yaw relative to the
drone's heading, a border around the deck top (none, light, dark), visible
shaded sides (a 0.5 m box) or none (a deck at ground level), JPEG coding with
4:2:0 chroma, exposure, white balance, motion blur, lens distortion (with the
matching calibration given to the companion) and height. A cell's frames put
the drone at that height above the deck with the deck whole in view, at
small random offsets and tilts (+-2 deg), on grass, with sensor noise; the
truth is the deck-top centre projected through the lens. `score` runs the
detector on them: the detection rate, the pixel error of the centre, and the
error of the deck's position in metres through the companion's geometry.

`ONE_AT_A_TIME` varies one factor around `NOMINAL` (the tests hold each cell
above a floor); `full_grid()` crosses them all (the bench prints every cell).
"""
from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass

import numpy as np

from companion.core.detection import DetectionConfig, PlatformDetector
from companion.core.geometry import CameraModel, Geometry
from sitl_mock.sim.camera import CameraConfig, DownwardCamera
from sitl_mock.sim.platform import PlatformConfig, PlatformPose

BORDERS = {"none": None, "light": (225, 225, 225), "dark": (40, 40, 40)}
BORDER_M = 0.06
# A barrel lens, as a wide-angle camera's is: its view reaches beyond the pinhole image's corners.
DISTORTION = (-0.2, 0.05, 0.001, 0.0)
MAX_TILT_RAD = math.radians(2.0)


@dataclass(frozen=True)
class Cell:
    yaw_rel_deg: float = 30.0
    border: str = "none"
    sides: bool = True
    jpeg_quality: int = 0
    exposure: float = 1.0                         # light gain: 0.6 is -40 %
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    blur_px: float = 0.0
    distorted: bool = False
    height_m: float = 4.0                         # above the deck top

    def label(self) -> str:
        changed = [f"{f.name}={getattr(self, f.name)}" for f in dataclasses.fields(self)
                   if getattr(self, f.name) != getattr(NOMINAL, f.name)]
        return ", ".join(changed) or "nominal"


NOMINAL = Cell()
WARM, COOL = (0.85, 1.0, 1.2), (1.2, 1.0, 0.85)  # BGR gains
ONE_AT_A_TIME = (
    [NOMINAL]
    + [Cell(yaw_rel_deg=y) for y in (0.0, 1.0, 45.0, 90.0, 135.0, 180.0, 270.0)]
    + [Cell(border=b) for b in ("light", "dark")]
    + [Cell(sides=False), Cell(yaw_rel_deg=0.0, border="light", sides=False, jpeg_quality=75)]
    + [Cell(jpeg_quality=q) for q in (50, 75, 95)]
    + [Cell(exposure=e) for e in (0.6, 1.4)]
    + [Cell(white_balance=w) for w in (WARM, COOL)]
    + [Cell(blur_px=8.0), Cell(distorted=True)]
    # The lens close to the deck, where it bows the sides most (the grid found 0 % there before the detector
    # fitted them undistorted).
    + [Cell(distorted=True, height_m=0.8), Cell(distorted=True, height_m=0.8, yaw_rel_deg=0.0)]
    + [Cell(height_m=h) for h in (0.8, 1.5, 7.0, 10.0)]
)


def full_grid():
    """Every combination of the factors' values (for the bench)."""
    for yaw, border, sides, q, exposure, wb, blur, dist, h in itertools.product(
            (0.0, 45.0, 90.0), BORDERS, (True, False), (0, 50, 95), (0.6, 1.0, 1.4), ((1.0, 1.0, 1.0), WARM),
            (0.0, 8.0), (False, True), (0.8, 4.0, 10.0)):
        yield Cell(yaw, border, sides, q, exposure, wb, blur, dist, h)


@dataclass(frozen=True)
class Score:
    cell: Cell
    frames: int
    detected: int
    p50_px: float
    p95_px: float
    p95_m: float = math.nan                       # deck position error through the companion's geometry

    @property
    def rate(self) -> float:
        return self.detected / self.frames


def camera_configs(cell: Cell) -> tuple[CameraConfig, PlatformConfig, CameraModel]:
    """The renderer's camera and deck for a cell, and the calibration the companion is given."""
    dist = DISTORTION if cell.distorted else ()
    camera = CameraConfig(jpeg_quality=cell.jpeg_quality, light_gain=cell.exposure, white_balance_bgr=cell.white_balance,
                          motion_blur_px=cell.blur_px, motion_blur_angle_deg=30.0, distortion=dist)
    colour = BORDERS[cell.border]
    platform = PlatformConfig(height_m=0.5 if cell.sides else 0.0, border_m=BORDER_M if colour else 0.0,
                              border_bgr=colour or (225, 225, 225))
    model = CameraModel(width=camera.width, height=camera.height, hfov_rad=math.radians(camera.hfov_deg),
                        K=tuple(camera.intrinsics().ravel()), dist=dist, mount_body_m=camera.mount_body_m)
    return camera, platform, model


def score(cell: Cell, n: int = 20, seed: int = 0, detection: DetectionConfig | None = None,
          detector: PlatformDetector | None = None) -> Score:
    """The cell's frames scored; by default with a detector of `detection` given the cell's calibration."""
    camera, platform, model = camera_configs(cell)
    renderer = DownwardCamera(camera, platform, seed)
    if detector is None:
        detector = PlatformDetector(detection or DetectionConfig(), lens=model.lens())
    geometry = Geometry(model)
    rng = np.random.default_rng([seed, int(cell.height_m * 100), int(cell.yaw_rel_deg)])
    K, dist = camera.intrinsics(), np.array(DISTORTION if cell.distorted else (0.0, 0.0, 0.0, 0.0))
    px_errors, m_errors, detected = [], [], 0
    deck_top_z = -platform.height_m
    for _ in range(n):
        offset, roll, pitch, yaw, p_body, pose = _whole_view(renderer, cell, rng, deck_top_z)
        image = renderer.render(p_body, roll, pitch, yaw, pose)
        truth = _distort(renderer.project(pose.p_world_top, p_body, roll, pitch, yaw), K, dist)
        found = detector.detect(image, expected_area_px=geometry.expected_area_px(cell.height_m, platform.size_m))
        if found is None or found.clipped:
            continue
        detected += 1
        px_errors.append(math.dist(found.centroid_px, truth))
        p_level = geometry.platform_level(found.centroid_px, cell.height_m, roll, pitch, True)
        c, s = math.cos(yaw), math.sin(yaw)
        true_level = (c * offset[0] + s * offset[1], -s * offset[0] + c * offset[1])
        m_errors.append(math.dist(p_level[:2], true_level))
    p = (lambda values, q: float(np.percentile(values, q)) if values else math.inf)
    return Score(cell, n, detected, p(px_errors, 50), p(px_errors, 95), p(m_errors, 95))


def _whole_view(renderer: DownwardCamera, cell: Cell, rng: np.random.Generator, deck_top_z: float):
    """A drone pose at the cell's height with the whole deck in view (4 px inside the image), drawn again
    until it is: the deck's centre near the camera's nadir, the drone tilted by up to MAX_TILT_RAD."""
    c = renderer.config
    for _ in range(200):
        roll, pitch = rng.uniform(-MAX_TILT_RAD, MAX_TILT_RAD, 2)
        yaw = float(rng.uniform(-math.pi, math.pi))
        offset_level = np.array(c.mount_body_m[:2]) + rng.uniform(-0.12, 0.12, 2) * cell.height_m
        cy, sy = math.cos(yaw), math.sin(yaw)
        offset = (cy * offset_level[0] - sy * offset_level[1], sy * offset_level[0] + cy * offset_level[1])
        p_body = np.array([-offset[0], -offset[1], deck_top_z - cell.height_m])
        pose = PlatformPose(0.0, 0.0, yaw + math.radians(cell.yaw_rel_deg), -deck_top_z)
        corners = [renderer.project(p, p_body, roll, pitch, yaw) for p in pose.corners_world(renderer.platform.size_m)]
        if all(uv is not None and 4 <= uv[0] <= c.width - 5 and 4 <= uv[1] <= c.height - 5 for uv in corners):
            return offset, float(roll), float(pitch), yaw, p_body, pose
    raise ValueError(f"{cell.label()}: the deck does not fit in the view at {cell.height_m} m")


def _distort(uv: tuple[float, float], K: np.ndarray, dist: np.ndarray) -> tuple[float, float]:
    """A pinhole pixel moved as OpenCV's lens model moves it (radial k1, k2; tangential p1, p2)."""
    x, y = (uv[0] - K[0, 2]) / K[0, 0], (uv[1] - K[1, 2]) / K[1, 1]
    k1, k2, p1, p2 = dist[:4]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return float(xd * K[0, 0] + K[0, 2]), float(yd * K[1, 1] + K[1, 2])


def main(argv: list[str] | None = None) -> int:
    """`python -m sitl_mock.lab.detection_matrix [--grid] [--frames N]`: one line per cell."""
    import argparse
    import time

    parser = argparse.ArgumentParser(prog="python -m sitl_mock.lab.detection_matrix", description=__doc__.split("\n")[0])
    parser.add_argument("--grid", action="store_true", help="every combination (3888 cells), not one factor at a time")
    parser.add_argument("--frames", type=int, default=20, help="frames per cell (default 20)")
    args = parser.parse_args(argv)
    cells = list(full_grid()) if args.grid else list(ONE_AT_A_TIME)
    worst, t0 = None, time.perf_counter()
    print(f"{len(cells)} cells x {args.frames} frames, 640x480, grass, sensor noise; default detector")
    skipped = 0
    for cell in cells:
        try:
            s = score(cell, args.frames)
        except ValueError:                       # e.g. a 1 m deck turned 45 deg does not fit in view at 0.8 m
            skipped += 1
            print(f"   n/a  the deck does not fit in the view: {cell.label()}", flush=True)
            continue
        print(f"{s.rate:6.1%}  p50 {s.p50_px:5.2f} px  p95 {s.p95_px:5.2f} px  p95 {100 * s.p95_m:5.1f} cm  {cell.label()}",
              flush=True)
        worst = s if worst is None or (s.rate, -s.p95_px) < (worst.rate, -worst.p95_px) else worst
    print(f"worst cell: {worst.rate:.1%} detected, p95 {worst.p95_px:.2f} px: {worst.cell.label()}; "
          f"{skipped} cells where the deck cannot fit; {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
