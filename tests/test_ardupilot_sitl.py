"""The companion on ArduPilot's own ArduCopter SITL: its ship is the moving deck (0.5 m/s, 12 m circle).

Skipped unless ARDUPILOT_SITL names an arducopter binary (config/ardupilot/README.md says how to build one).
"""
from __future__ import annotations

from sitl_mock.lab.ardupilot_demo import run_ardupilot_demo


def test_a_full_cycle_on_the_real_arducopter_lands_disarms_on_the_deck_and_rides_with_it(arducopter_sitl):
    binary, _ = arducopter_sitl
    lines = []
    ok, summary = run_ardupilot_demo(binary, cycles=1, ship_speed_mps=0.5, echo=lines.append)
    assert ok, summary + "\n" + "\n".join(lines[-40:])


def test_a_gps_lost_while_tracking_on_the_real_arducopter_lands_on_the_deck_before_its_ekf_failsafe(arducopter_sitl):
    # 0.5 s into TRACKING the SITL's GPS goes for good; the EKF failsafe would switch to LAND about 8 s later
    # (the test below), wherever the drone is. Measured: TRACKING -> LANDING 0.3 s after, contact 5.7 s after.
    binary, _ = arducopter_sitl
    lines = []
    ok, summary = run_ardupilot_demo(binary, cycles=1, ship_speed_mps=0.5, echo=lines.append,
                                     gps_off_in_tracking_s=0.5)
    assert any("SIM_GPS1_ENABLE 0 sent" in line for line in lines)
    assert any("TRACKING -> LANDING: GPS lost" in line for line in lines), "\n".join(lines[-40:])
    assert not any("EKF Failsafe" in line for line in lines)
    assert ok, summary + "\n" + "\n".join(lines[-40:])


def test_an_ekf_lost_while_tracking_on_the_real_arducopter_lands_on_the_deck_in_guided_nogps(arducopter_sitl, tmp_path):
    # Without the GPS-lost rule the GPS's loss becomes the EKF's about 7 s later (no horizontal position in
    # EKF_STATUS_REPORT); the companion then takes GUIDED_NOGPS, where the EKF failsafe that follows 1 s later
    # takes no action, and lands by attitude targets. Measured at 021b18d (ship 1 m/s): the EKF lost 7.7 s after
    # the GPS, contact 12.9 s later, 0.110 m from the deck's centre.
    config = tmp_path / "no_gps_rule.yaml"
    config.write_text("extends: ardupilot\nmission:\n  gps_loss_descent_mps: 0.0\ncycles:\n  land_after_s: 20.0\n")
    binary, _ = arducopter_sitl
    lines = []
    ok, summary = run_ardupilot_demo(binary, cycles=1, ship_speed_mps=1.0, config=str(config), echo=lines.append,
                                     gps_off_in_tracking_s=0.5)
    assert any("TRACKING -> LANDING: EKF lost" in line for line in lines), "\n".join(lines[-40:])
    assert any("DO_SET_MODE (set_mode=GUIDED_NOGPS): ACCEPTED" in line for line in lines)
    assert not any("changed to LAND" in line for line in lines)
    assert ok, summary + "\n" + "\n".join(lines[-40:])


def test_a_10_s_link_outage_while_tracking_on_the_real_arducopter_stops_the_vehicle_then_it_tracks_and_lands(
        arducopter_sitl, tmp_path):
    # What the faults table's wire trials fly against the mock ("link outage", severe): nothing through for 10 s.
    # ArduCopter's GUID_TIMEOUT (3 s) stops the vehicle, the companion declares the link lost after 5 s without a
    # heartbeat and reconnects once it is back, re-localizes and tracks. The land signal 30 s after tracking (re)starts,
    # after the outage. Measured at 205681f: 1 s before the link came back the vehicle at 0.03 m/s, the deck at
    # 0.49 m/s, 3.0 m apart; reconnected 2 s after; landed 0.062 m from the deck's centre.
    import re

    config = tmp_path / "late_land.yaml"
    config.write_text("extends: ardupilot\ncycles:\n  land_after_s: 30.0\n")
    binary, _ = arducopter_sitl
    lines = []
    ok, summary = run_ardupilot_demo(binary, cycles=1, ship_speed_mps=0.5, config=str(config), echo=lines.append,
                                     link_outage_in_tracking=(2.0, 10.0))
    assert any("autopilot link lost (no heartbeat" in line for line in lines), "\n".join(lines[-40:])
    before_back = next(line for line in lines if "1 s before the link is back" in line)
    vehicle, deck = (float(v) for v in re.search(r"vehicle ([\d.]+) m/s, deck ([\d.]+) m/s", before_back).groups())
    assert vehicle < 0.15 and deck > 0.4, before_back              # stopped by GUID_TIMEOUT; the deck drove on
    assert sum("connected to the autopilot" in line for line in lines) == 2
    assert ok, summary + "\n" + "\n".join(lines[-40:])


def test_a_gps_loss_in_a_guided_hover_ends_in_the_ekf_failsafe_s_land_after_dead_reckoning(arducopter_sitl):
    # What the mock's gps_losses fault models (sitl_mock/sim/faults.py): no GPS, the EKF dead-reckons with its
    # variances low, and about 8 s later ArduCopter's EKF failsafe (FS_EKF_ACTION 1) switches GUIDED to LAND.
    import time

    from pymavlink import mavutil

    from sitl_mock.lab.ardupilot_demo import ArduCopterSitl

    binary, _ = arducopter_sitl
    sitl = ArduCopterSitl(binary, ship_speed_mps=0.0)
    try:
        m = mavutil.mavlink_connection("tcp:127.0.0.1:5760", source_system=255, retries=30)
        m.wait_heartbeat(timeout=60)
        m.mav.request_data_stream_send(m.target_system, m.target_component, mavutil.mavlink.MAV_DATA_STREAM_ALL, 10, 1)

        def until(done, timeout_s: float, what: str, on_message=lambda msg: None):
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                msg = m.recv_match(blocking=True, timeout=0.2)
                if msg is not None:
                    on_message(msg)
                if done():
                    return
            raise AssertionError(f"no {what} within {timeout_s:g} s")

        def armed() -> bool:
            hb = m.messages.get("HEARTBEAT")
            return hb is not None and bool(hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

        def flags() -> int:
            report = m.messages.get("EKF_STATUS_REPORT")
            return report.flags if report is not None else 0

        until(lambda: flags() & mavutil.mavlink.EKF_POS_HORIZ_ABS, 90.0, "EKF with an absolute position")
        m.set_mode("GUIDED")
        until(lambda: m.flightmode == "GUIDED", 10.0, "GUIDED")
        deadline = time.monotonic() + 60.0
        while not armed() and time.monotonic() < deadline:    # the pre-arm checks pass some seconds after the EKF
            m.mav.command_long_send(m.target_system, m.target_component,
                                    mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            m.recv_match(type="HEARTBEAT", blocking=True, timeout=2.0)
        assert armed()
        m.mav.command_long_send(m.target_system, m.target_component, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF,
                                0, 0, 0, 0, 0, 0, 0, 4.0)
        until(lambda: "GLOBAL_POSITION_INT" in m.messages and m.messages["GLOBAL_POSITION_INT"].relative_alt > 3500,
              30.0, "the takeoff to 3.5 m")

        m.mav.param_set_send(m.target_system, m.target_component, b"SIM_GPS1_ENABLE", 0,
                             mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        gps_off = time.monotonic()
        variances: list[float] = []

        def record(msg) -> None:
            if msg.get_type() == "EKF_STATUS_REPORT":
                variances.append(max(msg.velocity_variance, msg.pos_horiz_variance, msg.pos_vert_variance))

        until(lambda: m.flightmode == "LAND", 20.0, "LAND after the GPS went", record)
        after_s = time.monotonic() - gps_off
        assert 5.0 < after_s < 12.0, f"LAND {after_s:.1f} s after the GPS went (8.2 s measured)"
        assert variances and max(variances) < 0.8      # the position lost, not a variance past FS_EKF_THRESH
    finally:
        sitl.stop()
