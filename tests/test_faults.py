"""Injected faults (sitl_mock/sim/faults.py): the seeded models, the YAML keys, and the companion flying through them."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sitl_mock.cli import main as sitl_mock_main
from sitl_mock.lab.scenarios import ScenarioError, load_faults, scenario_from_dict
from companion.config import load_config
from companion.core.cycle_mission import CycleConfig
from companion.mavlink.link import EkfStatus, GpsStatus
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from sitl_mock.lab.faults_table import CONFIG, Trial, run_trial
from sitl_mock.lab.harness import LockstepFlight
from sitl_mock.sim.faults import (BatteryFaults, CameraFaultModel, CameraFaults, EkfFaults, Faults, LinkFaultModel,
                                  LinkFaults, RangefinderFaults, SensorFaultModel, WindFaults)
from sitl_mock.sim.scenario import Scenario
from sitl_mock.sim.sensors import ekf_status_flags
from sitl_mock.sim.ugv import UgvConfig
from sitl_mock.sim.vehicle import VehicleCommand
from sitl_mock.sim.world import World, WorldConfig
from sitl_mock.wire.faulty_link import FaultyLink
from tests.flight_rig import Rig
from tests.test_app import TAKEOFF_TO_TRACKING_S, deck_offset_m, take_off


def take_off_over_a_lossy_link(rig: Rig) -> None:
    """As a ground station on a lossy radio does: the takeoff signal again while the vehicle is still on the
    deck (each signal is 3 sends; at 10 % loss each way all 3 are lost about once in 140 signals)."""
    # Over this link connecting took 4-14 s of sim time while the stream requests waited for their acks one by
    # one; they go on in the background now (MavlinkLink.keep_streams), and connecting takes about 1 s.
    rig.wait_for(lambda: rig.service.link is not None and rig.service.link.connected, 10.0, "connected")
    rig.wait_for(lambda: rig.service.preflight() == [], 10.0, "preflight checks pass")
    for _ in range(5):
        if rig.signal_quietly("takeoff") == "ACCEPTED" or rig.service.supervisor.pipeline.state.value != "LANDED":
            break
    rig.wait_state("TRACKING", TAKEOFF_TO_TRACKING_S)


def test_random_loss_loses_about_its_share_and_the_same_seed_loses_the_same_messages():
    model = LinkFaultModel(LinkFaults(loss_pct=30.0), seed=1)
    lost = [model.lose(i * 0.01) for i in range(20_000)]
    assert sum(lost) / len(lost) == pytest.approx(0.30, abs=0.02)      # binomial sd 0.003
    again = LinkFaultModel(LinkFaults(loss_pct=30.0), seed=1)
    assert [again.lose(i * 0.01) for i in range(20_000)] == lost


def test_bursts_lose_everything_for_their_length_and_nothing_between():
    model = LinkFaultModel(LinkFaults(burst_every_s=5.0, burst_s=1.0), seed=3)
    lost = np.array([model.lose(i * 0.01) for i in range(100_000)])          # 1000 s at 100 Hz
    edges = np.flatnonzero(np.diff(lost.astype(int)))
    runs_s = np.diff(edges)[::2] * 0.01 if lost[edges[0] + 1] else np.diff(edges)[1::2] * 0.01
    assert np.allclose(runs_s, 1.0, atol=0.011)                              # each burst lasts 1 s
    # A burst starts on average 5 s after the last one ended: about 1 s lost in every 6.
    assert lost.mean() == pytest.approx(1.0 / 6.0, abs=0.04)


def test_an_outage_passes_nothing_then_the_link_comes_back():
    model = LinkFaultModel(LinkFaults(outages=(10.0, 3.0)), seed=0)
    assert not model.lose(9.99) and model.lose(10.0) and model.lose(12.99) and not model.lose(13.0)
    assert model.garbage(11.0) == b""


class _Wire:
    def __init__(self):
        self.sent, self.alive, self.sock, self.name = [], True, None, "test"

    def write(self, data):
        self.sent.append(data)
        return True

    def flush(self):
        pass


def test_delayed_messages_arrive_late_in_order_with_garbage_between():
    clock = [0.0]
    wire = _Wire()
    link = FaultyLink(wire, LinkFaultModel(LinkFaults(delay_s=0.2, jitter_s=0.1, garbage_hz=2.0,
                                                      garbage_bytes=8), seed=2), lambda: clock[0])
    for i in range(100):
        clock[0] = i * 0.01
        link.write(bytes([0xFD, i]))
    messages = [d for d in wire.sent if len(d) == 2]
    assert all(m[1] < 80 for m in messages)                  # none sent before its 0.2 s
    clock[0] = 2.0
    link.flush()
    messages = [d for d in wire.sent if len(d) == 2]
    assert [m[1] for m in messages] == list(range(100))     # all of them, in order
    assert sum(len(d) == 8 for d in wire.sent) >= 2


def test_camera_faults_black_overexposed_frozen_and_dropped_frames():
    model = CameraFaultModel(CameraFaults(black=(1.0, 1.0), overexposed=(2.0, 1.0), frozen=(3.0, 1.0)), seed=0)
    image = np.full((4, 4, 3), 100, np.uint8)
    assert model.frame(0.5, image) is image
    assert not model.frame(1.5, image).any()
    assert (model.frame(2.5, image) == 255).all()            # 100 x 4, clipped
    last = model.frame(2.9, image + 1)
    assert model.frame(3.5, image) is last                   # the last image again
    dropping = CameraFaultModel(CameraFaults(drop_pct=50.0), seed=0)
    kept = sum(dropping.frame(i / 30, image) is not None for i in range(3000))
    assert kept / 3000 == pytest.approx(0.5, abs=0.03)


def test_link_and_camera_faults_counted_from_their_origin_as_a_campaign_injects_them():
    link = LinkFaultModel(LinkFaults(outages=(1.0, 2.0), loss_pct=100.0, start_s=5.0, end_s=6.0), seed=0,
                          origin_s=100.0)
    assert not link.lose(1.5) and not link.lose(100.5) and link.lose(101.5) and not link.lose(103.5)
    assert link.lose(105.5) and not link.lose(106.5)         # the loss's span moved as well
    camera = CameraFaultModel(CameraFaults(black=(1.0, 1.0), disconnects=(3.0,), drop_pct=100.0, drops=(5.0, 1.0)),
                              seed=0, origin_s=50.0)
    image = np.full((4, 4, 3), 100, np.uint8)
    assert camera.frame(1.5, image) is image and not camera.frame(51.5, image).any()
    assert not camera.disconnect_due(3.0) and camera.disconnect_due(53.0) and not camera.disconnect_due(54.0)
    assert camera.frame(54.9, image) is image and camera.frame(55.5, image) is None
    assert camera.frame(56.0, image) is image


def test_a_fault_injected_in_a_running_mock_reaches_a_link_already_connected():
    # A campaign injects when the companion reaches a state, long after it connected (Runner.inject).
    rig = Rig()
    try:
        rig.wait_for(lambda: rig.service.link is not None and rig.service.link.connected, 10.0, "connected")
        # The clock's rate fitted: until then the service takes 1 (real hardware) and a heartbeat's age is halved.
        rig.wait_for(lambda: rig.service.link.timeline.fitted and rig.service.link.heartbeat_age_s() < 1.5, 5.0,
                     "heartbeats, the clock fitted")
        injected = rig.world.t
        rig.runner.inject(Faults(link=LinkFaults(outages=(0.0, 3.0))), seed=1)
        rig.wait_for(lambda: rig.world.t > injected + 2.5, 5.0, "2.5 s of the outage")
        assert rig.service.link.heartbeat_age_s() > 1.5       # nothing through: the outage acts on this link
        rig.wait_for(lambda: rig.service.link.heartbeat_age_s() < 1.5, 5.0, "heartbeats again after the outage")
        assert rig.world.t >= injected + 3.0 and rig.runner.server.link_faults.lost > 0
    finally:
        rig.close()


def test_fault_keys_are_checked_and_a_faults_file_replaces_the_scenarios(tmp_path):
    scenario = scenario_from_dict({"faults": {"link": {"loss_pct": 5, "outages": [20, 4]},
                                              "camera": {"black": [30, 2]}}})
    assert scenario.faults.link.outages == (20, 4) and scenario.faults.camera.black == (30, 2)
    with pytest.raises(ScenarioError, match="outages"):
        scenario_from_dict({"faults": {"link": {"outages": [20]}}})
    with pytest.raises(ScenarioError, match="unknown key"):
        scenario_from_dict({"faults": {"radio": {}}})
    path = tmp_path / "faults.yaml"
    path.write_text("link:\n  loss_pct: 101\n")
    with pytest.raises(ScenarioError, match="loss_pct: must be 0..100"):
        load_faults(str(path))
    assert sitl_mock_main(["--faults", str(path), "--duration", "0"]) == 2
    path.write_text("camera:\n  drop_pct: 10\n")
    assert load_faults(str(path)) == Faults(camera=CameraFaults(drop_pct=10.0))


# -- sensors and air -----------------------------------------------------------------------------------
def stationary_world(faults: Faults) -> World:
    return World(WorldConfig(ugv=UgvConfig(trajectory="stationary")), faults)


def sample_for(world: World, seconds: float, dt: float = 1 / 120) -> list:
    """Step the world (motors off) and keep every new rangefinder reading."""
    readings, last = [], world.sensors.range
    for _ in range(int(round(seconds / dt))):
        world.step(dt, VehicleCommand(), armed=False)
        if world.sensors.range is not last:
            last = world.sensors.range
            readings.append(last)
    return readings


def test_a_rangefinder_dropout_stops_its_readings_and_they_come_back():
    world = stationary_world(Faults(rangefinder=RangefinderFaults(dropouts=(1.0, 2.0))))
    readings = sample_for(world, 4.0)
    times = [r.t for r in readings]
    assert not any(1.0 <= t < 3.0 for t in times)
    assert sum(t < 1.0 for t in times) >= 9 and sum(t >= 3.0 for t in times) >= 9     # 10 Hz either side
    assert world.faults.range_dropped == pytest.approx(20, abs=1)


def test_rangefinder_spikes_hit_about_their_share_by_at_most_their_size():
    faults = Faults(rangefinder=RangefinderFaults(spikes=(0.0, 1000.0), spike_pct=30.0, spike_m=2.0))
    model = SensorFaultModel(faults, seed=4)
    out = np.array([model.range_m(i * 0.1, 5.0) for i in range(5000)])
    off = np.abs(out - 5.0) > 1e-12
    assert off.mean() == pytest.approx(0.30, abs=0.02)                  # binomial sd 0.0065
    assert np.abs(out - 5.0).max() <= 2.0 and model.range_spiked == off.sum()
    near = SensorFaultModel(faults, seed=1)
    assert min(near.range_m(i * 0.1, 0.1) for i in range(500)) == 0.0        # spiked below 0: clipped at 0


def test_an_unhealthy_ekf_reports_no_horizontal_position_and_the_companion_calls_it_unhealthy():
    world = stationary_world(Faults(ekf=EkfFaults(unhealthy=(1.0, 1.0), variance=1.5)))
    sample_for(world, 0.5)
    healthy = world.sensors.ekf
    assert healthy.position_ok and EkfStatus.uniform(0.0, ekf_status_flags(healthy), healthy.variance).problem is None
    sample_for(world, 1.0)
    sick = world.sensors.ekf
    assert not sick.position_ok and sick.variance == 1.5
    problem = EkfStatus.uniform(0.0, ekf_status_flags(sick), sick.variance).problem
    assert problem is not None and "variances at failsafe level" in problem
    sample_for(world, 1.0)
    assert world.sensors.ekf.position_ok


def test_a_gps_glitch_moves_the_local_position_by_its_size_and_back():
    world = stationary_world(Faults(ekf=EkfFaults(glitches=(1.0, 1.0), glitch_m=5.0, glitch_bearing_deg=90.0)))
    sample_for(world, 0.9)
    before = np.array(world.sensors.ekf.p_local)
    sample_for(world, 0.5)
    during = np.array(world.sensors.ekf.p_local)
    sample_for(world, 1.0)
    after = np.array(world.sensors.ekf.p_local)
    assert during[1] - before[1] == pytest.approx(5.0, abs=0.2) and abs(during[0] - before[0]) < 0.2   # east
    assert np.linalg.norm(after - before) < 0.2


def test_a_battery_sag_lowers_the_voltage_and_what_it_reports():
    world = stationary_world(Faults(battery=BatteryFaults(sags=(1.0, 1.0), sag_v=2.0, sag_remaining_pct=50.0)))
    sample_for(world, 0.5)
    v0, pct0 = world.sensors.battery.voltage_v, world.sensors.battery.remaining_pct
    sample_for(world, 1.0)
    assert world.sensors.battery.voltage_v == pytest.approx(v0 - 2.0, abs=0.05)
    assert world.sensors.battery.remaining_pct == pct0 - 50
    sample_for(world, 1.0)
    assert world.sensors.battery.voltage_v == pytest.approx(v0, abs=0.05)


def test_a_gust_blows_from_its_bearing_ramping_up_and_down():
    world = stationary_world(Faults(wind=WindFaults(gusts=(1.0, 4.0), gust_mps=6.0, gust_from_deg=270.0,
                                                    gust_rise_s=1.0)))
    winds = {}
    for t in (0.5, 1.5, 3.0, 4.5, 5.5):
        sample_for(world, t - world.t)
        winds[t] = world.wind_world()
    assert np.allclose(winds[0.5], 0.0) and np.allclose(winds[5.5], 0.0)
    assert winds[3.0] == pytest.approx([0.0, 6.0, 0.0], abs=1e-6)      # from the west: towards the east
    assert winds[1.5][1] == pytest.approx(3.0, abs=0.1) and winds[4.5][1] == pytest.approx(3.0, abs=0.1)


def test_sensor_fault_keys_load_from_yaml_and_are_checked(tmp_path):
    path = tmp_path / "faults.yaml"
    path.write_text("rangefinder:\n  dropouts: [10, 2]\nekf:\n  glitches: [20, 3]\n  glitch_m: 4\n"
                    "battery:\n  sags: [30, 5]\n  sag_v: 1.5\nwind:\n  gusts: [40, 5]\n  gust_mps: 5\n")
    faults = load_faults(str(path))
    assert faults.rangefinder.dropouts == (10, 2) and faults.ekf.glitch_m == 4
    assert faults.battery.sag_v == 1.5 and faults.wind.gusts == (40, 5)
    with pytest.raises(ScenarioError, match="spike_pct"):
        scenario_from_dict({"faults": {"rangefinder": {"spike_pct": 150}}})
    with pytest.raises(ScenarioError, match="unhealthy"):
        scenario_from_dict({"faults": {"ekf": {"unhealthy": [1, 2, 3]}}})


def test_lockstep_an_unhealthy_ekf_on_the_deck_holds_the_takeoff_until_it_recovers():
    faults = Faults(ekf=EkfFaults(unhealthy=(0.0, 4.0)))
    flight = LockstepFlight(dataclasses.replace(Scenario(), faults=faults), load_config("sim"),
                            CycleConfig(attempts=1, first_takeoff_s=1.0), seed=1, max_sim_s=8.0)
    texts = []
    while flight.world.t < 8.0:
        flight.step()
        if flight.last_decision is not None:
            texts.extend(t.text for t in flight.last_decision.texts)
        if flight.world.t < 4.0:
            assert not flight.autopilot.armed
    assert any(t.startswith("takeoff held: EKF not healthy") for t in texts)
    assert flight.autopilot.armed and flight.world.contact is None      # it took off once the EKF was back


@pytest.mark.parametrize("loss_s", [4.0, 20.0])
def test_lockstep_a_gps_lost_on_the_deck_holds_the_takeoff_until_it_is_back(loss_s):
    # Without the GPS the EKF dead-reckons, its flags and variances as good as before, and 8.2 s later its
    # failsafe lands the vehicle (real SITL): taking off then ended on the ground beside the moving deck in
    # all 5 trials of the faults table. GPS_RAW_INT's NO_FIX holds the takeoff instead.
    result = run_trial(Trial("GPS loss", "nominal" if loss_s == 4.0 else "severe", "on the deck", seed=1))
    assert result.safe and result.outcome.startswith("on the deck")
    assert result.acted == "companion" and "held the takeoff" in result.companion


@pytest.mark.parametrize("state", ["tracking", "landing"])
def test_lockstep_a_gps_lost_in_the_air_lands_on_the_deck_before_the_ekf_failsafe(state):
    # 20 s without GPS: the EKF failsafe's LAND 8.2 s in. Landing at the paper's 0.3 m/s it came first and put
    # the UAV on the ground beside the moving deck (0 of 5 in both states); landing at once at 1 m/s, it does not.
    result = run_trial(Trial("GPS loss", "severe", state, seed=1))
    assert result.safe and result.outcome.startswith("on the deck") and result.acted == "companion"


def test_gps_raw_int_without_a_3d_fix_is_a_problem_and_no_receiver_is_not():
    assert GpsStatus(0.0, mavlink.GPS_FIX_TYPE_NO_GPS).problem is None         # a GPS-free setup
    assert GpsStatus(0.0, mavlink.GPS_FIX_TYPE_3D_FIX).problem is None
    assert GpsStatus(0.0, mavlink.GPS_FIX_TYPE_RTK_FIXED).problem is None
    for fix in (mavlink.GPS_FIX_TYPE_NO_FIX, mavlink.GPS_FIX_TYPE_2D_FIX):
        assert GpsStatus(0.0, fix).problem == f"GPS without a 3D fix (fix type {fix})"


def test_lockstep_a_10_m_gps_glitch_during_the_landing_still_lands_on_the_deck():
    # The local position steps 10 m east at the land signal and back 5 s later: the platform estimate moves
    # with the frame (prediction.frame_jump_m), so the controller keeps flying the deck the camera sees.
    result = run_trial(Trial("GPS glitch", "severe", "landing", seed=1))
    assert result.safe and result.outcome.startswith("on the deck")
    assert result.companion == "LANDING > LANDED" and result.max_distance_m < 1.0


def test_lockstep_the_faults_table_tells_the_autopilots_failsafe_from_the_companion():
    # Without the attitude landing, ArduCopter's EKF failsafe takes the vehicle out of GUIDED and lands it without
    # a position, off the deck: the table says who acted and that it was not safe.
    config = load_config(CONFIG)
    config = dataclasses.replace(config, mission=dataclasses.replace(config.mission, ekf_loss_attitude_landing=False))
    result = run_trial(Trial("EKF unhealthy", "severe", "tracking", seed=1), config=config)
    assert result.acted == "EKF failsafe: LAND"
    assert "let go (mode changed)" in result.companion
    assert not result.safe and "on the ground" in result.why_unsafe


def test_over_the_wire_the_faults_table_flies_a_10_s_link_outage_in_the_landing_and_the_companion_tracks_again():
    # The table's wire trial: the service and the mock over TCP; nothing through for 10 s from the land signal.
    # The heartbeat times out after 5 s, GUID_TIMEOUT stopped the vehicle after 3 s; the link back, it tracks on.
    result = run_trial(Trial("link outage", "severe", "landing", seed=1))
    assert result.safe, result.why_unsafe
    assert "link lost, reconnected" in result.companion and result.companion.split(" [")[0].endswith("TRACKING")
    assert result.acted == "GUID_TIMEOUT: stopped"
    assert result.max_distance_m < 6.0 and result.sim_s >= result.injected_t + 10.0


@pytest.mark.parametrize("state", ["tracking", "final descent"])
def test_lockstep_an_ekf_lost_in_the_air_lands_on_the_deck_on_attitude_targets_before_the_ekf_failsafe(state):
    # 5 s with the EKF's horizontal position lost (variance 1.5, its error growing 0.5 m/s): the companion switches
    # to GUIDED_NOGPS, where the failsafe takes no action, and lands by the camera alone.
    result = run_trial(Trial("EKF unhealthy", "severe", state, seed=2))
    assert result.safe and result.outcome.startswith("on the deck") and result.acted == "companion"
    assert "on attitude targets" in result.companion
    assert float(result.outcome.split(", ")[1].split(" m")[0]) < 0.3      # well inside the 1 m deck


# -- over the wire ----------------------------------------------------------------------------------
def test_the_companion_tracks_through_a_lossy_delayed_link_with_garbage_and_dropped_frames():
    # Nominal for a telemetry radio at range: 10 % loss, 50-80 ms latency, a burst of garbage every 2 s;
    # a camera losing one frame in ten.
    faults = Faults(link=LinkFaults(loss_pct=10.0, delay_s=0.05, jitter_s=0.03, garbage_hz=0.5),
                    camera=CameraFaults(drop_pct=10.0))
    rig = Rig(dataclasses.replace(Scenario(), faults=faults))
    try:
        take_off_over_a_lossy_link(rig)
        rig.wait_for(lambda: deck_offset_m(rig) < 0.6, 20.0, "following the deck")
        t0 = rig.world.t
        rig.wait_for(lambda: rig.world.t > t0 + 10.0, 20.0, "10 s of tracking")
        assert rig.service.supervisor.pipeline.state.value == "TRACKING" and rig.world.contact is None
        assert deck_offset_m(rig) < 0.6
        link = rig.runner.server.link_faults
        assert link.lost > 100 and link.garbage_sent > 0 and rig.runner.camera.faults.dropped > 20
        assert rig.service.link.counters.garbage_bytes > 0                 # it saw the garbage, and went on
    finally:
        rig.close()


def test_over_the_wire_an_ekf_lost_while_tracking_lands_on_the_deck_on_attitude_targets_in_guided_nogps():
    # The service, its link and the mock's server: SET_ATTITUDE_TARGET streamed, the mode asked and kept.
    rig = Rig()
    try:
        take_off(rig)
        rig.wait_for(lambda: rig.service.supervisor.pipeline.mission.m.ready_to_land, 10.0, "ready to land")
        rig.world.faults = SensorFaultModel(Faults(ekf=EkfFaults(unhealthy=(0.0, 60.0), drift_mps=0.5)), seed=1,
                                            origin_s=rig.world.t)
        rig.wait_for(lambda: rig.autopilot.mode.name == "GUIDED_NOGPS", 3.0, "GUIDED_NOGPS")
        rig.wait_for(lambda: rig.autopilot._guided.kind == "angle" and rig.autopilot.last_setpoint_t is not None
                     and rig.world.t - rig.autopilot.last_setpoint_t < 0.2, 2.0, "attitude targets streaming")
        rig.wait_for(lambda: not rig.autopilot.armed, 40.0, "touchdown and disarm")
        touchdown = rig.world.touchdowns[-1]
        assert touchdown.on_deck and not touchdown.crashed and rig.world.contact == "deck"
        # Disarmed soon after the contact: the land detector's 1.75 s and the disarm, not the 8 s that a contact
        # judged on the EKF's stale speeds took (LOCAL_POSITION_NED stops 8 s after the position went, as on the
        # real SITL).
        assert rig.world.t - touchdown.t < 4.0
        assert rig.autopilot.mode.name == "GUIDED_NOGPS" and not rig.autopilot.failsafes   # no failsafe acted
        assert rig.service.supervisor.pipeline.state.value == "LANDED"
    finally:
        rig.close()


def test_a_link_outage_in_flight_stops_commanding_then_the_link_returns_and_it_tracks_again():
    # The radio out of range for 8 s at t = 30 s; the flight is tracking by then (it is at about t = 10 s).
    # 8 s: longer than the heartbeat timeout (5 s), which a shorter outage does not reach by design.
    rig = Rig(dataclasses.replace(Scenario(), faults=Faults(link=LinkFaults(outages=(30.0, 8.0)))))
    try:
        take_off(rig)
        assert rig.world.t < 29.0, "not tracking before the outage: the test's schedule needs a later one"
        rig.wait_for(lambda: rig.world.t >= 30.0, 30.0, "the outage")
        rig.wait_for(lambda: rig.service.link is None or not rig.service.link.connected, 8.0, "link declared lost")
        assert 30.0 <= rig.world.t < 38.0 and not rig.service.supervisor.in_control
        rig.wait_for(lambda: rig.service.link is not None and rig.service.link.connected, 15.0, "reconnected")
        assert rig.world.t >= 38.0                                          # not before the link came back
        rig.wait_state("TRACKING", 20.0)
        assert rig.world.contact is None and rig.runner.server.link_faults.lost > 0
        rig.wait_for(lambda: deck_offset_m(rig) < 0.5, 20.0, "following the deck again")
    finally:
        rig.close()


def test_an_ekf_without_a_position_for_8_s_stops_aiding_and_its_local_position_stops_coming():
    # Real SITL, GPS off: the horizontal position flags went 7.2 s after the GPS, "EKF3 IMU0 stopped aiding" and the
    # last LOCAL_POSITION_NED came 7.9 s after the flags.
    world = stationary_world(Faults(ekf=EkfFaults(gps_losses=(1.0, 30.0))))
    aiding_until = None
    while world.t < 1.0 + 7.2 + 9.0:
        world.step(1 / 120, VehicleCommand(), False)
        e = world.sensors.ekf
        if e is not None and not e.position_ok and aiding_until is None and not e.aiding:
            aiding_until = world.t
    assert aiding_until == pytest.approx(1.0 + 7.2 + 8.0, abs=0.05)
