"""`sitl-mock demo`: a scripted flight against the mock over MAVLink.

It starts the mock (sped up) in this process, connects to it with pymavlink
exactly as a ground station or the companion would, and flies: GUIDED, arm,
take off to 4 m above home, 0.5 m/s north for 10 s, LAND. Each step is
printed with the simulated time; at the end, what the camera stream delivered
and where the vehicle came down (ground truth). Exit status 0 only if every
step did what ArduCopter would do.

Until the companion program exists this is the project's main job; note the
lesson it ends with: a vehicle that flies away and lands is not on the deck.
"""
from __future__ import annotations

import os
import threading
import time

os.environ.setdefault("MAVLINK20", "1")   # pymavlink picks its wire version at import

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from sitl_mock.autopilot import Mode  # noqa: E402
from sitl_mock.frame_stream import FrameClient, FrameStreamError  # noqa: E402
from sitl_mock.runner import Runner  # noqa: E402
from sitl_mock.scenario import Scenario  # noqa: E402

mav = mavutil.mavlink
VEL_ONLY = 0b0000_1101_1100_0111
TAKEOFF_ALT_M = 4.0


class DemoFailed(RuntimeError):
    """A step of the scripted flight did not go as ArduCopter's rules say."""


class _FrameCounter(threading.Thread):
    """Reads the camera stream in the background: how many frames, over what sim time, the latest one."""

    def __init__(self, host: str, port: int):
        super().__init__(daemon=True)
        self.client = FrameClient(host, port, timeout=5.0)
        self.count = 0
        self.first_t = self.last_t = None
        self.latest = None

    def run(self) -> None:
        try:
            while True:
                seq, t, frame = self.client.read()
                if self.first_t is None:
                    self.first_t = t
                self.last_t, self.latest = t, frame
                self.count += 1
        except (FrameStreamError, OSError):
            return

    def deck_fraction(self) -> float:
        """Share of the latest frame's pixels that are deck-red."""
        if self.latest is None:
            return 0.0
        b, g, r = (self.latest[..., i].astype(int) for i in range(3))
        return float(np.mean((r > 120) & (r > g + 60) & (r > b + 60)))


class Flight:
    def __init__(self, port: int, timeout_s: float):
        self.timeout_s = timeout_s
        self.link = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255)
        self.t = 0.0
        self.local = None
        self.landed_state = None

    def say(self, text: str) -> None:
        print(f"[t={self.t:6.1f} s] {text}", flush=True)

    def _recv(self, types: list[str]) -> object:
        msg = self.link.recv_match(type=types, blocking=True, timeout=self.timeout_s)
        if msg is None:
            raise DemoFailed(f"no {'/'.join(types)} from the mock within {self.timeout_s} s")
        if hasattr(msg, "time_boot_ms"):
            self.t = msg.time_boot_ms / 1000.0
        if msg.get_type() == "LOCAL_POSITION_NED":
            self.local = msg
        elif msg.get_type() == "EXTENDED_SYS_STATE":
            self.landed_state = msg.landed_state
        elif msg.get_type() == "STATUSTEXT":
            self.say(f"autopilot says: {msg.text}")
        return msg

    def pump_until(self, done, what: str, sim_timeout_s: float) -> None:
        t0 = self.t
        while not done():
            self._recv(["LOCAL_POSITION_NED", "EXTENDED_SYS_STATE", "HEARTBEAT", "STATUSTEXT"])
            if self.t - t0 > sim_timeout_s:
                raise DemoFailed(f"{what}: not within {sim_timeout_s} s of sim time")

    def command(self, command: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.link.mav.command_long_send(1, 1, command, 0, *p)
        while True:
            msg = self._recv(["COMMAND_ACK", "LOCAL_POSITION_NED", "EXTENDED_SYS_STATE", "STATUSTEXT"])
            if msg.get_type() == "COMMAND_ACK" and msg.command == command:
                return msg.result

    def expect(self, command: int, what: str, *params: float) -> None:
        result = self.command(command, *params)
        name = mav.enums["MAV_RESULT"][result].name
        self.say(f"{what}: {name}")
        if result != mav.MAV_RESULT_ACCEPTED:
            raise DemoFailed(f"{what} was refused ({name})")

    def armed(self) -> bool:
        hb = self.link.messages.get("HEARTBEAT")
        return bool(hb and hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)


def fly(flight: Flight, runner: Runner, frames: _FrameCounter) -> None:
    link = flight.link
    hb = link.wait_heartbeat(timeout=flight.timeout_s)
    if hb is None:
        raise DemoFailed("no heartbeat from the mock")
    flight.say(f"heartbeat: {mav.enums['MAV_TYPE'][hb.type].name}, "
               f"{mav.enums['MAV_AUTOPILOT'][hb.autopilot].name}, mode {Mode(hb.custom_mode).name}")
    for msg_id, hz in ((mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10), (mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5)):
        flight.expect(mav.MAV_CMD_SET_MESSAGE_INTERVAL, f"stream message {msg_id} at {hz} Hz", msg_id, 1e6 / hz)
    flight.pump_until(lambda: flight.local is not None and flight.landed_state is not None, "telemetry", 5)
    z_home = flight.local.z
    flight.expect(mav.MAV_CMD_DO_SET_MODE, "mode GUIDED", mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
    flight.expect(mav.MAV_CMD_COMPONENT_ARM_DISARM, "arm", 1)
    flight.expect(mav.MAV_CMD_NAV_TAKEOFF, f"takeoff to {TAKEOFF_ALT_M:g} m", 0, 0, 0, 0, 0, 0, TAKEOFF_ALT_M)
    flight.pump_until(lambda: z_home - flight.local.z > TAKEOFF_ALT_M - 0.15, "climb to 4 m", 15)
    flight.say(f"at {z_home - flight.local.z:.2f} m above home; the deck has driven on and fills "
               f"{100 * frames.deck_fraction():.1f} % of the camera's view; flying 0.5 m/s north for 10 s")
    x0, t0 = flight.local.x, flight.t
    next_send = t0
    while flight.t - t0 < 10.0:
        if flight.t >= next_send:
            link.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, VEL_ONLY,
                                                        0, 0, 0, 0.5, 0, 0, 0, 0, 0, 0, 0)
            next_send = flight.t + 0.1
        flight._recv(["LOCAL_POSITION_NED"])
    flight.say(f"moved {flight.local.x - x0:.2f} m north in 10 s (commanded 5 m, with the vehicle's lag)")
    flight.expect(mav.MAV_CMD_NAV_LAND, "land")
    flight.pump_until(lambda: flight.landed_state == mav.MAV_LANDED_STATE_ON_GROUND and not flight.armed(),
                      "land and disarm", 20)
    flight.say("landed and disarmed")
    td = runner.world.touchdowns[-1]
    deck = runner.world.deck_pose()
    where = "on the deck" if td.on_deck else "on the ground"
    flight.say(f"ground truth: touched down {where} at {td.v_down_mps:.2f} m/s, "
               f"{np.hypot(td.p_world[0] - deck.north, td.p_world[1] - deck.east):.1f} m from the deck")


def main(speedup: float = 4.0, timeout_s: float = 10.0) -> int:
    runner = Runner(Scenario(), speedup=speedup, endpoints=["tcpin:127.0.0.1:0", "udpout:127.0.0.1:14550"],
                    frame_port=0)
    port = runner.server.tcp_ports[0]
    print(f"sitl-mock demo: mock at {speedup:g}x real time, MAVLink on tcp:127.0.0.1:{port} "
          f"(a ground station on udp 14550 can watch), camera on tcp:{runner.frame_address[0]}:"
          f"{runner.frame_address[1]}", flush=True)
    runner.start()
    frames = _FrameCounter(*runner.frame_address)
    frames.start()
    wall0 = time.monotonic()
    flight = Flight(port, timeout_s)
    try:
        fly(flight, runner, frames)
        ok = True
    except DemoFailed as exc:
        print(f"sitl-mock demo: FAILED: {exc}", flush=True)
        ok = False
    finally:
        flight.link.close()
        runner.stop()
        frames.join(2.0)
    if frames.count and frames.last_t > frames.first_t:
        rate = (frames.count - 1) / (frames.last_t - frames.first_t)
        print(f"camera: {frames.count} frames, {rate:.1f} per sim second")
    print(f"sitl-mock demo: {'OK' if ok else 'FAILED'}: {flight.t:.1f} s simulated in "
          f"{time.monotonic() - wall0:.1f} s", flush=True)
    return 0 if ok else 1
