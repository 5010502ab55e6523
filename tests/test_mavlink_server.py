"""The mock on the wire: a real pymavlink connection to a sped-up mock in a background thread.

Durations that matter are measured in simulated time, from the time_boot_ms
the mock stamps on its telemetry, never from wall-clock sleeps.
"""
from __future__ import annotations

import math
import os

os.environ.setdefault("MAVLINK20", "1")   # talk MAVLink 2 from the first byte, like a modern GCS

import pytest
from pymavlink import mavutil

from sitl_mock import cli
from sitl_mock.sim.autopilot import Mode
from sitl_mock.sim.sensors import SensorConfig
from sitl_mock.wire.runner import Runner
from sitl_mock.sim.scenario import Scenario
from sitl_mock.sim.ugv import UgvConfig
from sitl_mock.sim.world import WorldConfig

mav = mavutil.mavlink
SPEEDUP = 10.0
WALL_TIMEOUT_S = 10.0       # generous: every wait below ends on a sim-time event long before this
VEL_ONLY = 0b0000_1101_1100_0111   # use vx, vy, vz; ignore position, acceleration, yaw, yaw rate
GUIDED, LOITER, STABILIZE = Mode.GUIDED, Mode.LOITER, Mode.STABILIZE


# A stationary UGV: the drone starts on a deck that does not move, so displacements are the drone's own.
STILL_DECK = Scenario(world=WorldConfig(ugv=UgvConfig(trajectory="stationary")))


@pytest.fixture
def mock():
    runner = Runner(STILL_DECK, speedup=SPEEDUP, endpoints=["tcpin:127.0.0.1:0", "tcpin:127.0.0.1:0"], frame_port=None)
    runner.start()
    yield runner
    runner.stop()


def connect(runner: Runner, index: int = 0):
    link = mavutil.mavlink_connection(f"tcp:127.0.0.1:{runner.server.tcp_ports[index]}", source_system=255)
    assert link.wait_heartbeat(timeout=WALL_TIMEOUT_S) is not None
    return link


@pytest.fixture
def gcs(mock):
    link = connect(mock)
    yield link
    link.close()


def recv(link, msg_type, timeout=WALL_TIMEOUT_S):
    msg = link.recv_match(type=msg_type, blocking=True, timeout=timeout)
    assert msg is not None, f"no {msg_type} within {timeout} s"
    return msg


def command(link, cmd, *params, target=(1, 1)):
    params = list(params) + [0.0] * (7 - len(params))
    link.mav.command_long_send(*target, cmd, 0, *params)
    return ack_for(link, cmd)


def ack_for(link, cmd):
    while True:
        ack = recv(link, "COMMAND_ACK")
        if ack.command == cmd:
            return ack.result


def set_interval(link, msg_id, rate_hz):
    assert command(link, mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate_hz) == mav.MAV_RESULT_ACCEPTED


def set_mode(link, custom_mode):
    result = command(link, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode)
    assert result == mav.MAV_RESULT_ACCEPTED


def send_velocity(link, vn, ve, vd):
    link.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, VEL_ONLY,
                                                0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0)


def positions(link, duration_s, each=None):
    """LOCAL_POSITION_NED messages over duration_s of sim time; `each(msg)` is called on every one."""
    out = [recv(link, "LOCAL_POSITION_NED")]
    while out[-1].time_boot_ms - out[0].time_boot_ms < duration_s * 1000:
        if each is not None:
            each(out[-1])
        out.append(recv(link, "LOCAL_POSITION_NED"))
    return out


def wait_until(link, msg_type, predicate, sim_timeout_s, seen=None):
    """First msg_type message satisfying predicate, failing after sim_timeout_s of sim time (the clock is
    LOCAL_POSITION_NED's time_boot_ms, so that stream must be on). Every message read is appended to `seen`."""
    t_end = None
    while True:
        msg = recv(link, None)
        if seen is not None:
            seen.append(msg)
        if msg.get_type() == msg_type and predicate(msg):
            return msg
        if msg.get_type() == "LOCAL_POSITION_NED":
            t_end = t_end or msg.time_boot_ms + sim_timeout_s * 1000
            assert msg.time_boot_ms < t_end, f"no matching {msg_type} within {sim_timeout_s} s of sim time"


def collect_types(link, heartbeats):
    """Types of every message received while `heartbeats` heartbeats (1 Hz of sim time) arrive."""
    types, seen = set(), 0
    while seen < heartbeats:
        msg = recv(link, None)
        types.add(msg.get_type())
        seen += msg.get_type() == "HEARTBEAT"
    return types


def mean(values):
    values = list(values)
    return sum(values) / len(values)


# -- heartbeat and streaming -------------------------------------------------------
def test_heartbeat_identifies_a_disarmed_arducopter_in_stabilize(gcs):
    hb = recv(gcs, "HEARTBEAT")
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.type == mav.MAV_TYPE_QUADROTOR
    assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.custom_mode == STABILIZE
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mav.MAV_STATE_STANDBY


def test_only_heartbeats_stream_until_asked(gcs):
    assert collect_types(gcs, heartbeats=3) == {"HEARTBEAT"}


def test_set_message_interval_streams_at_sim_time_rate_and_minus_one_stops_it(gcs):
    set_interval(gcs, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20.0)
    msgs = positions(gcs, 3.0)
    period_ms = (msgs[-1].time_boot_ms - msgs[0].time_boot_ms) / (len(msgs) - 1)
    # The schedule keeps the nominal period on average; single gaps are quantised to the 1/120 s physics step.
    assert period_ms == pytest.approx(50.0, abs=1.0)
    result = command(gcs, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, -1)
    assert result == mav.MAV_RESULT_ACCEPTED
    # Anything sent before the change arrived before the ack, on the same stream.
    assert collect_types(gcs, heartbeats=2) == {"HEARTBEAT"}


def test_distance_sensor_comes_at_the_sensor_rate_however_fast_it_is_asked_for(gcs):
    set_interval(gcs, mav.MAVLINK_MSG_ID_DISTANCE_SENSOR, 50.0)
    first = recv(gcs, "DISTANCE_SENSOR")
    msgs = [first]
    while msgs[-1].time_boot_ms - first.time_boot_ms < 3000:
        msgs.append(recv(gcs, "DISTANCE_SENSOR"))
    period_ms = (msgs[-1].time_boot_ms - first.time_boot_ms) / (len(msgs) - 1)
    assert period_ms == pytest.approx(100.0, abs=5.0)      # the rangefinder's 10 Hz
    assert first.orientation == mav.MAV_SENSOR_ROTATION_PITCH_270
    assert first.type == mav.MAV_DISTANCE_SENSOR_ULTRASOUND
    assert (first.min_distance, first.max_distance) == (20, 1000)           # ArduPilot's default minimum
    assert 0 <= first.current_distance < first.min_distance    # on the deck: below it, as ArduPilot's SITL sends


def test_request_data_stream_position_gives_global_position_at_the_origin(gcs):
    gcs.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_POSITION, 5, 1)
    msg = recv(gcs, "GLOBAL_POSITION_INT")
    assert msg.lat / 1e7 == pytest.approx(-35.363261, abs=1e-5)
    assert msg.lon / 1e7 == pytest.approx(149.165230, abs=1e-5)
    assert msg.alt / 1000 == pytest.approx(584.0, abs=0.2)
    assert abs(msg.relative_alt) < 200
    recv(gcs, "LOCAL_POSITION_NED")


def test_request_message_sends_autopilot_version_and_home_once_set(gcs):
    assert command(gcs, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mav.MAV_RESULT_ACCEPTED
    version = recv(gcs, "AUTOPILOT_VERSION")
    assert version.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert version.capabilities & mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    assert version.capabilities & mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    assert version.flight_sw_version >> 8 == 0x040700
    # ArduCopter accepts the request before home is set, and sends nothing.
    assert command(gcs, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION) == mav.MAV_RESULT_ACCEPTED
    assert "HOME_POSITION" not in collect_types(gcs, heartbeats=2)
    assert command(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert command(gcs, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION) == mav.MAV_RESULT_ACCEPTED
    home = recv(gcs, "HOME_POSITION")
    assert home.latitude / 1e7 == pytest.approx(-35.363261, abs=1e-5)
    assert command(gcs, mav.MAV_CMD_REQUEST_MESSAGE, 60000) == mav.MAV_RESULT_FAILED


def test_timesync_is_answered_with_sim_time(gcs):
    set_interval(gcs, mav.MAVLINK_MSG_ID_ATTITUDE, 10.0)
    before = recv(gcs, "ATTITUDE").time_boot_ms
    gcs.mav.timesync_send(0, 123456789)
    reply = recv(gcs, "TIMESYNC")
    assert reply.ts1 == 123456789
    assert before <= reply.tc1 / 1e6 <= before + 1000


# -- commands ---------------------------------------------------------------------------
def test_command_results(gcs):
    assert command(gcs, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 4.0) == mav.MAV_RESULT_FAILED   # not GUIDED
    assert command(gcs, mav.MAV_CMD_USER_1) == mav.MAV_RESULT_UNSUPPORTED
    assert command(gcs, mav.MAV_CMD_DO_SET_MODE, 0, GUIDED) == mav.MAV_RESULT_DENIED   # no CUSTOM_MODE flag
    assert command(gcs, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 99) == mav.MAV_RESULT_FAILED
    assert command(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, math.nan) == mav.MAV_RESULT_DENIED
    gcs.mav.command_int_send(1, 1, 0, mav.MAV_CMD_DO_SET_MODE, 0, 0,
                             mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED, 0, 0, 0, 0, 0)
    assert ack_for(gcs, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_ACCEPTED
    assert command(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    hb = recv(gcs, "HEARTBEAT")
    assert hb.custom_mode == GUIDED and hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    # COMMAND_INT takeoff must give its altitude relative to home, as ArduCopter requires.
    gcs.mav.command_int_send(1, 1, mav.MAV_FRAME_LOCAL_NED, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0, 4.0)
    assert ack_for(gcs, mav.MAV_CMD_NAV_TAKEOFF) == mav.MAV_RESULT_DENIED


def test_set_mode_message_is_acked_as_command_11(gcs):
    gcs.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LOITER)
    ack = recv(gcs, "COMMAND_ACK")
    assert (ack.command, ack.result) == (11, mav.MAV_RESULT_ACCEPTED)
    assert (ack.target_system, ack.target_component) == (255, 0)
    hb = recv(gcs, "HEARTBEAT")
    assert hb.custom_mode == LOITER and hb.base_mode & mav.MAV_MODE_FLAG_GUIDED_ENABLED


def test_commands_for_another_component_or_system_are_forwarded_not_answered(mock, gcs):
    companion = connect(mock, index=1)
    try:
        command_to = dict(command=mav.MAV_CMD_COMPONENT_ARM_DISARM, confirmation=0, param1=1, param2=0, param3=0,
                          param4=0, param5=0, param6=0, param7=0)
        gcs.mav.command_long_send(target_system=1, target_component=191, **command_to)
        gcs.mav.command_long_send(target_system=42, target_component=1, **command_to)
        forwarded = [recv(companion, "COMMAND_LONG"), recv(companion, "COMMAND_LONG")]
        assert [(m.target_system, m.target_component) for m in forwarded] == [(1, 191), (42, 1)]
        assert all(m.get_srcSystem() == 255 for m in forwarded)       # passed on unchanged
        assert "COMMAND_ACK" not in collect_types(gcs, heartbeats=2)
        assert not recv(gcs, "HEARTBEAT").base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
        assert mock.server.counters.not_for_us == 2
    finally:
        companion.close()


def test_broadcasts_from_one_client_reach_the_others(mock, gcs):
    companion = connect(mock, index=1)
    try:
        companion.mav.statustext_send(mav.MAV_SEVERITY_INFO, b"companion: TRACKING")
        msg = recv(gcs, "STATUSTEXT")
        assert msg.text == "companion: TRACKING" and msg.get_srcSystem() == companion.mav.srcSystem
    finally:
        companion.close()


def test_garbage_on_the_link_is_counted_and_does_not_stop_the_mock(mock, gcs):
    good = mav.MAVLink(None, srcSystem=255)
    arm = good.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    frame = bytearray(arm.pack(good))
    frame[-1] ^= 0xFF                                            # break its checksum
    unknown = bytes([0xFD, 1, 0, 0, 0, 255, 0, 0x60, 0xEA, 0x00, 0x42, 0x00, 0x00])   # msg id 60000
    garbage = bytes(range(1, 200)) * 5                           # no 0xFD / 0xFE start bytes in here
    gcs.write(garbage + bytes(frame) + unknown)
    set_mode(gcs, GUIDED)                                        # still answered
    c = mock.server.counters
    assert c.garbage_bytes == len(garbage)
    assert (c.bad_crc, c.unknown_messages) == (1, 1)
    assert not recv(gcs, "HEARTBEAT").base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED   # the corrupted arm did nothing


def test_two_clients_get_heartbeats_and_their_own_rates(mock, gcs):
    other = connect(mock, index=1)
    try:
        set_interval(gcs, mav.MAVLINK_MSG_ID_ATTITUDE, 10.0)
        set_interval(other, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10.0)
        recv(gcs, "ATTITUDE")
        recv(other, "LOCAL_POSITION_NED")
        assert collect_types(gcs, heartbeats=2) == {"HEARTBEAT", "ATTITUDE"}
        assert collect_types(other, heartbeats=2) == {"HEARTBEAT", "LOCAL_POSITION_NED"}
        assert mock.server.client_count == 2
    finally:
        other.close()


def test_udpout_reaches_a_ground_station_and_takes_its_replies():
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255)
    runner = Runner(STILL_DECK, speedup=SPEEDUP, frame_port=None,
                    endpoints=[f"udpout:127.0.0.1:{gcs.port.getsockname()[1]}"]).start()
    try:
        assert gcs.wait_heartbeat(timeout=WALL_TIMEOUT_S) is not None
        set_mode(gcs, GUIDED)               # the ground station answers the sender, as it would ArduPilot
        assert runner.server.client_count == 1     # its replies come from the address sent to: one peer
    finally:
        gcs.close()
        runner.stop()


# -- flying -----------------------------------------------------------------------------
def moved(samples, axis: str) -> float:
    """How far a coordinate moved over the samples: the mean of the last fifth minus that of the first fifth,
    so that one noisy EKF sample at either end does not decide it."""
    k = max(1, len(samples) // 5)
    return mean(getattr(m, axis) for m in samples[-k:]) - mean(getattr(m, axis) for m in samples[:k])


def still_bound_m(samples) -> float:
    """Five standard deviations of `moved` for a vehicle that does not move, from the mock's EKF noise model:
    per-sample noise averaged over a fifth of the samples at each end, plus the random walk of its drift."""
    c, k = SensorConfig(), max(1, len(samples) // 5)
    span_s = (samples[-1].time_boot_ms - samples[0].time_boot_ms) / 1000.0
    return 5.0 * math.sqrt(2.0 * c.ekf_pos_noise_m ** 2 / k + c.ekf_drift_m_per_sqrt_s ** 2 * span_s)


def test_guided_flight_takeoff_velocity_timeout_loiter_and_land(gcs):
    set_interval(gcs, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10.0)
    set_interval(gcs, mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 10.0)
    set_mode(gcs, GUIDED)
    assert command(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED

    # Climbing at 1 m/s asked for on the deck: only a takeoff lifts a landed vehicle.
    on_deck = positions(gcs, 2.0, each=lambda m: send_velocity(gcs, 0, 0, -1.0))
    assert abs(moved(on_deck, "z")) < still_bound_m(on_deck)
    assert wait_until(gcs, "EXTENDED_SYS_STATE", lambda m: True, 1).landed_state == mav.MAV_LANDED_STATE_ON_GROUND

    assert command(gcs, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 4.0) == mav.MAV_RESULT_ACCEPTED
    wait_until(gcs, "LOCAL_POSITION_NED", lambda m: m.z < -3.9, sim_timeout_s=15)
    positions(gcs, 2.0)            # settle at 4 m

    # 0.5 m/s north for 10 s, a setpoint on every 10 Hz position report. Expected 0.5 * (10 - 0.6) = 4.7 m:
    # ArduCopter's input shaping puts the desired position ~0.6 s behind the setpoints and its position loop
    # holds the airframe to it (the model from hover: 4.71 m); +-0.4 m covers EKF noise and drift (a few cm),
    # the 0.1 s sampling of the reports (5 cm), and the sim time the first setpoint spends on the wire.
    legs = positions(gcs, 10.0, each=lambda m: send_velocity(gcs, 0.5, 0, 0))
    t_last = legs[-2].time_boot_ms            # the last setpoint went out on this report
    north, east = legs[-1].x - legs[0].x, legs[-1].y - legs[0].y
    assert north == pytest.approx(4.7, abs=0.4)
    assert abs(east) < 0.3

    # No more setpoints: ArduCopter keeps the last velocity for GUID_TIMEOUT (3 s), then stops.
    after = positions(gcs, 5.5)
    assert mean(m.vx for m in after if 1500 <= m.time_boot_ms - t_last <= 2800) > 0.4
    stopped = [m for m in after if m.time_boot_ms - t_last >= 4500]
    assert abs(mean(m.vx for m in stopped)) < 0.1
    assert abs(moved(stopped, "x")) < still_bound_m(stopped)

    # LOITER holds position: guided setpoints are ignored.
    set_mode(gcs, LOITER)
    held = positions(gcs, 2.0, each=lambda m: send_velocity(gcs, 0.5, 0, 0))
    # It may settle on its hold point, taken from one noisy EKF sample at the switch; following the setpoints
    # would have moved it 1 m.
    hold_point_error_m = 5.0 * math.sqrt(2.0) * SensorConfig().ekf_pos_noise_m
    assert math.hypot(moved(held, "x"), moved(held, "y")) < still_bound_m(held) + hold_point_error_m

    assert command(gcs, mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
    seen = []
    wait_until(gcs, "EXTENDED_SYS_STATE", lambda m: m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND, 20, seen)
    hb = wait_until(gcs, "HEARTBEAT", lambda m: not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, 3, seen)
    assert hb.custom_mode == Mode.LAND and hb.system_status == mav.MAV_STATE_STANDBY      # still LAND, disarmed
    assert "Disarming motors: landed" in [m.text for m in seen if m.get_type() == "STATUSTEXT"]


# -- the command line ------------------------------------------------------------------
def test_cli_runs_for_a_sim_duration_and_says_what_it_serves(capsys):
    assert cli.main(["--duration", "2", "--speedup", "0", "--no-camera", "--mavlink", "tcpin:127.0.0.1:0"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and "MAVLink on tcpin:127.0.0.1:" in out


def test_cli_bad_scenario_or_option_is_one_line_and_exit_2(capsys):
    assert cli.main(["--scenario", "no-such-scenario", "--no-camera"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no-such-scenario" in err
    with pytest.raises(SystemExit) as exit_:
        cli.main(["--speedup", "fast"])
    assert exit_.value.code == 2 and capsys.readouterr().err.count("\n") == 1


def test_cli_overrides_apply_to_the_scenario():
    argv = ["run", "--ugv-trajectory", "linear", "--vx", "1.5", "--wz", "0", "--seed", "7"]
    args = cli.build_parser().parse_args(argv)
    world = cli.scenario_from_args(args).world
    assert (world.ugv.trajectory, world.ugv.v_mps, world.ugv.w_radps, world.seed) == ("linear", 1.5, 0.0, 7)
