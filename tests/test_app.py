"""The flight service against the mock, over MAVLink and the frame stream: signals and safety cases.

Each test flies the mock (sped up) with the companion service in-process; the outcome is judged by the
mock's ground truth and by what the autopilot model did, never by the service's own word alone.
"""
from __future__ import annotations

import csv
import dataclasses
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from companion.config import load_config
from companion.config_loader import ConfigError
from companion.flight_log import COLUMNS
from sitl_mock.sim.autopilot import Mode
from sitl_mock.sim.scenario import Scenario
from sitl_mock.sim.sensors import SensorConfig
from tests.flight_rig import Rig

# 200 mAh at 12 A: about 1 % every 0.6 s of flight.
SMALL_BATTERY = Scenario(world=dataclasses.replace(Scenario().world, sensors=SensorConfig(battery_capacity_mah=200.0)))
# Every test's flight starts the same way: signal takeoff, climb to 4 m over the deck, track it.
TAKEOFF_TO_TRACKING_S = 20.0


@pytest.fixture
def rig():
    rig = Rig()
    yield rig
    rig.close()


def take_off(rig: Rig) -> None:
    rig.wait_for(lambda: rig.service.link is not None and rig.service.link.connected, 10.0, "connected")
    rig.wait_for(lambda: rig.service.preflight() == [],
                 10.0, "preflight checks pass")
    result = rig.signal("takeoff")
    assert result.result == "ACCEPTED"
    rig.wait_state("TRACKING", TAKEOFF_TO_TRACKING_S)


def deck_offset_m(rig: Rig) -> float:
    return float(sum(v * v for v in rig.world.offset_from_deck()) ** 0.5)


def test_signals_fly_a_full_cycle_onto_the_moving_deck(rig):
    assert rig.signal("land").result == "TEMPORARILY_REJECTED"          # not flying yet
    take_off(rig)
    assert rig.autopilot.mode == Mode.GUIDED and rig.world.contact is None
    rig.wait_for(lambda: rig.service.supervisor.pipeline.mission.m.ready_to_land, 10.0, "ready to land")
    assert rig.signal("land").result == "ACCEPTED"
    rig.wait_state("LANDING", 2.0)
    rig.wait_for(lambda: not rig.autopilot.armed, 30.0, "touchdown and disarm")
    touchdown = rig.world.touchdowns[-1]
    assert touchdown.on_deck and not touchdown.crashed
    assert rig.world.contact == "deck"                  # disarmed on the deck, which carries it on
    assert rig.service.supervisor.pipeline.state.value == "LANDED"


def test_a_vehicle_armed_by_hand_on_the_deck_stays_armed(rig):
    rig.wait_for(lambda: rig.service.link is not None and rig.service.link.connected, 10.0, "connected")
    assert rig.gcs_set_mode("LOITER").accepted
    assert rig.gcs(lambda link: link.arm()).accepted
    t0 = rig.world.t
    rig.wait_for(lambda: rig.world.t > t0 + 3.0, 5.0, "3 s on the deck")
    assert rig.autopilot.armed                          # the companion did not disarm the pilot's vehicle


def test_a_ground_station_sees_the_state_changes_and_the_tracking_error(rig):
    gcs = mavutil.mavlink_connection(rig.gcs_url, source_system=254, source_component=190)
    try:
        take_off(rig)
        texts, errors = [], []
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not (errors and any("TRACKING" in t for t in texts)):
            msg = gcs.recv_match(type=["STATUSTEXT", "NAMED_VALUE_FLOAT"], blocking=True, timeout=0.5)
            if msg is not None and msg.get_type() == "STATUSTEXT":
                texts.append(msg.text)
            elif msg is not None and msg.name == "err_xy":
                errors.append(msg.value)
        assert any("TAKING_OFF -> TRACKING" in t for t in texts), texts
        assert errors and all(0.0 <= e < 1.0 for e in errors)             # tracking the deck, within a metre
    finally:
        gcs.close()


def test_abort_during_landing_climbs_back_and_tracks(rig):
    take_off(rig)
    rig.wait_for(lambda: rig.service.supervisor.pipeline.mission.m.ready_to_land, 10.0, "ready to land")
    rig.signal("land")
    rig.wait_for(lambda: rig.service.supervisor.pipeline.state.value == "LANDING" and rig.world.truth.p_world[2] > -3.5,
                 15.0, "descending")
    assert rig.signal("abort").result == "ACCEPTED"
    rig.wait_state("TRACKING", 2.0)
    rig.wait_for(lambda: -rig.world.truth.p_world[2] - 0.5 > 3.8, 10.0, "back at 4 m above the deck")
    assert rig.world.contact is None and deck_offset_m(rig) < 0.6


def test_takeoff_is_denied_with_a_reason_when_the_camera_delivers_nothing():
    rig = Rig(frame_relay=True)
    rig.frames.frozen()
    rig.wait_for(lambda: rig.service.camera is not None and rig.service.link is not None
                 and rig.service.camera.frozen_for_s(rig.service.link.autopilot_time()) > 1.0, 5.0, "camera silent")
    try:
        assert rig.signal("takeoff").result == "DENIED"
        assert not rig.autopilot.armed and rig.service.supervisor.pipeline.state.value == "LANDED"
    finally:
        rig.close()


def test_pilot_taking_over_stops_the_setpoints_at_once_and_takeoff_resumes(rig):
    take_off(rig)
    assert rig.gcs_set_mode("LOITER").accepted                              # the pilot's ground station
    # The mode comes in the autopilot's 1 Hz HEARTBEAT; in between ArduCopter ignores setpoints outside GUIDED.
    rig.wait_for(lambda: rig.service.supervisor.suspended and not rig.service.streaming, 1.5, "the service notices")
    t_noticed = rig.world.t                  # a setpoint already on its way (relay, socket) lands within 0.2 s
    rig.wait_for(lambda: rig.world.t > t_noticed + 0.2, 2.0, "the wire drained")
    ignored = rig.autopilot.ignored_setpoints                                # setpoints outside GUIDED
    t0 = rig.world.t
    rig.wait_for(lambda: rig.world.t > t0 + 2.0, 5.0, "2 s in LOITER")
    assert rig.autopilot.ignored_setpoints == ignored                        # not one setpoint more
    assert rig.autopilot.mode == Mode.LOITER                                 # the pilot's mode is left alone
    assert rig.signal("takeoff").result == "ACCEPTED"
    rig.wait_for(lambda: rig.autopilot.mode == Mode.GUIDED and rig.service.supervisor.in_control, 3.0, "GUIDED again, ours")
    rig.wait_state("TRACKING", 15.0)
    rig.wait_for(lambda: deck_offset_m(rig) < 0.5, 20.0, "following the deck again")


def test_autopilot_link_lost_stops_commanding_then_reconnects_and_resumes(rig):
    take_off(rig)
    rig.mavlink.silent()
    # Declared lost heartbeat_timeout_s after the last heartbeat, which came up to 1 s before the silence.
    rig.wait_for(lambda: rig.service.link is None or not rig.service.link.connected,
                 rig.config.service.link.heartbeat_timeout_s + 2.0, "link declared lost")
    assert not rig.service.supervisor.in_control
    rig.mavlink.resume()
    rig.wait_for(lambda: rig.service.link is not None and rig.service.link.connected, 10.0, "reconnected")
    rig.wait_state("TRACKING", 20.0)                    # resumed from the air: re-localized, tracking
    assert rig.world.contact is None and rig.autopilot.mode == Mode.GUIDED
    rig.wait_for(lambda: deck_offset_m(rig) < 0.5, 20.0, "following the deck again")


def test_camera_frozen_relocalizes_then_holds_in_brake_and_reports():
    rig = Rig(frame_relay=True)
    try:
        take_off(rig)
        rig.frames.frozen()
        rig.wait_state("RELOCALIZING", 2.0)
        rig.wait_for(lambda: rig.autopilot.mode == Mode.BRAKE, 6.0, "hold in BRAKE")
        assert rig.service.supervisor.suspended and not rig.service.supervisor.in_control
        assert rig.world.contact is None                # holding in the air, not flying home (RTL)
    finally:
        rig.close()


def process_take_off(rig: Rig):
    """`companion run` as its own process, flown up to 4 m by an operator's takeoff signal."""
    proc = rig.start_process()
    rig.wait_for(lambda: rig.signal_quietly("takeoff") == "ACCEPTED", 15.0, "the process takes a takeoff signal")
    rig.wait_for(lambda: -rig.world.truth.p_world[2] - 0.5 > 3.5 and rig.autopilot.mode == Mode.GUIDED,
                 TAKEOFF_TO_TRACKING_S, "at 4 m in GUIDED")
    return proc


def last_logged_t(log_dir) -> float:
    """The t of the last complete row of the newest flight log in log_dir."""
    newest = max(Path(log_dir).glob("flight-*.csv"))
    rows = [r for r in csv.reader(newest.read_text().splitlines()) if r and not r[0].startswith("#")]
    return max(float(r[0]) for r in rows[1:] if len(r) == len(COLUMNS))


def test_restart_mid_flight_resumes_from_the_air_and_never_assumes_landed():
    rig = Rig(service=False)
    try:
        proc = process_take_off(rig)
        proc.kill()                                      # a crash: no cleanup, no hold
        proc.wait(5)
        # The flight log lost at most the last second: its setpoint stream ran until the process died.
        died_t = rig.autopilot.last_setpoint_t
        assert died_t - last_logged_t(rig.log_dir) <= 1.0
        rig.start_service()
        rig.wait_for(lambda: rig.service.link is not None and rig.service.link.connected, 10.0, "connected")
        rig.wait_for(lambda: rig.service.supervisor.pipeline.state.value in ("RELOCALIZING", "TRACKING"), 3.0, "resumed")
        rig.wait_state("TRACKING", 20.0)
        assert rig.world.contact is None and rig.autopilot.armed
        rig.wait_for(lambda: deck_offset_m(rig) < 0.5, 20.0, "following the deck again")
    finally:
        rig.close()


def test_sigterm_in_flight_leaves_the_vehicle_holding_in_brake():
    rig = Rig(service=False)
    try:
        proc = process_take_off(rig)
        proc.terminate()                                 # SIGTERM, as systemd stops the service
        out, _ = proc.communicate(timeout=15)
        assert proc.returncode == 0, out
        assert "switching to BRAKE" in out
        assert rig.autopilot.mode == Mode.BRAKE and rig.autopilot.armed
        assert rig.world.contact is None
    finally:
        rig.close()


def test_battery_low_with_the_deck_in_view_lands_on_it():
    # 80 % comes during tracking.
    rig = Rig(SMALL_BATTERY, service_changes={"safety": {"battery_low_pct": 80.0}})
    try:
        take_off(rig)
        rig.wait_state("LANDING", 15.0)
        rig.wait_for(lambda: not rig.autopilot.armed, 30.0, "touchdown and disarm")
        assert rig.world.touchdowns[-1].on_deck and rig.world.contact == "deck"
        assert rig.signal("takeoff").result == "DENIED"                     # not again on a low battery
    finally:
        rig.close()


def test_battery_low_with_the_deck_out_of_view_holds_in_brake():
    rig = Rig(SMALL_BATTERY, frame_relay=True)
    try:
        take_off(rig)
        rig.frames.frozen()                                  # no frames: the deck is out of view
        rig.wait_state("RELOCALIZING", 2.0)
        frozen_at = rig.world.t
        charge = rig.service.link.battery.remaining_pct
        assert charge < 95.0
        safety = dataclasses.replace(rig.config.service.safety, battery_low_pct=charge + 2.0)  # low from now on
        rig.service.supervisor.safety = safety
        rig.wait_for(lambda: rig.autopilot.mode == Mode.BRAKE, 1.5, "hold in BRAKE")
        assert rig.service.supervisor.battery_acted and rig.service.supervisor.suspended
        assert rig.world.t - frozen_at < rig.config.service.safety.camera_hold_after_s   # the battery's hold
        assert rig.world.contact is None
    finally:
        rig.close()


def test_rtl_is_not_a_hold_mode():
    config = load_config("sim")
    with pytest.raises(ConfigError, match="RTL"):
        from companion.config import config_from_dict
        config_from_dict({"service": {"safety": {"hold_mode": "RTL"}}})
    assert config.service.safety.hold_mode == "BRAKE"


def test_slow_vision_does_not_hold_up_the_mavlink_reader_or_the_setpoint_stream(monkeypatch):
    """Each detection made to cost 600 ms of CPU-bound Python (it keeps the GIL between switches, unlike a
    sleep). With the step on the event loop, the reader and the stream would wait 600 ms at every frame; off
    it, their gaps stay near their periods (seen at most 0.15 s with both cores busy with other work)."""
    from companion.core.detection import PlatformDetector
    from companion.mavlink.link import MavlinkLink

    slow_s, detect = 0.6, PlatformDetector.detect

    def slow_detect(self, *args, **kwargs):
        end = time.perf_counter() + slow_s
        while time.perf_counter() < end:
            pass
        return detect(self, *args, **kwargs)

    sent, read = [], []
    send, on_attitude = MavlinkLink._send_setpoint, MavlinkLink._on_attitude
    monkeypatch.setattr(PlatformDetector, "detect", slow_detect)
    monkeypatch.setattr(MavlinkLink, "_send_setpoint", lambda self, *a: (sent.append(time.monotonic()), send(self, *a)))
    monkeypatch.setattr(MavlinkLink, "_on_attitude",
                        lambda self, msg, mono: (read.append(time.monotonic()), on_attitude(self, msg, mono)))
    rig = Rig(speedup=1.0)
    try:
        rig.wait_for(lambda: rig.service.link is not None and rig.service.link.connected, 10.0, "connected")
        rig.wait_for(lambda: rig.service.preflight() == [], 10.0, "preflight checks pass")
        assert rig.signal("takeoff").result == "ACCEPTED"
        rig.wait_for(lambda: rig.service.supervisor.in_control and len(sent) > 0, 15.0, "streaming setpoints")
        t0 = time.monotonic()
        time.sleep(4.0)
        window = lambda times: [t for t in times if t >= t0]
        setpoint_gaps, attitude_gaps = np.diff(window(sent)), np.diff(window(read))
        steps = list(rig.service.stats.step_wall_s)[-5:]
        assert min(steps) >= slow_s                                   # the steps really are slow
        # 20 Hz stream (50 ms) and 50 Hz ATTITUDE (20 ms): a gap of a whole step would be 600 ms.
        assert setpoint_gaps.max() < 0.3, setpoint_gaps.max()
        assert attitude_gaps.max() < 0.3, attitude_gaps.max()
    finally:
        rig.close()


def test_a_stranger_on_the_link_cannot_make_the_drone_take_off(rig):
    """A client calling itself system 77 on the mock's second port, as a stranger would (issue: reliability and
    security): refused, counted, and the vehicle stays disarmed; the ground station's own ids still work."""
    rig.wait_for(lambda: rig.service.link is not None and rig.service.link.connected, 10.0, "connected")
    rig.wait_for(lambda: rig.service.preflight() == [], 10.0, "preflight checks pass")
    assert rig.signal("takeoff", source=(77, 190)).result == "DENIED"
    t0 = rig.world.t
    rig.wait_for(lambda: rig.world.t > t0 + 2.0, 5.0, "2 s later")
    assert not rig.autopilot.armed and rig.service.supervisor.refused_senders == 1
    assert rig.signal("takeoff").result == "ACCEPTED"
