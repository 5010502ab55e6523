"""The MAVLink link: connection strings, the autopilot's timeline, telemetry, commands, setpoints, signals.

Over the wire against the mock ArduCopter at 10x real time (its time_boot_ms is
simulated time), and against a hand-driven UDP "autopilot" for the input a mock
never sends (garbage, a reboot, silence). Waits end on simulated-time events;
the wall-clock limits are only there to fail a broken test instead of hanging.
"""
from __future__ import annotations

import asyncio
import contextlib
import os
import math
import random
import socket
import statistics
import time

import numpy as np
import pytest

from companion.mavlink.connection import ConnectionSpec, LinkError, parse_connection
from companion.mavlink.link import CommandTimeout, EkfStatus, MavlinkLink
from companion.mavlink.telemetry import Attitude, History, interpolate_attitude, nearest_reading, rangefinder_reading
from companion.mavlink.timeline import Timeline
from companion.core.pipeline import Anchor, AttitudeSetpoint
from companion.core.requests import Takeoff
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from sitl_mock.wire.runner import Runner
from sitl_mock.sim.scenario import Scenario
from sitl_mock.sim.ugv import UgvConfig
from sitl_mock.sim.sensors import SensorConfig
from sitl_mock.sim.world import WorldConfig

SPEEDUP = 10.0
WALL_S = 5.0                # generous: every wait ends on an event long before this
STILL_DECK = Scenario(world=WorldConfig(ugv=UgvConfig(trajectory="stationary")))


@pytest.fixture
def mock():
    runner = Runner(STILL_DECK, speedup=SPEEDUP, endpoints=["tcpin:127.0.0.1:0", "tcpin:127.0.0.1:0"],
                    frame_port=None).start()
    yield runner
    runner.stop()


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 20.0))


async def until(predicate, what: str, wall_s: float = WALL_S) -> None:
    deadline = time.monotonic() + wall_s
    while not predicate():
        assert time.monotonic() < deadline, f"no {what} within {wall_s} s"
        await asyncio.sleep(0.002)


async def connected(runner: Runner, **kwargs) -> MavlinkLink:
    link = MavlinkLink(f"tcp:127.0.0.1:{runner.server.tcp_ports[0]}", **kwargs)
    await link.connect(timeout_s=WALL_S)
    return link


async def streaming(runner: Runner) -> MavlinkLink:
    link = await connected(runner)
    results = await link.request_streams()
    assert all(r.accepted for r in results.values()), results
    await until(lambda: link.attitude and link.local_position and link.rangefinder, "telemetry")
    return link


async def taken_off(link: MavlinkLink, altitude_m: float) -> None:
    """GUIDED, armed, NAV_TAKEOFF, each accepted; then the climb to within 0.2 m of altitude_m."""
    for step in (link.set_mode("GUIDED"), link.arm(), link.takeoff(altitude_m)):
        assert (await step).accepted
    await until(lambda: link.local_position.p_ned[2] < -(altitude_m - 0.2), f"the climb to {altitude_m:g} m")


async def sim_seconds(link: MavlinkLink, duration_s: float) -> None:
    """Wait duration_s of simulated time, read from LOCAL_POSITION_NED's timestamps."""
    t_end = link.local_position.t + duration_s
    await until(lambda: link.local_position.t >= t_end, f"{duration_s} s of sim time")


# -- connection strings ----------------------------------------------------------------
def test_parse_connection_accepts_tcp_udp_and_serial_forms():
    assert parse_connection() == ConnectionSpec("tcp", host="127.0.0.1", port=5760)
    assert parse_connection("udpin:0.0.0.0:14550") == ConnectionSpec("udpin", host="0.0.0.0", port=14550)
    assert parse_connection("udp:0.0.0.0:14550") == ConnectionSpec("udpin", host="0.0.0.0", port=14550)
    assert parse_connection("udpout:10.0.0.2:14555") == ConnectionSpec("udpout", host="10.0.0.2", port=14555)
    assert parse_connection("/dev/ttyACM0,921600") == ConnectionSpec("serial", device="/dev/ttyACM0", baud=921600)
    assert parse_connection("/dev/ttyUSB0") == ConnectionSpec("serial", device="/dev/ttyUSB0", baud=57600)
    assert str(parse_connection("udp:localhost:14550")) == "udpin:localhost:14550"


@pytest.mark.parametrize("text", ["", "tcp:", "tcp:127.0.0.1", "tcp:127.0.0.1:99999", "tcp::5760", "tcp:::1:5760",
                                  "udpin:host:port", "bluetooth:aa:bb", "ttyUSB0", "/dev/ttyUSB0,fast",
                                  "/dev/ttyUSB0,0"])
def test_parse_connection_rejects_bad_text_in_one_line_listing_the_forms(text):
    with pytest.raises(LinkError) as error:
        parse_connection(text)
    message = str(error.value)
    assert "\n" not in message and repr(text) in message
    assert all(form in message for form in ("tcp:HOST:PORT", "udpin:", "udpout:", "udp:", "/dev/ttyACM0,921600"))


# -- the timeline, the histories and the rangefinder, without a link -------------------------------
def test_timeline_follows_a_clock_ten_times_faster_through_late_messages():
    rng = random.Random(1)
    timeline = Timeline()
    boot_mono = 1000.0
    for i in range(2000):                              # 2 s of wall clock at 1 kHz
        sent = boot_mono + i * 0.001
        late = rng.expovariate(1 / 0.0005) + (0.004 if i % 100 < 10 else 0.0)   # and a busy loop now and then
        timeline.add(sent + late, 3.0 + (sent - boot_mono) * SPEEDUP)
    now = boot_mono + 2.0
    assert timeline.rate == pytest.approx(SPEEDUP, rel=0.01)
    assert timeline.at(now) == pytest.approx(3.0 + 2.0 * SPEEDUP, abs=0.01)


def test_timeline_restarts_when_the_autopilot_clock_goes_back():
    timeline = Timeline()
    assert timeline.at(5.0) is None
    for i in range(50):
        assert not timeline.add(5.0 + i * 0.01, 100.0 + i * 0.01)
    assert timeline.add(5.6, 0.5)                      # rebooted
    assert timeline.at(5.6) == pytest.approx(0.5)
    assert timeline.rate == pytest.approx(1.0, rel=0.01)


def test_history_interpolates_the_short_way_round_and_holds_its_ends():
    history = History(2.0, interpolate_attitude)
    history.add(Attitude(10.0, 0.0, 0.1, math.radians(179), (0.0, 0.0, 1.0)))
    history.add(Attitude(10.02, 0.2, 0.1, math.radians(-179), (0.0, 0.0, 3.0)))
    mid = history.at(10.01)
    assert mid.roll == pytest.approx(0.1) and mid.rates[2] == pytest.approx(2.0)
    assert abs(mid.yaw) == pytest.approx(math.pi)      # through 180 deg, not through 0
    assert history.at(9.0).t == 10.0 and history.at(11.0).t == 10.02
    history.add(Attitude(13.0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0)))
    assert len(history) == 1                           # older than 2 s: gone


def test_a_late_frame_gets_the_range_reading_of_its_own_moment_never_a_blend():
    ranges = History(2.0, nearest_reading)
    for k, metres in enumerate([4.5, 4.5, 4.0, 4.0, 4.0]):     # the beam leaves the ground for the deck at 0.2 s
        ranges.add(rangefinder_reading(k * 0.1, round(metres * 100), 1, 1000))
    assert ranges.at(0.14).distance_m == 4.5 and ranges.at(0.16).distance_m == 4.0   # nearest, not 4.25
    assert ranges.at(0.05).t == 0.0 or ranges.at(0.05).t == 0.1
    assert ranges.latest.t == 0.4


def test_rangefinder_below_minimum_reads_minimum_in_range_and_at_maximum_is_out_of_range():
    assert rangefinder_reading(1.0, 0, 1, 1000) == rangefinder_reading(1.0, 1, 1, 1000)
    assert rangefinder_reading(1.0, 0, 1, 1000).distance_m == 0.01
    assert rangefinder_reading(1.0, 0, 1, 1000).in_range
    assert rangefinder_reading(1.0, 250, 1, 1000).distance_m == 2.5
    assert not rangefinder_reading(1.0, 1000, 1, 1000).in_range
    assert rangefinder_reading(1.0, 1200, 1, 1000).distance_m == 10.0


def test_an_unknown_mode_name_is_a_link_error_before_anything_is_sent():
    with pytest.raises(LinkError, match="unknown mode 'FLY'.*GUIDED"):
        run(MavlinkLink().set_mode("FLY"))


# -- a hand-driven autopilot on UDP -------------------------------------------------------------
class UdpAutopilot:
    """Autopilot 1/1 on a UDP port; sends exactly what the test gives it, to whoever wrote to it last."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = mavlink.MAVLink(None)
        self.peer = None
        self.received = []

    def poll(self):
        while True:
            try:
                data, self.peer = self.sock.recvfrom(65536)
            except BlockingIOError:
                return self.received
            self.received += self.parser.parse_buffer(data) or []

    def send(self, data):
        self.sock.sendto(data.pack(self.mav) if hasattr(data, "pack") else data, self.peer)

    def heartbeat(self):
        return self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                         mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, mavlink.MAV_STATE_STANDBY)

    def attitude(self, time_boot_ms, roll=0.0):
        return self.mav.attitude_encode(time_boot_ms, roll, 0.0, 0.0, 0.0, 0.0, 0.0)

    def close(self):
        self.sock.close()


async def udp_link(autopilot: UdpAutopilot, **kwargs) -> tuple[MavlinkLink, asyncio.Future]:
    """A link sending to the autopilot's port: its first heartbeat tells the autopilot where we are."""
    link = MavlinkLink(f"udpout:127.0.0.1:{autopilot.port}", **kwargs)
    connecting = asyncio.ensure_future(link.connect(timeout_s=WALL_S))
    await until(lambda: autopilot.poll() and autopilot.peer, "heartbeat from the link")
    return link, connecting


@contextlib.asynccontextmanager
async def udp_connected(**kwargs):
    """An autopilot on UDP that has sent its heartbeat and a link connected to it (kwargs: the link's); both
    closed afterwards."""
    autopilot = UdpAutopilot()
    link, connecting = await udp_link(autopilot, **kwargs)
    try:
        autopilot.send(autopilot.heartbeat())
        await connecting
        yield autopilot, link
    finally:
        link.close()
        autopilot.close()


def test_bad_input_is_counted_and_a_reboot_restarts_the_timeline():
    async def scenario():
        autopilot = UdpAutopilot()
        link, connecting = await udp_link(autopilot)
        try:
            ours = autopilot.received[0]
            assert ours.get_type() == "HEARTBEAT" and ours.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
            assert (ours.get_srcComponent(), ours.autopilot) == (191, mavlink.MAV_AUTOPILOT_INVALID)
            garbage = bytes(range(1, 200)) * 3                          # no MAVLink start byte in here
            broken = bytearray(autopilot.heartbeat().pack(autopilot.mav))
            broken[-1] ^= 0xFF                                          # fails its checksum
            unknown = bytes([0xFD, 1, 0, 0, 0, 1, 1, 0x60, 0xEA, 0x00, 0x42, 0x00, 0x00])   # msg id 60000
            for data in (garbage, bytes(broken), unknown, autopilot.heartbeat()):
                autopilot.send(data)
            await connecting
            assert link.target == (1, 1) and link.vehicle.mode_name == "GUIDED"
            assert link.counters.garbage_bytes == len(garbage)
            assert (link.counters.bad_frames, link.counters.unknown_messages) == (1, 1)

            autopilot.send(autopilot.attitude(50_000))
            autopilot.send(autopilot.mav.attitude_encode(50_010, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0))
            autopilot.send(autopilot.attitude(1_000, roll=0.3))        # its clock went back: a reboot
            await until(lambda: link.counters.autopilot_reboots == 1, "reboot")
            assert link.counters.bad_values == 1
            assert link.attitude.t == 1.0 and link.telemetry_at(50.0).roll == pytest.approx(0.3)
            assert link.autopilot_time() < 2.0
        finally:
            link.close()
            autopilot.close()

    run(scenario())


def test_a_command_never_acked_is_resent_with_confirmation_plus_one_then_times_out():
    async def scenario():
        async with udp_connected(ack_timeout_s=0.05, command_attempts=2) as (autopilot, link):
            with pytest.raises(CommandTimeout, match="COMPONENT_ARM_DISARM: no COMMAND_ACK from 1/1.*2 attempts"):
                await link.arm()
            sent = [m for m in autopilot.poll() if m.get_type() == "COMMAND_LONG"]
            assert [(m.command, m.confirmation, m.param1) for m in sent] == [
                (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0), (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 1.0)]

    run(scenario())


def test_stream_requests_go_on_in_the_background_until_each_is_acknowledged(monkeypatch):
    # A lossy radio loses requests and acks: connecting does not wait on them, and what was not acknowledged is
    # asked for again (here: ATTITUDE is acked at once, LOCAL_POSITION_NED only from its third request on).
    monkeypatch.setattr("companion.mavlink.link.STREAM_RETRY_S", 0.02)
    async def scenario():
        async with udp_connected(ack_timeout_s=0.02, command_attempts=1) as (autopilot, link):
            link.keep_streams({"ATTITUDE": 50.0, "LOCAL_POSITION_NED": 30.0})
            assert link.connected and link.streams_pending == {"ATTITUDE", "LOCAL_POSITION_NED"}
            asked = {mavlink.MAVLINK_MSG_ID_ATTITUDE: 0, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0}
            done = 0
            async def answer():
                nonlocal done
                while link.streams_pending:
                    for m in autopilot.poll()[done:]:
                        if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                            asked[int(m.param1)] += 1
                            if int(m.param1) == mavlink.MAVLINK_MSG_ID_ATTITUDE or asked[int(m.param1)] >= 3:
                                autopilot.send(autopilot.mav.command_ack_encode(m.command, mavlink.MAV_RESULT_ACCEPTED))
                    done = len(autopilot.received)
                    await asyncio.sleep(0.002)
            await asyncio.wait_for(answer(), WALL_S)
            assert asked == {mavlink.MAVLINK_MSG_ID_ATTITUDE: 1, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 3}
            assert link.connected

    run(scenario())


def test_after_close_waiting_ends_when_every_background_task_has_finished():
    async def scenario():
        async with udp_connected() as (autopilot, link):
            link.keep_streams({"ATTITUDE": 50.0})                  # never acknowledged: retried until closed
            await asyncio.sleep(0.01)
            tasks = set(link._tasks)
            assert tasks and not any(t.done() for t in tasks)
            link.close()
            await asyncio.wait_for(link.wait_closed(), WALL_S)
            assert all(t.done() for t in tasks) and not link._tasks

    run(scenario())


def test_waiting_for_the_autopilots_clock_ends_with_its_first_timestamped_message_or_fails_clearly():
    async def scenario():
        async with udp_connected() as (autopilot, link):
            with pytest.raises(LinkError, match="no timestamped message from the autopilot"):
                await link.wait_for_clock(timeout_s=0.05)                  # a heartbeat carries no time
            autopilot.send(autopilot.attitude(12_000))
            await link.wait_for_clock(timeout_s=WALL_S)
            assert link.autopilot_time() == pytest.approx(12.0, abs=0.5)

    run(scenario())


def test_an_unknown_stream_is_refused_before_anything_is_sent():
    with pytest.raises(LinkError, match="unknown message 'NO_SUCH_MESSAGE'"):
        MavlinkLink().keep_streams({"ATTITUDE": 50.0, "NO_SUCH_MESSAGE": 1.0})


def test_status_text_and_named_values_reach_the_ground_station_side():
    async def scenario():
        async with udp_connected() as (autopilot, link):
            link.send_statustext("WARNING", "x" * 60)
            link.send_named_float("height", 1.5)
            with pytest.raises(LinkError, match="unknown severity 'LOUD'"):
                link.send_statustext("LOUD", "hello")
            with pytest.raises(LinkError, match="longer than 10 characters"):
                link.send_named_float("height_above_deck", 1.5)
            await until(lambda: {"STATUSTEXT", "NAMED_VALUE_FLOAT"} <= {m.get_type() for m in autopilot.poll()},
                        "status text and named value")
            text = next(m for m in autopilot.received if m.get_type() == "STATUSTEXT")
            value = next(m for m in autopilot.received if m.get_type() == "NAMED_VALUE_FLOAT")
            assert (text.severity, text.text) == (mavlink.MAV_SEVERITY_WARNING, "x" * 50)
            assert (value.name, value.value) == ("height", 1.5)

    run(scenario())


# -- against the mock ArduCopter ------------------------------------------------------------------
def test_connect_finds_the_autopilot_heartbeat_and_its_ids(mock):
    async def scenario():
        link = await connected(mock)
        try:
            assert link.connected and link.target == (1, 1)
            assert (link.system_id, link.component_id) == (1, 191)      # the vehicle's system id, our component
            assert link.vehicle.mode_name == "STABILIZE" and not link.vehicle.armed
            assert link.vehicle.system_status == mavlink.MAV_STATE_STANDBY
            assert link.heartbeat_age_s() < 1.5
        finally:
            link.close()
        assert not link.connected
        with pytest.raises(LinkError, match="is closed"):
            await link.arm()

    run(scenario())


def test_connect_without_an_autopilot_is_one_line_link_error():
    with socket.socket() as listener:                  # accepts, but never speaks MAVLink
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        link = MavlinkLink(f"tcp:127.0.0.1:{listener.getsockname()[1]}")
        with pytest.raises(LinkError, match=r"^no autopilot HEARTBEAT on tcp:127\.0\.0\.1:\d+ within 0\.2 s$"):
            run(link.connect(timeout_s=0.2))


def test_the_autopilot_going_away_is_a_lost_link_that_fails_commands(mock):
    async def scenario():
        link = await connected(mock)
        try:
            mock.stop()
            await until(lambda: not link.connected, "the end of the connection")
            # A close or a reset, depending on whether the mock had unsent bytes: lost either way.
            with pytest.raises(LinkError, match=r"^link tcp:127\.0\.0\.1:\d+ lost: "):
                await link.arm()
        finally:
            link.close()

    run(scenario())


def test_request_streams_brings_attitude_local_position_and_rangefinder(mock):
    async def scenario():
        link = await streaming(mock)
        try:
            await until(lambda: link.battery and link.vehicle.landed_state, "battery and landed state")
            assert link.rangefinder.in_range and 0.01 <= link.rangefinder.distance_m < 0.3   # on the deck
            assert link.vehicle.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
            assert link.battery.voltage_v > 10.0
            await until(lambda: link.ekf is not None, "EKF status")
            assert link.ekf.healthy
            await until(lambda: link.gps is not None, "GPS_RAW_INT")
            assert link.gps.fix_type == mavlink.GPS_FIX_TYPE_3D_FIX and link.gps.problem is None
        finally:
            link.close()

    run(scenario())


@pytest.mark.parametrize("flags, variance, healthy", [
    (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_POS_HORIZ_REL | mavlink.EKF_POS_VERT_ABS, 0.1,
     True),
    (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_POS_VERT_ABS, 0.1, False),   # no position
    (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_POS_HORIZ_REL | mavlink.EKF_POS_VERT_ABS, 1.2,
     False),                                                                                     # failsafe variance
    (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_POS_HORIZ_REL | mavlink.EKF_POS_VERT_ABS, 0.85,
     False),                                                                                     # FS_EKF_THRESH 0.8
    (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_POS_HORIZ_REL | mavlink.EKF_POS_VERT_ABS, 0.75,
     True),
    (0x3FF | mavlink.EKF_UNINITIALIZED, 0.1, False),
])
def test_ekf_health_needs_position_flags_and_variances_below_the_failsafe(flags, variance, healthy):
    assert EkfStatus.uniform(0.0, flags, variance).healthy is healthy


@pytest.mark.parametrize("velocity, position, compass, over", [
    (0.1, 0.1, 0.9, False),          # the compass alone (a steel deck): no failsafe in ArduCopter, no landing here
    (0.1, 0.9, 0.1, False),          # the position alone
    (0.9, 0.9, 0.1, True),           # position and velocity
    (0.1, 0.9, 0.9, True),           # position and compass
    (0.9, 0.1, 0.9, True),           # two of the three
    (1.7, 0.1, 0.1, True),           # the velocity over twice FS_EKF_THRESH
    (1.5, 0.1, 0.1, False),
])
def test_ekf_variances_count_as_arducopters_ekf_check_counts_them(velocity, position, compass, over):
    status = EkfStatus(0.0, 0x37F, velocity, position, compass)
    assert status.over_threshold is over and status.healthy is not over


@pytest.mark.parametrize("speedup", [1.0, SPEEDUP])
def test_autopilot_time_tracks_sim_time_at_real_time_and_sped_up(speedup):
    mock = Runner(STILL_DECK, speedup=speedup, endpoints=["tcpin:127.0.0.1:0"], frame_port=None).start()

    async def scenario():
        link = await streaming(mock)
        try:
            await asyncio.sleep(0.3)                   # a few tenths of wall clock to fit the rate
            errors_ms = []
            for _ in range(100):
                errors_ms.append((link.autopilot_time() - mock.world.t) * 1000.0)
                await asyncio.sleep(0.003)
            assert link.timeline.rate == pytest.approx(speedup, rel=0.05)
            # The estimate rides on the messages' arrival, whose jitter is wall clock: on a loaded 2-core
            # machine (load 6) it reached 2.3 ms, 23 ms of simulated time at 10x. The bounds are wall clock:
            # the typical reading well inside 20 ms (a frame's 60 Hz period is 17 ms), nine in ten inside 50.
            wall_ms = [abs(e) / speedup for e in errors_ms]
            assert statistics.median(wall_ms) < 20.0
            assert statistics.quantiles(wall_ms, n=10)[-1] < 50.0
        finally:
            link.close()

    try:
        run(scenario())
    finally:
        mock.stop()


def test_telemetry_at_pairs_the_attitude_nearest_the_frame_time(mock):
    async def scenario():
        link = await streaming(mock)
        try:
            await sim_seconds(link, 0.3)
            older, older_position = link.attitude, link.local_position
            await sim_seconds(link, 0.5)
            assert link.attitude.t > older.t + 0.4
            tel = link.telemetry_at(older.t)
            assert (tel.roll, tel.pitch, tel.yaw) == (older.roll, older.pitch, older.yaw)
            assert link.telemetry_at(older_position.t).p_local == older_position.p_ned
            latest = link.attitude
            assert link.telemetry_at(latest.t + 1.0).roll == latest.roll          # no extrapolation
            # The rangefinder reading of the frame's own moment (10 Hz: within half a period), not the latest.
            assert tel.range_age_s <= 0.06
            assert link.rangefinder.t - older.t > 0.4
        finally:
            link.close()

    run(scenario())


def test_takeoff_outside_guided_is_a_failed_result_not_an_exception(mock):
    async def scenario():
        link = await connected(mock)
        try:
            result = await link.perform(Takeoff(4.0))      # what the mission asks for
            assert (result.command, result.result, result.accepted) == ("NAV_TAKEOFF", "FAILED", False)
        finally:
            link.close()

    run(scenario())


def test_guided_takeoff_climbs_then_level_velocity_moves_north_until_the_hold_stops_it(mock):
    async def scenario():
        link = await streaming(mock)
        try:
            for step in (link.set_mode("GUIDED"), link.arm(), link.takeoff(4.0)):
                assert (await step).accepted
            await until(lambda: link.vehicle.armed and link.home is not None, "armed, home set")
            await until(lambda: link.local_position.p_ned[2] < -3.8, "the climb to 4 m")
            assert link.telemetry_at(link.local_position.t).alt_above_home_m == pytest.approx(3.8, abs=0.3)
            await sim_seconds(link, 1.5)

            yaw = link.attitude.yaw                     # north, 1 m/s, in the level frame
            link.send_velocity_level(math.cos(yaw), -math.sin(yaw), 0.0)
            link.stream_setpoints(rate_hz=20.0, hold_s=4.0)
            start = link.local_position
            await sim_seconds(link, 2.0)
            moved = link.local_position
            # 1 m/s for 2 s less the ArduCopter airframe's ~0.7 s behind the step (the model, from hover: 1.31 m).
            assert moved.p_ned[0] - start.p_ned[0] == pytest.approx(1.31, abs=0.35)
            assert abs(moved.p_ned[1] - start.p_ned[1]) < 0.2
            # Past ArduCopter's 3 s setpoint timeout the stream keeps it going; past hold_s it sends a stop.
            await sim_seconds(link, 1.5)
            assert link.local_position.v_ned[0] > 0.8
            await sim_seconds(link, 2.0)
            # Stopped: one EKF velocity sample, within five standard deviations of the mock's noise model.
            assert abs(link.local_position.v_ned[0]) < 5 * SensorConfig().ekf_vel_noise_mps
            link.stop_streaming()
        finally:
            link.close()

    run(scenario())


def test_an_anchored_setpoint_holds_the_vehicle_where_it_is_and_a_stale_one_becomes_a_velocity_stop(mock):
    async def scenario():
        link = await streaming(mock)
        try:
            await taken_off(link, 2.0)
            link.send_velocity_level(0.0, 0.0, 0.0, anchor=Anchor())
            link.stream_setpoints(rate_hz=20.0, hold_s=0.5)
            await sim_seconds(link, 0.2)
            guided = mock.autopilot._guided          # what the mock autopilot made of the wire message
            assert guided.kind == "posvel"
            # BODY_NED offset 0: the target is where the vehicle was as each setpoint arrived. Both are EKF samples
            # (white noise of ekf_pos_noise_m on each axis): their horizontal distance is Rayleigh with sigma
            # sqrt(2) x 3 cm, over 0.1 m in about 6 % of runs (it failed so once); 6 sigma is beyond it in 1e-8.
            here = mock.autopilot.p_est()
            assert np.linalg.norm(guided.p_target[:2] - here[:2]) < 6 * math.sqrt(2) * SensorConfig().ekf_pos_noise_m
            await sim_seconds(link, 0.8)             # past hold_s: the stream sends a velocity-only stop
            assert mock.autopilot._guided.kind == "vel"
            link.stop_streaming()
        finally:
            link.close()

    run(scenario())


def test_the_mock_answers_arducopters_climb_rate_parameters_and_is_silent_about_others(mock):
    async def scenario():
        link = await connected(mock)
        link.ack_timeout_s = 0.2
        try:
            assert await link.read_param("WPNAV_SPEED_UP") == 250.0
            assert await link.read_param("WPNAV_SPEED_DN") == 150.0
            with pytest.raises(CommandTimeout):
                await link.read_param("NOT_A_PARAM")
        finally:
            link.close()

    run(scenario())


def test_an_attitude_target_over_the_wire_flies_guided_nogps_and_a_stale_one_levels_with_no_climb(mock):
    async def scenario():
        link = await streaming(mock)
        try:
            await taken_off(link, 3.0)
            assert (await link.set_mode("GUIDED_NOGPS")).accepted
            yaw = link.attitude.yaw
            link.send_attitude(AttitudeSetpoint(math.radians(4.0), math.radians(-2.0), yaw, 0.4))
            link.stream_setpoints(rate_hz=20.0, hold_s=0.5)
            await sim_seconds(link, 0.3)
            guided = mock.autopilot._guided          # what the mock autopilot made of SET_ATTITUDE_TARGET
            assert guided.kind == "angle"
            assert guided.tilt == pytest.approx((math.radians(4.0), math.radians(-2.0)), abs=1e-5)
            assert guided.yaw_target == pytest.approx(yaw, abs=1e-5)
            assert guided.climb_mps == pytest.approx(-0.3)          # thrust 0.4: 0.2 of WPNAV_SPEED_DN (1.5 m/s) down
            await sim_seconds(link, 0.5)             # past hold_s: level at the same heading, thrust 0.5
            guided = mock.autopilot._guided
            assert guided.tilt == (0.0, 0.0) and guided.climb_mps == 0.0
            assert guided.yaw_target == pytest.approx(yaw, abs=1e-5)
            link.stop_streaming()
            with pytest.raises(LinkError):
                link.send_attitude(AttitudeSetpoint(0.0, 0.0, yaw, 1.5))   # no thrust beyond 0..1 leaves
        finally:
            link.close()

    run(scenario())


def test_a_ground_station_command_to_our_component_arrives_as_an_operator_signal(mock):
    async def scenario():
        link = await connected(mock)
        gcs = mavutil.mavlink_connection(f"tcp:127.0.0.1:{mock.server.tcp_ports[1]}",
                                         source_system=255, source_component=190)
        try:
            assert await asyncio.to_thread(gcs.wait_heartbeat, timeout=WALL_S) is not None
            gcs.mav.command_long_send(1, 191, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
            signal = await asyncio.wait_for(link.signals.get(), WALL_S)
            assert (signal.name, signal.source_system, signal.source_component) == ("land", 255, 190)
            link.ack_command(signal.command, "ACCEPTED", (signal.source_system, signal.source_component))
            ack = await asyncio.to_thread(gcs.recv_match, type="COMMAND_ACK", blocking=True, timeout=WALL_S)
            assert (ack.command, ack.result, ack.get_srcComponent()) == (mavlink.MAV_CMD_NAV_LAND, 0, 191)

            gcs.mav.command_long_send(1, 191, mavlink.MAV_CMD_DO_SET_SERVO, 0, 1, 1500, 0, 0, 0, 0, 0)
            ack = await asyncio.to_thread(gcs.recv_match, type="COMMAND_ACK", blocking=True, timeout=WALL_S)
            assert (ack.command, ack.result) == (mavlink.MAV_CMD_DO_SET_SERVO, mavlink.MAV_RESULT_UNSUPPORTED)
            assert link.signals.empty() and link.counters.commands_unsupported == 1
        finally:
            gcs.close()
            link.close()

    run(scenario())


def test_a_serial_port_carries_the_link():
    """A pseudo-terminal stands in for /dev/ttyACM0: the autopilot's heartbeat arrives over it."""
    controller, port = os.openpty()
    autopilot = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    heartbeat = autopilot.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                           mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, mavlink.MAV_STATE_STANDBY)

    async def scenario():
        link = MavlinkLink(f"{os.ttyname(port)},115200")
        connecting = asyncio.ensure_future(link.connect(timeout_s=5.0))
        try:
            while not connecting.done():
                os.write(controller, heartbeat.pack(autopilot))
                await asyncio.sleep(0.05)
            await connecting
            assert link.connected and link.target == (1, 1)
            assert link.spec.kind == "serial" and link.spec.baud == 115200
        finally:
            link.close()

    try:
        run(scenario())
    finally:
        os.close(controller)
        os.close(port)
