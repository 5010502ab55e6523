"""The companion's link and PX4 profile on a real PX4 SITL (SIH, no Gazebo; ../shared/PX4_SITL.md says how to
build one): connect, arm, take off, OFFBOARD, follow velocity setpoints (a synthetic moving target), hold in
AUTO.LOITER, land, disarm.

Skipped unless PX4_SITL names a built PX4 tree (its build/px4_sitl_default/bin/px4). It listens on PX4's onboard
link, udpin:0.0.0.0:14540, so no other PX4 may run. `pytest -s` prints what PX4 did, step by step.
"""
from __future__ import annotations

import asyncio
import math
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from companion.core.autopilot_profile import PX4
from companion.mavlink.link import MavlinkLink

TAKEOFF_M = 3.0
TARGET_MPS = 1.0          # the synthetic target moves north at this speed; the vehicle follows it


def px4_binary_or_skip() -> Path:
    tree = os.environ.get("PX4_SITL")
    if not tree:
        pytest.skip("PX4_SITL is not set: it names a built PX4 tree (../shared/PX4_SITL.md), "
                    "with build/px4_sitl_default/bin/px4")
    binary = Path(tree) / "build" / "px4_sitl_default" / "bin" / "px4"
    if not binary.is_file():
        pytest.skip(f"PX4_SITL={tree}: no {binary} (build it as ../shared/PX4_SITL.md says)")
    return binary


@pytest.fixture
def px4(tmp_path):
    binary = px4_binary_or_skip()
    rootfs = tmp_path / "rootfs"
    shutil.copytree(binary.parent.parent / "rootfs", rootfs, symlinks=True,
                    ignore=shutil.ignore_patterns("parameters*.bson", "dataman", "log"))
    env = dict(os.environ, PX4_SYS_AUTOSTART="10040", PX4_SIMULATOR="sihsim", PX4_SIM_MODEL="sihsim_quadx")
    proc = subprocess.Popen([str(binary), "-d"], cwd=rootfs, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        yield proc
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


async def until(condition, timeout_s: float, what: str, period_s: float = 0.05) -> float:
    t0 = time.monotonic()
    while not condition():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"{what}: not within {timeout_s:g} s")
        await asyncio.sleep(period_s)
    return time.monotonic() - t0


async def fly(log) -> None:
    link = MavlinkLink(PX4.default_connection)
    await link.connect(timeout_s=60.0)
    try:
        assert link.profile is PX4, f"autopilot field {link.autopilot}"
        await until(lambda: link.vehicle is not None and link.local_position is not None, 20.0, "telemetry")
        log(f"connected: mode {link.vehicle.mode_name}, streams unasked (local position at t={link.local_position.t})")
        params = {name: await link.read_param(name) for name in PX4.preflight_params}
        log(f"parameters {params}; profile says {PX4.parameter_problems(params)}")

        link.send_velocity_level(0.0, 0.0, 0.0)
        link.stream_setpoints(20.0, hold_s=1.0)
        await asyncio.sleep(1.2)                        # the stream runs >= 1 s before OFFBOARD
        ack = await link.set_mode("OFFBOARD")
        waited = await until(lambda: link.vehicle.mode_name == "OFFBOARD", 5.0, "OFFBOARD in the heartbeat")
        log(f"OFFBOARD: ack {ack.result}, heartbeat after {waited:.2f} s")

        t0 = time.monotonic()
        while not (await link.arm()).accepted:          # TEMPORARILY_REJECTED while preflight checks fail
            assert time.monotonic() - t0 < 30.0, "arming refused for 30 s"
            link.send_velocity_level(0.0, 0.0, 0.0)
            await asyncio.sleep(0.5)
        log(f"armed after {time.monotonic() - t0:.1f} s of asking")

        def height() -> float:
            return link.telemetry_at(link.autopilot_time()).alt_above_home_m or 0.0

        async def hold_setpoint(v, seconds):
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                link.send_velocity_level(*v)
                await asyncio.sleep(0.05)

        climb = asyncio.ensure_future(hold_setpoint((0.0, 0.0, -1.0), 15.0))
        waited = await until(lambda: height() >= TAKEOFF_M, 15.0, f"climb to {TAKEOFF_M} m")
        climb.cancel()
        log(f"OFFBOARD climb to {height():.2f} m in {waited:.1f} s, landed state {link.vehicle.landed_state}")

        # Follow a synthetic target moving north at TARGET_MPS, from 2 m ahead: a P controller on the gap.
        p0 = link.local_position.p_ned
        t_start = time.monotonic()
        gaps = []
        while time.monotonic() - t_start < 8.0:
            t = time.monotonic() - t_start
            target_n = p0[0] + 2.0 + TARGET_MPS * t
            gap = target_n - link.local_position.p_ned[0]
            gaps.append(gap)
            yaw = link.attitude.yaw
            v_n = max(-2.0, min(2.0, TARGET_MPS + 0.8 * gap))
            link.send_velocity_level(v_n * math.cos(yaw), -v_n * math.sin(yaw), 0.0)
            await asyncio.sleep(0.05)
        log(f"tracking: gap to the target {gaps[0]:.2f} m -> {gaps[-1]:.2f} m after 8 s")
        assert abs(gaps[-1]) < 0.5

        ack = await link.set_mode("AUTO.LOITER")
        waited = await until(lambda: link.vehicle.mode_name == "AUTO.LOITER", 3.0, "AUTO.LOITER")
        link.stop_streaming()
        log(f"hold: AUTO.LOITER ack {ack.result}, heartbeat after {waited:.2f} s")
        await asyncio.sleep(4.0)
        assert link.vehicle.mode_name == "AUTO.LOITER", link.vehicle.mode_name   # no RTL after the stream stops
        log(f"4 s after the stream stopped: still {link.vehicle.mode_name} at {height():.2f} m")

        ack = await link.land()
        await until(lambda: not link.vehicle.armed, 40.0, "landed and disarmed")
        log(f"NAV_LAND {ack.result}: disarmed by PX4, mode {link.vehicle.mode_name}")
        result = await link.disarm()
        log(f"disarm when already disarmed: {result.result}")
    finally:
        link.close()


def test_a_flight_on_the_real_px4_sitl_follows_offboard_velocity_holds_and_lands(px4):
    lines = []
    asyncio.run(fly(lambda text: (lines.append(text), print(text))))
    assert any(line.startswith("NAV_LAND") for line in lines)
