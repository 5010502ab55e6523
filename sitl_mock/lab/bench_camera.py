"""Render-time benchmark of the downward camera on one core.

Usage: python -m sitl_mock.lab.bench_camera [n_frames]
"""
from __future__ import annotations

import math
import sys
import time

import cv2
import numpy as np

from sitl_mock.sim.camera import CameraConfig, DownwardCamera
from sitl_mock.sim.platform import PlatformPose


def bench_render(n_frames: int = 300) -> dict:
    """Median / p99 / max ms per frame over a descent from 5 m to 0.5 m above the deck, with tilt.

    OpenCV is pinned to one thread for the measurement (and restored after), so the
    numbers are per core, as the simulator budget assumes.
    """
    camera = DownwardCamera(CameraConfig(), seed=0)  # texture generation is not part of the frame time
    threads_before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        times_ms = []
        for i in range(n_frames):
            s = i / max(n_frames - 1, 1)
            t_s = i / camera.config.rate_hz
            height_above_deck_m = 5.0 - 4.5 * s
            deck = PlatformPose(north=1.0 * t_s, east=0.3 * t_s, yaw=0.2 * t_s)
            # Circle around the deck, wider when high, so it is seen whole, partly and off-centre.
            offset_m = 0.4 * height_above_deck_m
            p_world_body = [
                deck.north + offset_m * math.cos(7.0 * s),
                deck.east + offset_m * math.sin(7.0 * s),
                -deck.height_m - height_above_deck_m,
            ]
            roll = math.radians(8.0) * math.sin(11.0 * s)
            pitch = math.radians(6.0) * math.cos(9.0 * s)
            yaw = 0.2 * t_s + math.radians(30.0) * math.sin(3.0 * s)
            t0 = time.perf_counter()
            camera.render(p_world_body, roll, pitch, yaw, deck)
            times_ms.append((time.perf_counter() - t0) * 1e3)
    finally:
        cv2.setNumThreads(threads_before)
    times = np.array(times_ms)
    return {
        "n_frames": n_frames,
        "size": f"{camera.config.width}x{camera.config.height}",
        "median_ms": float(np.median(times)),
        "p99_ms": float(np.percentile(times, 99)),
        "max_ms": float(times.max()),
    }


if __name__ == "__main__":
    result = bench_render(int(sys.argv[1]) if len(sys.argv) > 1 else 300)
    print(
        f"render {result['size']}, {result['n_frames']} frames, 1 thread: "
        f"median {result['median_ms']:.2f} ms, p99 {result['p99_ms']:.2f} ms, max {result['max_ms']:.2f} ms"
    )
