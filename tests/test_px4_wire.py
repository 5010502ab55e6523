"""`sitl-mock --autopilot px4` on the wire: PX4's face (heartbeat, unasked streams, parameters) and the
companion service flying it over UDP, as on PX4's onboard link; and the closed loop in lockstep."""
from __future__ import annotations

import asyncio
import dataclasses
import socket
import struct
import threading
import time

import pytest
from pymavlink import mavutil

from companion.app import Service
from companion.config import load_config
from companion.core.cycle_mission import CycleConfig
from sitl_mock.lab.harness import run_flight
from sitl_mock.sim.px4_autopilot import Px4Mode
from sitl_mock.sim.scenario import Scenario
from sitl_mock.sim.ugv import UgvConfig
from sitl_mock.sim.world import WorldConfig
from sitl_mock.wire.runner import Runner

TEST_CAMERA_HZ = 30.0       # as tests/flight_rig.py: the service judges decisions, campaigns measure tracking


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def circle() -> Scenario:
    s = Scenario(world=WorldConfig(ugv=UgvConfig(trajectory="circular", v_mps=0.5, w_radps=0.05)))
    return dataclasses.replace(s, camera=dataclasses.replace(s.camera, rate_hz=TEST_CAMERA_HZ))


@pytest.fixture
def px4_mock():
    port = free_udp_port()
    runner = Runner(circle(), speedup=2.0, endpoints=[f"udpout:127.0.0.1:{port}", "tcpin:127.0.0.1:0"],
                    frame_port=0, autopilot="px4")
    runner.start()
    try:
        yield runner, port
    finally:
        runner.stop()


def test_the_px4_mock_streams_unasked_and_answers_parameters_bit_packed(px4_mock):
    runner, port = px4_mock
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=191)
    try:
        hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4 and hb.custom_mode == 0x03040000   # AUTO.LOITER
        assert hb.base_mode == 0x1d
        seen = set()
        end = time.monotonic() + 3.0
        while time.monotonic() < end and not {"ATTITUDE", "GLOBAL_POSITION_INT", "DISTANCE_SENSOR",
                                               "EXTENDED_SYS_STATE"} <= seen:
            msg = conn.recv_match(blocking=True, timeout=0.5)
            if msg is not None:
                seen.add(msg.get_type())
        assert {"ATTITUDE", "GLOBAL_POSITION_INT", "DISTANCE_SENSOR", "EXTENDED_SYS_STATE"} <= seen
        values = {}
        for name in ("COM_OBL_RC_ACT", "COM_OF_LOSS_T"):
            conn.mav.param_request_read_send(1, 1, name.encode(), -1)
            msg = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=3)
            values[msg.param_id] = msg
        rc = values["COM_OBL_RC_ACT"]
        assert rc.param_type == mavutil.mavlink.MAV_PARAM_TYPE_INT32
        assert struct.unpack("<i", struct.pack("<f", rc.param_value))[0] == 0
        assert values["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    finally:
        conn.close()


def test_the_companion_service_flies_a_cycle_on_the_px4_mock_over_udp(px4_mock, tmp_path):
    runner, port = px4_mock
    service = Service(load_config("sim"), f"udpin:127.0.0.1:{port}", f"sim:127.0.0.1:{runner.frame_address[1]}",
                      mission="cycles", cycles=1, log_dir=tmp_path, handle_signals=False)
    result = {}
    thread = threading.Thread(target=lambda: result.setdefault("exit", asyncio.run(service.run())), daemon=True)
    thread.start()
    modes = set()
    end = time.monotonic() + 90.0
    while thread.is_alive() and time.monotonic() < end:
        modes.add(runner.autopilot.mode)
        time.sleep(0.02)
    if thread.is_alive():
        service.stop("test timeout")
        thread.join(10.0)
    assert result.get("exit") == 0, f"service exit {result.get('exit')} (state {service.supervisor.state.value})"
    assert service.link is None or service.link.profile.name == "px4"
    assert Px4Mode.OFFBOARD in modes and Px4Mode.AUTO_RTL not in modes        # the stream never lapsed
    touchdown = runner.world.touchdowns[-1]
    assert touchdown.on_deck and not touchdown.crashed and runner.world.contact == "deck"
    assert not runner.autopilot.armed and runner.autopilot.mode == Px4Mode.AUTO_LOITER      # handed over


def test_lockstep_cycles_land_on_the_deck_with_the_px4_personality():
    scenario = Scenario(world=WorldConfig(ugv=UgvConfig(trajectory="circular", v_mps=0.5, w_radps=0.05)))
    cycles = CycleConfig(attempts=2, land_after_s=6.0, land_after="takeoff", rest_s=1.0)
    result = run_flight(scenario, load_config("default"), cycles, seed=1, max_sim_s=90.0, autopilot="px4")
    assert [a.outcome for a in result.attempts] == ["touchdown", "touchdown"]
    assert all(a.success and a.surface == "deck" for a in result.attempts)
    assert all(a.touchdown_error_m < 0.25 for a in result.attempts)     # the paper's abort bound (section 3.1)
    assert result.crashes == 0 and result.ground_touchdowns == 0
