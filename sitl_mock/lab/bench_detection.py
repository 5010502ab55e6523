"""Accuracy and speed of the companion's deck detector on rendered frames, per method and centroid mode.

Usage: python -m sitl_mock.lab.bench_detection [n_deck_frames]   (accuracy table, then speed)
       python -m sitl_mock.lab.bench_detection --steps            (where the time goes, per function)

Frames (seeded, both ground textures, sensor noise on): heights 0.8-6 m above
the deck top, roll and pitch within +-10 deg, any yaw of drone and deck, and
the deck's centre placed anywhere in the image or beyond its border. Each
frame is either "whole" (every deck-top corner at least _WHOLE_MARGIN_PX
inside the image) or "partial" (a corner outside the image, yet at least
_PARTIAL_MIN_VISIBLE_PX of the top in view); poses in between are redrawn.
The truth is ``DownwardCamera.project`` of the deck-top centre. Negative sets:
ground only, and ground with a red square tarp (GroundDistractor) in view,
the latter also with the expected deck area the caller would pass.
"""
from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass

import cv2
import numpy as np

from companion.core.detection import Detection, DetectionConfig, PlatformDetector, box_around

from sitl_mock.sim.camera import GROUND_TEXTURES, CameraConfig, DownwardCamera, GroundDistractor
from sitl_mock.sim.platform import PlatformConfig, PlatformPose

VARIANTS = {
    "contours+diagonals": DetectionConfig(method="contours", centroid="diagonals"),
    "contours+moments": DetectionConfig(method="contours", centroid="moments"),
    "hough+diagonals": DetectionConfig(method="hough", centroid="diagonals"),
    "hough+moments": DetectionConfig(method="hough", centroid="moments"),
    # The paper's mask keeps every red pixel, so the box's shaded sides join the top.
    "hough+moments, all red": DetectionConfig(method="hough", centroid="moments", split_shaded_sides=False),
}

_HEIGHT_RANGE_M = (0.8, 6.0)  # above the deck top
_MAX_TILT_RAD = math.radians(10.0)
_WHOLE_MARGIN_PX = 4.0
_PARTIAL_MIN_VISIBLE_PX = 300.0
_PARTIAL_SHARE = 1.0 / 3.0
_CENTRE_OVERSHOOT = 0.35  # partial frames: deck centre up to this fraction of the image size beyond the border
_WORLD_SPREAD_M = 50.0  # drone position varies so the ground under the deck does too
_DISTRACTOR_SIZES_M = (0.6, 1.0, 1.5)


@dataclass(frozen=True)
class _Frame:
    image: np.ndarray
    kind: str  # "whole", "partial", "empty" or "distractor"
    truth_px: tuple[float, float] | None
    expected_area_px: float  # (f * size / height)^2: what a caller knowing its height above the deck expects


def _expected_area_px(camera: DownwardCamera, height_above_deck_m: float) -> float:
    return (camera.config.focal_px * camera.platform.size_m / height_above_deck_m) ** 2


def _random_attitude(rng: np.random.Generator) -> tuple[float, float, float]:
    roll, pitch = rng.uniform(-_MAX_TILT_RAD, _MAX_TILT_RAD, 2)
    return float(roll), float(pitch), float(rng.uniform(-math.pi, math.pi))


def _point_on_plane_seen_at(camera, p_world_body, attitude, uv, plane_z_m) -> np.ndarray | None:
    """The world point at depth plane_z_m (NED z) that projects to pixel uv, or None if the ray misses it."""
    p_world_cam, R_world_cam = camera.camera_pose(p_world_body, *attitude)
    ray_world = R_world_cam @ np.linalg.solve(camera.config.intrinsics(), [uv[0], uv[1], 1.0])
    if ray_world[2] <= 1e-6:
        return None
    return p_world_cam + ray_world * (plane_z_m - p_world_cam[2]) / ray_world[2]


def _classify(corners_px: np.ndarray, width: int, height: int) -> str | None:
    lo, hi = _WHOLE_MARGIN_PX, np.array([width - 1, height - 1]) - _WHOLE_MARGIN_PX
    if np.all((corners_px >= lo) & (corners_px <= hi)):
        return "whole"
    if np.all((corners_px >= 0.0) & (corners_px <= [width - 1, height - 1])):
        return None  # grazing the border: neither clearly whole nor clearly cut
    image = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], np.float32)
    visible_px, _ = cv2.intersectConvexConvex(corners_px.astype(np.float32), image)
    return "partial" if visible_px >= _PARTIAL_MIN_VISIBLE_PX else None


def _deck_frame(camera: DownwardCamera, rng: np.random.Generator, kind: str) -> _Frame:
    c = camera.config
    size = np.array([c.width, c.height], float)
    while True:
        h = float(rng.uniform(*_HEIGHT_RANGE_M))
        attitude = _random_attitude(rng)
        p_world_body = np.array([*rng.uniform(-_WORLD_SPREAD_M, _WORLD_SPREAD_M, 2), -camera.platform.height_m - h])
        overshoot = _CENTRE_OVERSHOOT if kind == "partial" else 0.0
        uv = rng.uniform(-overshoot, 1.0 + overshoot, 2) * size
        centre = _point_on_plane_seen_at(camera, p_world_body, attitude, uv, -camera.platform.height_m)
        if centre is None:
            continue
        pose = PlatformPose(float(centre[0]), float(centre[1]), float(rng.uniform(-math.pi, math.pi)), camera.platform.height_m)
        corners = [camera.project(p, p_world_body, *attitude) for p in pose.corners_world(camera.platform.size_m)]
        if any(p is None for p in corners) or _classify(np.array(corners), c.width, c.height) != kind:
            continue
        image = camera.render(p_world_body, *attitude, pose)
        truth = camera.project(pose.p_world_top, p_world_body, *attitude)
        return _Frame(image, kind, truth, _expected_area_px(camera, h))


def _negative_frame(camera: DownwardCamera, rng: np.random.Generator, kind: str, seed: int) -> _Frame:
    """Ground only; for "distractor" a red square lies on the ground somewhere in view."""
    c = camera.config
    h = float(rng.uniform(*_HEIGHT_RANGE_M))
    attitude = _random_attitude(rng)
    p_world_body = np.array([*rng.uniform(-_WORLD_SPREAD_M, _WORLD_SPREAD_M, 2), -camera.platform.height_m - h])
    far_away = PlatformPose(p_world_body[0] + 1e3, p_world_body[1] + 1e3, 0.0, camera.platform.height_m)
    if kind == "distractor":
        uv = rng.uniform(0.15, 0.85, 2) * [c.width, c.height]
        spot = _point_on_plane_seen_at(camera, p_world_body, attitude, uv, 0.0)
        tarp = GroundDistractor(
            float(spot[0]), float(spot[1]), float(rng.choice(_DISTRACTOR_SIZES_M)), float(rng.uniform(-math.pi, math.pi))
        )
        camera = DownwardCamera(CameraConfig(ground_texture=c.ground_texture, distractor=tarp), camera.platform, seed)
    return _Frame(camera.render(p_world_body, *attitude, far_away), kind, None, _expected_area_px(camera, h))


def make_frames(n_deck: int = 600, n_negative: int = 100, seed: int = 0) -> list[_Frame]:
    """The seeded frame set: n_deck deck frames (a third partial), n_negative each of empty and distractor."""
    rng = np.random.default_rng(seed)
    cameras = [DownwardCamera(CameraConfig(ground_texture=t), PlatformConfig(), seed) for t in GROUND_TEXTURES]
    frames = []
    for i in range(n_deck):
        kind = "partial" if rng.random() < _PARTIAL_SHARE else "whole"
        frames.append(_deck_frame(cameras[i % len(cameras)], rng, kind))
    for kind in ("empty", "distractor"):
        for i in range(n_negative):
            frames.append(_negative_frame(cameras[i % len(cameras)], rng, kind, seed))
    return frames


def _error_px(d: Detection, truth: tuple[float, float]) -> float:
    return math.hypot(d.centroid_px[0] - truth[0], d.centroid_px[1] - truth[1])


def _evaluate(config: DetectionConfig, frames: list[_Frame]) -> dict:
    detector = PlatformDetector(config)
    times_ms, errors_px = [], []
    counts = dict.fromkeys(
        ("whole", "whole_found", "whole_found_known_area", "whole_flagged_clipped", "partial", "partial_found",
         "partial_flagged_clipped", "empty", "empty_fp", "distractor", "distractor_fp", "distractor_fp_known_area"),
        0,
    )
    for frame in frames:
        t0 = time.perf_counter()
        d = detector.detect(frame.image)
        times_ms.append((time.perf_counter() - t0) * 1e3)
        counts[frame.kind] += 1
        known = detector.detect(frame.image, expected_area_px=frame.expected_area_px)
        if frame.kind == "whole":
            if d is not None and not d.clipped:
                counts["whole_found"] += 1
                errors_px.append(_error_px(d, frame.truth_px))
            counts["whole_flagged_clipped"] += d is not None and d.clipped
            counts["whole_found_known_area"] += known is not None and not known.clipped
        elif frame.kind == "partial":
            counts["partial_found"] += d is not None
            counts["partial_flagged_clipped"] += d is not None and d.clipped
        elif frame.kind == "empty":
            counts["empty_fp"] += d is not None
        else:
            counts["distractor_fp"] += d is not None
            counts["distractor_fp_known_area"] += known is not None
    errors, times = np.array(errors_px), np.array(times_ms)

    def rate(hits: str, total: str) -> float:
        return counts[hits] / counts[total] if counts[total] else float("nan")

    return {
        "whole_detection_rate": rate("whole_found", "whole"),
        "whole_detection_rate_known_area": rate("whole_found_known_area", "whole"),
        "whole_flagged_clipped_rate": rate("whole_flagged_clipped", "whole"),
        "median_error_px": float(np.median(errors)) if errors.size else float("nan"),
        "p99_error_px": float(np.percentile(errors, 99)) if errors.size else float("nan"),
        "max_error_px": float(errors.max()) if errors.size else float("nan"),
        "partial_detection_rate": rate("partial_found", "partial"),
        "partial_flagged_clipped_rate": rate("partial_flagged_clipped", "partial_found"),
        "empty_fp_rate": rate("empty_fp", "empty"),
        "distractor_fp_rate": rate("distractor_fp", "distractor"),
        "distractor_fp_rate_known_area": rate("distractor_fp_known_area", "distractor"),
        "median_ms": float(np.median(times)),
        "p99_ms": float(np.percentile(times, 99)),
        "counts": counts,
    }


def bench_detection(n_deck: int = 600, n_negative: int = 100, seed: int = 0) -> dict:
    """{variant name: metrics} over one frame set; OpenCV on one thread for the timings (restored after)."""
    frames = make_frames(n_deck, n_negative, seed)
    threads_before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return {name: _evaluate(config, frames) for name, config in VARIANTS.items()}
    finally:
        cv2.setNumThreads(threads_before)


def format_table(results: dict) -> str:
    head = (
        f"{'variant':24s} {'det':>6s} {'det|A':>6s} {'med px':>7s} {'p99 px':>7s} {'max px':>7s} "
        f"{'part det':>8s} {'clip flg':>8s} {'FP empty':>8s} {'FP tarp':>7s} {'FP tarp|A':>9s} {'ms med':>6s} {'ms p99':>6s}"
    )
    rows = [head]
    for name, r in results.items():
        rows.append(
            f"{name:24s} {r['whole_detection_rate']:6.1%} {r['whole_detection_rate_known_area']:6.1%} "
            f"{r['median_error_px']:7.2f} {r['p99_error_px']:7.2f} {r['max_error_px']:7.2f} "
            f"{r['partial_detection_rate']:8.1%} {r['partial_flagged_clipped_rate']:8.1%} {r['empty_fp_rate']:8.1%} "
            f"{r['distractor_fp_rate']:7.1%} {r['distractor_fp_rate_known_area']:9.1%} {r['median_ms']:6.2f} {r['p99_ms']:6.2f}"
        )
    counts = next(iter(results.values()))["counts"]
    rows.append(
        f"frames: {counts['whole']} whole, {counts['partial']} partial, {counts['empty']} empty, "
        f"{counts['distractor']} with a red tarp; |A = given the expected deck area; errors over whole-deck detections"
    )
    return "\n".join(rows)


def paper_reference(bgr: np.ndarray, config: DetectionConfig = DetectionConfig()) -> tuple[float, float] | None:
    """The paper's published pipeline, as its repository describes it, written here from that description
    (for timing beside ours): HSV threshold, contours, approxPolyDP to four vertices, centroid from moments."""
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    red = cv2.bitwise_or(cv2.inRange(hsv, (0, config.sat_min, config.val_min), (config.hue_low_max, 255, 255)),
                         cv2.inRange(hsv, (config.hue_high_min, config.sat_min, config.val_min), (179, 255, 255)))
    contours, _ = cv2.findContours(red, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    best, best_area = None, 0.0
    for contour in contours:
        area = cv2.contourArea(contour)
        if area < config.min_area_px or area <= best_area:
            continue
        polygon = cv2.approxPolyDP(contour, 0.02 * cv2.arcLength(contour, True), True)
        if len(polygon) == 4:
            m = cv2.moments(polygon)
            best, best_area = (m["m10"] / m["m00"], m["m01"] / m["m00"]), area
    return best


_TIMING_REPEATS = 5  # each frame timed this many times, the least kept: its cost when nothing preempts it


def _least_ms(run, repeats: int = _TIMING_REPEATS) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best


def speed_frames(n: int = 300, seed: int = 1) -> list[tuple[_Frame, tuple[float, float, float, float] | None]]:
    """Whole-deck frames above 1.5 m (textured ground, tilt, noise), each with the search box a tracking
    pipeline would pass (None where the whole-frame search finds no deck): the last detection's box grown as the pipeline grows it
    (detection.roi_grow of its size, at least roi_margin_px), the deck moved by 4 px between frames (0.24 m/s at 4 m, one 60 Hz frame)."""
    detector = PlatformDetector(DetectionConfig())
    out = []
    for f in make_frames(n, 0, seed):
        if f.kind != "whole" or not f.expected_area_px < _area_at_m(1.5):
            continue
        found = detector.detect(f.image, f.expected_area_px)
        if found is None:
            out.append((f, None))
            continue
        u0, v0, u1, v1 = box_around(found, detector.config.roi_grow, detector.config.roi_margin_px)
        shift = 4.0
        out.append((f, (u0 + shift, v0 - shift, u1 + shift, v1 - shift)))
    return out


def bench_speed(n: int = 300, seed: int = 1) -> dict:
    """Median and p99 ms a frame, one core, on speed_frames: the paper's reference, our whole-frame search,
    and ours tracking (searching near the last detection). Each frame's time is the least of
    _TIMING_REPEATS runs, the reference's and ours interleaved, so the figures and their ratio hold on a
    machine that other work shares."""
    frames = speed_frames(n, seed)
    detector = PlatformDetector(DetectionConfig())
    threads_before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    times = {"paper reference (whole frame)": [], "ours, whole frame": [], "ours, tracking": []}
    try:
        for f, box in frames:
            times["paper reference (whole frame)"].append(_least_ms(lambda: paper_reference(f.image)))
            times["ours, whole frame"].append(_least_ms(lambda: detector.detect(f.image, f.expected_area_px)))
            if box is not None:
                times["ours, tracking"].append(_least_ms(lambda: detector.detect(f.image, f.expected_area_px,
                                                                                 search_box=box)))
    finally:
        cv2.setNumThreads(threads_before)
    return {name: (float(np.median(t)), float(np.percentile(t, 99)), len(t)) for name, t in times.items()}


def profile_steps(n: int = 300, seed: int = 1, top: int = 18) -> str:
    """Where the time goes: cProfile of our whole-frame search and of tracking on speed_frames, one core, as
    microseconds a frame per function (its own time: OpenCV calls by name, Python functions by line).
    cProfile adds about a microsecond to every Python call, so Python-heavy steps read high."""
    import cProfile
    import pstats

    frames = speed_frames(n, seed)
    detector = PlatformDetector(DetectionConfig())
    threads_before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    out = []
    try:
        for name, run in (("whole frame", lambda f, box: detector.detect(f.image, f.expected_area_px)),
                          ("tracking", lambda f, box: detector.detect(f.image, f.expected_area_px, search_box=box))):
            profiler = cProfile.Profile()
            profiler.enable()
            for f, box in frames:
                if box is not None or name == "whole frame":
                    run(f, box)
            profiler.disable()
            stats = pstats.Stats(profiler).stats
            total = sum(tt for _, _, tt, _, _ in stats.values())
            rows = sorted(((tt, nc, fn) for fn, (_, nc, tt, _, _) in stats.items()), reverse=True)[:top]
            count = sum(box is not None or name == "whole frame" for _, box in frames)
            out.append(f"{name}: {1e6 * total / count:.0f} us a frame under cProfile, {count} frames")
            for tt, nc, (file, line, func) in rows:
                where = func if file == "~" else f"{file.rsplit('/', 1)[-1]}:{line} {func}"
                out.append(f"  {1e6 * tt / count:7.1f} us  {nc / count:5.1f} calls  {where}")
    finally:
        cv2.setNumThreads(threads_before)
    return "\n".join(out)


def _area_at_m(height_m: float) -> float:
    f = CameraConfig().focal_px
    return (f * PlatformConfig().size_m / height_m) ** 2


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["--steps"]:
        print(profile_steps())
        return 0
    print(format_table(bench_detection(int(args[0]) if args else 600)))
    print()
    print(format_speed(bench_speed()))
    return 0


def format_speed(speed: dict) -> str:
    reference = speed["paper reference (whole frame)"][0]
    rows = [f"{name:30s} median {median:5.2f} ms  p99 {p99:5.2f} ms  ({median / reference:4.2f} x the reference)  "
            f"{count} frames" for name, (median, p99, count) in speed.items()]
    load = os.getloadavg()
    rows.append(f"one OpenCV thread, least of {_TIMING_REPEATS} runs a frame; load average "
                f"{load[0]:.1f} {load[1]:.1f} {load[2]:.1f} on {os.cpu_count()} cores")
    return "\n".join(rows)


if __name__ == "__main__":
    raise SystemExit(main())
