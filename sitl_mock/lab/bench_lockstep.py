"""Lockstep speed: how many times faster than real time a campaign flight runs on one core, and where the
time of a frame goes.

Usage: python -m sitl_mock.lab.bench_lockstep [--cycles N] [--seed S] [--controller NAME] [--repeat K]

Flies the lifelong campaign's flight (`sitl-mock campaign --scenario lifelong`: the paper's path and
speeds, the built-in world with the paper's 2 m/s limit, every frame rendered at 640x480 and detected at
60 Hz) with OpenCV on one thread, and times its parts by wrapping the flight's own objects:

* render: the camera renderer (`DownwardCamera.render`);
* detection: the companion's deck detector (`detector.detect`, and `red_fraction` in the final descent);
* core: the rest of `Supervisor.step` (height, geometry, prediction, control, mission, supervisor);
* physics: `Autopilot.step` (autopilot model, vehicle, UGV, wind, sensors);
* harness: the rest of the loop (telemetry link, command link, camera feed, truth, judge).

The parts are timed in the thread's CPU time, which a busy machine (other processes on the same cores)
inflates less than wall time; each timed call adds a few microseconds of the timer itself. The real-time
factor is simulated time over the wall time of the whole flight, the CPU factor over its CPU time; on an
idle core the two agree. Report `uptime`'s load average with either.

The flight is deterministic, so `--repeat K` flies the same work K times and reports the fastest (the least
disturbed by other work on the machine) in full, and the spread of all K: on a shared machine one run's
figure swung by 30 % within minutes.
"""
from __future__ import annotations

import argparse
import functools
import time
from dataclasses import dataclass

import cv2

from sitl_mock.lab.campaign import CampaignSettings, campaign_jobs
from sitl_mock.lab.harness import FlightResult, LockstepFlight
from sitl_mock.lab.scenarios import campaign_base

PARTS = ("render", "detection", "core", "physics", "harness")


@dataclass(frozen=True)
class LockstepBench:
    result: FlightResult
    wall_s: float
    cpu_s: float
    part_s: dict[str, float]         # CPU time per part over the flight

    @property
    def x_realtime(self) -> float:
        return self.result.sim_time_s / self.wall_s

    @property
    def x_realtime_cpu(self) -> float:
        return self.result.sim_time_s / self.cpu_s

    def ms_per_frame(self, part: str) -> float:
        return self.part_s[part] / self.result.frames * 1e3


def _timed(totals: dict[str, float], name: str, fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        t0 = time.thread_time()
        try:
            return fn(*args, **kwargs)
        finally:
            totals[name] += time.thread_time() - t0
    return wrapper


def bench_lockstep(cycles: int = 3, seed: int = 1, controller: str = "default",
                   max_sim_s: float | None = None) -> LockstepBench:
    """One lifelong flight of `cycles` attempts (cut at max_sim_s if given), timed by part (OpenCV pinned to one
    thread, then restored)."""
    job = campaign_jobs(CampaignSettings(scenario="lifelong", cycles=cycles, seed=seed, controller=controller),
                        campaign_base(None))[0]
    threads_before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        flight = LockstepFlight(job.scenario, job.config, job.cycles, job.seed,
                                job.max_sim_s if max_sim_s is None else min(max_sim_s, job.max_sim_s),
                                autopilot=job.autopilot)
        totals = dict.fromkeys(("render", "detection", "supervisor", "physics"), 0.0)
        pipeline = flight.supervisor.pipeline
        flight.feed.camera.render = _timed(totals, "render", flight.feed.camera.render)
        pipeline.detector.detect = _timed(totals, "detection", pipeline.detector.detect)
        pipeline.colour.red_fraction = _timed(totals, "detection", pipeline.colour.red_fraction)
        flight.supervisor.step = _timed(totals, "supervisor", flight.supervisor.step)
        flight.autopilot.step = _timed(totals, "physics", flight.autopilot.step)
        wall0, cpu0 = time.perf_counter(), time.thread_time()
        result = flight.run()
        wall, cpu = time.perf_counter() - wall0, time.thread_time() - cpu0
    finally:
        cv2.setNumThreads(threads_before)
    parts = {"render": totals["render"], "detection": totals["detection"],
             "core": totals["supervisor"] - totals["detection"], "physics": totals["physics"]}
    parts["harness"] = cpu - sum(parts.values())
    return LockstepBench(result, wall, cpu, parts)


def report(bench: LockstepBench) -> list[str]:
    r = bench.result
    lines = [f"lockstep lifelong flight, {len(r.attempts)} attempts ({r.successful_landings} landed), "
             f"{r.frames} frames 640x480 at 60 Hz, one core: {r.sim_time_s:.1f} s simulated in {bench.wall_s:.2f} s, "
             f"{bench.x_realtime:.2f}x real time ({bench.x_realtime_cpu:.2f}x by CPU time)"]
    cpu_ms = bench.cpu_s / r.frames * 1e3
    for part in PARTS:
        ms = bench.ms_per_frame(part)
        lines.append(f"  {part:10s} {ms:6.3f} ms/frame CPU ({100.0 * ms / cpu_ms:4.1f} %)")
    lines.append(f"  {'total':10s} {cpu_ms:6.3f} ms/frame CPU, {bench.wall_s / r.frames * 1e3:.3f} ms/frame wall "
                 f"(10x real time needs {1e3 / (10.0 * 60.0):.2f})")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=3, help="lifelong attempts (default 3)")
    parser.add_argument("--seed", type=int, default=1, help="the flight's seed (default 1, the campaign's)")
    parser.add_argument("--controller", default="default", help="companion configuration (default: default)")
    parser.add_argument("--repeat", type=int, default=1, help="fly it K times, report the fastest (default 1)")
    args = parser.parse_args(argv)
    if args.repeat < 1:
        parser.error("--repeat must be at least 1")
    benches = [bench_lockstep(args.cycles, args.seed, args.controller) for _ in range(args.repeat)]
    fastest = min(benches, key=lambda b: b.wall_s)
    print("\n".join(report(fastest)))
    if args.repeat > 1:
        print(spread(benches))
    return 0


def spread(benches: list[LockstepBench]) -> str:
    """One line: the real-time factors of repeated runs of the same flight, fastest first."""
    factors = sorted((b.x_realtime for b in benches), reverse=True)
    return (f"  {len(factors)} runs, fastest reported: " + ", ".join(f"{x:.2f}x" for x in factors)
            + f" real time (median {factors[len(factors) // 2]:.2f}x)")


if __name__ == "__main__":
    raise SystemExit(main())
