"""The deck's tags (companion.core.markers): accuracy and time per height, and red tarps against the track.

Usage: python -m sitl_mock.lab.bench_markers [frames|tarps|all]

frames: the marker deck (sitl_mock.sim.platform, `markers`) seen from 0.3-8 m
above its top; per height 32 frames, seeded: the deck's heading over the whole
circle, the body within +-0.15 m x height of above the deck centre (the camera
is 0.15 m ahead), roll and pitch within +-5 deg, grass and asphalt, sensor
noise, and half the frames JPEG-coded at quality 80 (4:2:0). Truth:
``DownwardCamera.project`` of the deck-top centre, the height and the heading.
Times: one OpenCV thread, the whole frame and a region of interest (the deck's
projected corners grown by half its size, as the pipeline's search box).

tarps: lockstep flights (sitl_mock.lab.harness), one landing each, the deck
driving north at 0.5 m/s past a red tarp lying 1.4 m beside its path at 8 m,
so that it passes through the view while the drone tracks the deck. Per tarp
size and red, for `default` (colour, the plain deck) and `markers` (fused, the
marker deck): how often the tracked estimate is captured by the tarp (0.5 s or
more within 0.6 m of the tarp's centre and 1 m or more from the deck's), and
touchdowns off the deck, landings (in 45 s) and re-localizations. Tarps: 0.5, 1.0 and 2.0 m squares and a 1 x 2 m
strip in the deck's red, and 1 m squares in a darker and an orange red, each
turned 0.3 rad; two seeds each.
"""
from __future__ import annotations

import math
import sys
import time

import cv2
import numpy as np

from companion.config import load_config
from companion.core.cycle_mission import CycleConfig
from companion.core.geometry import CameraModel, Geometry
from companion.core.markers import MarkerConfig, MarkerDetector
from sitl_mock.lab.harness import run_flight
from sitl_mock.sim.camera import GROUND_TEXTURES, CameraConfig, DownwardCamera, GroundDistractor
from sitl_mock.sim.platform import PlatformConfig, PlatformPose
from sitl_mock.sim.scenario import Scenario
from sitl_mock.sim.ugv import UgvConfig
from sitl_mock.sim.world import WorldConfig

HEIGHTS_M = (0.3, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0)
_FRAMES_PER_HEIGHT = 32
_DECK_TOP_M = PlatformConfig().height_m
DECK_RED, DARK_RED, ORANGE_RED = (30, 30, 200), (25, 25, 140), (30, 70, 220)
# (name, size along, aspect, colour): the deck's size and red, smaller, larger, a strip, other reds.
TARPS = (("0.5 m square, deck red", 0.5, 1.0, DECK_RED), ("1.0 m square, deck red", 1.0, 1.0, DECK_RED),
         ("2.0 m square, deck red", 2.0, 1.0, DECK_RED), ("1.0 x 2.0 m, deck red", 1.0, 2.0, DECK_RED),
         ("1.0 m square, dark red", 1.0, 1.0, DARK_RED), ("1.0 m square, orange red", 1.0, 1.0, ORANGE_RED))
TARP_AT_NE = (8.0, 1.4)
_CAPTURE_RADIUS_M, _CAPTURE_CLEAR_M, _CAPTURE_S = 0.6, 1.0, 0.5


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def bench_frames(seed: int = 0) -> list[dict]:
    detector = MarkerDetector(MarkerConfig(), CameraModel(), PlatformConfig().size_m)
    geometry = Geometry(CameraModel())
    rng = np.random.default_rng(seed)
    cameras = {(texture, q): DownwardCamera(CameraConfig(ground_texture=texture, jpeg_quality=q),
                                            PlatformConfig(markers=True), seed=seed)
               for texture in GROUND_TEXTURES for q in (0, 80)}
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    rows = []
    try:
        for h in HEIGHTS_M:
            found, centre_px, height_rel, heading_rad, whole_ms, roi_ms = 0, [], [], [], [], []
            for i in range(_FRAMES_PER_HEIGHT):
                camera = list(cameras.values())[i % len(cameras)]
                yaw = rng.uniform(-math.pi, math.pi)
                roll, pitch = rng.uniform(-math.radians(5), math.radians(5), 2)
                off = rng.uniform(-0.15 * h, 0.15 * h, 2)
                body = (off[0] - 0.15, off[1], -_DECK_TOP_M - h)
                deck = PlatformPose(0.0, 0.0, yaw)
                frame = camera.render(body, roll, pitch, 0.0, deck)
                truth = camera.project(deck.p_world_top, body, roll, pitch, 0.0)
                t0 = time.perf_counter()
                d = detector.detect(frame)
                whole_ms.append(1e3 * (time.perf_counter() - t0))
                corners = [camera.project(p, body, roll, pitch, 0.0) for p in deck.corners_world(1.0)]
                us, vs = zip(*corners)
                grow = 0.5 * max(max(us) - min(us), max(vs) - min(vs))
                box = (min(us) - grow, min(vs) - grow, max(us) + grow, max(vs) + grow)
                t0 = time.perf_counter()
                detector.detect(frame, search_box=box)
                roi_ms.append(1e3 * (time.perf_counter() - t0))
                if d is None:
                    continue
                found += 1
                centre_px.append(math.dist(d.centroid_px, truth))
                height = geometry.height_of(d.deck_cam_m, roll, pitch)
                height_rel.append(abs(height - h) / h)
                heading_rad.append(abs(_wrap(geometry.heading_of(d.centroid_px, d.forward_px, height, roll, pitch)
                                             - yaw)))
            rows.append({"height_m": h, "found": found, "frames": _FRAMES_PER_HEIGHT,
                         "centre_px": _stats(centre_px), "height_rel": _stats(height_rel),
                         "heading_rad": _stats(heading_rad), "whole_ms": _stats(whole_ms), "roi_ms": _stats(roi_ms)})
    finally:
        cv2.setNumThreads(threads)
    return rows


def _stats(values: list[float]) -> tuple[float, float]:
    return (float(np.median(values)), float(np.percentile(values, 99))) if values else (math.nan, math.nan)


def format_frames(rows: list[dict]) -> str:
    out = [f"{'height':>6s} {'read':>6s} {'centre px med/p99':>18s} {'height % med/p99':>17s} "
           f"{'heading deg med/p99':>20s} {'whole ms med/p99':>17s} {'roi ms med/p99':>15s}"]
    for r in rows:
        c, h, y, w, roi = r["centre_px"], r["height_rel"], r["heading_rad"], r["whole_ms"], r["roi_ms"]
        out.append(f"{r['height_m']:6.1f} {r['found']:3d}/{r['frames']:<2d} {c[0]:8.2f} / {c[1]:6.2f} "
                   f"{100 * h[0]:7.1f} / {100 * h[1]:6.1f} {math.degrees(y[0]):9.2f} / {math.degrees(y[1]):7.2f} "
                   f"{w[0]:7.2f} / {w[1]:6.2f} {roi[0]:6.2f} / {roi[1]:6.2f}")
    return "\n".join(out)


def _captured(rows, tarp_ne: tuple[float, float]) -> bool:
    """Was the tracked estimate at the tarp, and clear of the deck, for _CAPTURE_S or more?"""
    since = None
    for r in rows:
        at_tarp = (r.platform_est_n is not None
                   and math.hypot(r.platform_est_n - tarp_ne[0], r.platform_est_e - tarp_ne[1]) < _CAPTURE_RADIUS_M
                   and math.hypot(r.platform_est_n - r.ugv_n, r.platform_est_e - r.ugv_e) > _CAPTURE_CLEAR_M)
        if not at_tarp:
            since = None
        elif since is None:
            since = r.t
        elif r.t - since >= _CAPTURE_S:
            return True
    return False


def bench_tarps(seeds: tuple[int, ...] = (1, 2)) -> list[dict]:
    cycles = CycleConfig(attempts=1, land_after_s=14.0, land_after="takeoff", rest_s=1.0)
    configs = {"default": (load_config("default"), False), "markers": (load_config("markers"), True)}
    rows = []
    for tarp_name, size, aspect, bgr in TARPS:
        tarp = GroundDistractor(*TARP_AT_NE, size_m=size, yaw_rad=0.3, color_bgr=bgr, aspect=aspect)
        for name, (config, markers) in configs.items():
            captures = off_deck = landed = relocalizations = 0
            for seed in seeds:
                scenario = Scenario(world=WorldConfig(ugv=UgvConfig(trajectory="linear", v_mps=0.5),
                                                      platform=PlatformConfig(markers=markers)),
                                    camera=CameraConfig(distractor=tarp))
                result = run_flight(scenario, config, cycles, seed=seed, max_sim_s=45.0, keep_trace=True)
                captures += _captured(result.trace, TARP_AT_NE)
                off_deck += result.ground_touchdowns
                landed += sum(a.success for a in result.attempts)
                relocalizations += result.relocalizations
            rows.append({"tarp": tarp_name, "config": name, "flights": len(seeds),
                         "captured": captures, "off_deck": off_deck, "landed": landed,
                         "relocalizations": relocalizations})
    return rows


def format_tarps(rows: list[dict]) -> str:
    out = [f"{'tarp':>26s} {'config':>8s} {'captured':>9s} {'off deck':>9s} {'landed':>7s} {'re-loc':>6s}"]
    for r in rows:
        out.append(f"{r['tarp']:>26s} {r['config']:>8s} {r['captured']:5d}/{r['flights']:<3d} "
                   f"{r['off_deck']:9d} {r['landed']:4d}/{r['flights']:<2d} {r['relocalizations']:6d}")
    return "\n".join(out)


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else "all"
    if what not in ("frames", "tarps", "all"):
        sys.exit("usage: python -m sitl_mock.lab.bench_markers [frames|tarps|all]")
    if what in ("frames", "all"):
        print(format_frames(bench_frames()))
    if what in ("tarps", "all"):
        print(format_tarps(bench_tarps()))
