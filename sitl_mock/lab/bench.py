"""Simulator speed figures: `python -m sitl_mock.lab.bench` (or `make bench`).

Prints the cost of one world + autopilot step, of one rendered 640x480 frame,
how many times faster than real time world + autopilot + renderer run
together at the camera's 60 Hz, on one core of this machine, and the whole
lockstep loop's real-time factor with its time per frame by part
(`sitl_mock.lab.bench_lockstep`). Timings are
wall-clock and so depend on what else the machine is doing: report the
median of a few runs and name the machine.
"""
from __future__ import annotations

import argparse
import os
import platform
import time

import cv2
import numpy as np

from companion.config import load_config
from companion.core.mission import State
from companion.core.pipeline import Observation, Pipeline, Telemetry
from sitl_mock.sim.autopilot import Arm, Autopilot, Frame, Mode, PositionTarget, SetMode, Takeoff
from sitl_mock.lab.bench_camera import bench_render
from sitl_mock.lab.bench_lockstep import bench_lockstep, report
from sitl_mock.sim.camera import DownwardCamera
from sitl_mock.sim.scenario import Scenario
from sitl_mock.sim.world import World

PHYSICS_DT = 1 / 120
VEL_ONLY = 0b0000_1101_1100_0111


def _flying(scenario: Scenario) -> Autopilot:
    ap = Autopilot(World(scenario.world), scenario.autopilot)
    ap.command(SetMode(Mode.GUIDED))
    ap.command(Arm())
    ap.command(Takeoff(4.0))
    for _ in range(int(6 / PHYSICS_DT)):
        ap.step(PHYSICS_DT)
    return ap


def bench_step(seconds: float = 60.0) -> dict:
    """World + autopilot cost per physics step while tracking with velocity setpoints."""
    ap = _flying(Scenario())
    n = int(seconds / PHYSICS_DT)
    t0 = time.perf_counter()
    for i in range(n):
        if i % 12 == 0:
            ap.set_position_target(PositionTarget(Frame.BODY_NED, VEL_ONLY, velocity=(0.5, 0.1 * np.sin(i / 100), 0.0)))
        ap.step(PHYSICS_DT)
    wall = time.perf_counter() - t0
    return {"step_us": wall / n * 1e6, "steps": n}


def bench_realtime_ratio(seconds: float = 30.0) -> dict:
    """World + autopilot at 120 Hz and the renderer at 60 Hz, as the mock runs them."""
    scenario = Scenario()
    ap = _flying(scenario)
    cam = DownwardCamera(scenario.camera, scenario.world.platform, seed=0)
    steps_per_frame = int(round(1 / (scenario.camera.rate_hz * PHYSICS_DT)))
    n = int(seconds / PHYSICS_DT)
    t0 = time.perf_counter()
    for i in range(n):
        if i % 12 == 0:
            ap.set_position_target(PositionTarget(Frame.BODY_NED, VEL_ONLY, velocity=(0.5, 0.0, 0.0)))
        ap.step(PHYSICS_DT)
        if i % steps_per_frame == 0:
            s = ap.world.truth
            cam.render(s.p_world, s.roll, s.pitch, s.yaw, ap.world.deck_pose())
    wall = time.perf_counter() - t0
    return {"sim_s": seconds, "wall_s": wall, "x_realtime": seconds / wall}


def bench_pipeline_step(config_name: str = "default", n_frames: int = 300) -> dict:
    """One companion pipeline step (detection, geometry, prediction, control, mission) on rendered frames."""
    scenario = Scenario()
    ap = _flying(scenario)
    cam = DownwardCamera(scenario.camera, scenario.world.platform, seed=0)
    pipeline = Pipeline(load_config(config_name), state=State.TRACKING)
    costs = []
    for i in range(n_frames):
        for _ in range(2):
            ap.step(PHYSICS_DT)
        s, sensors = ap.world.truth, ap.world.sensors
        frame = cam.render(s.p_world, s.roll, s.pitch, s.yaw, ap.world.deck_pose())
        a, ekf = sensors.attitude, sensors.ekf
        tel = Telemetry(a.roll, a.pitch, a.yaw, ekf.p_local, ekf.v_local, sensors.range.distance_m, 0.05,
                        float(ap.home_local[2] - ekf.p_local[2]), True, 4, 2)
        t0 = time.perf_counter()
        pipeline.step(Observation(ap.world.t, tel, frame=frame))
        costs.append(time.perf_counter() - t0)
    ms = np.array(costs) * 1e3
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="simulated seconds per figure (default 30)")
    parser.add_argument("--cycles", type=int, default=3, help="attempts of the lockstep flight (default 3)")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)   # the figures are for one core
    print(f"machine: {platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores, "
          f"python {platform.python_version()}, one core used")
    step = bench_step(args.seconds)
    print(f"world + autopilot step: {step['step_us']:.1f} us/step (physics dt {PHYSICS_DT * 1e3:.2f} ms)")
    render = bench_render()
    print(f"render 640x480: median {render['median_ms']:.2f} ms, p99 {render['p99_ms']:.2f} ms per frame")
    for name in ("default", "paper"):
        step = bench_pipeline_step(name)
        print(f"companion pipeline step ({name}, 640x480 frame): median {step['median_ms']:.2f} ms, "
              f"p99 {step['p99_ms']:.2f} ms")
    ratio = bench_realtime_ratio(args.seconds)
    print(f"world + autopilot + renderer at 60 Hz: {ratio['x_realtime']:.1f}x real time "
          f"({ratio['sim_s']:.0f} s simulated in {ratio['wall_s']:.2f} s)")
    print("\n".join(report(bench_lockstep(args.cycles))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
