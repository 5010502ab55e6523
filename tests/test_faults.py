"""Injected faults (sitl_mock/sim/faults.py): the seeded models, the YAML keys, and the companion flying through them."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sitl_mock.cli import main as sitl_mock_main
from sitl_mock.lab.scenarios import ScenarioError, load_faults, scenario_from_dict
from sitl_mock.sim.faults import CameraFaultModel, CameraFaults, Faults, LinkFaultModel, LinkFaults
from sitl_mock.sim.scenario import Scenario
from sitl_mock.wire.faulty_link import FaultyLink
from tests.flight_rig import Rig
from tests.test_app import TAKEOFF_TO_TRACKING_S, deck_offset_m, take_off


def take_off_over_a_lossy_link(rig: Rig) -> None:
    """As a ground station on a lossy radio does: the takeoff signal again while the vehicle is still on the
    deck (each signal is 3 sends; at 10 % loss each way all 3 are lost about once in 140 signals)."""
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


def test_a_link_outage_in_flight_stops_commanding_then_the_link_returns_and_it_tracks_again():
    # The radio out of range for 5 s at t = 30 s; the flight is tracking by then (it is at about t = 10 s).
    rig = Rig(dataclasses.replace(Scenario(), faults=Faults(link=LinkFaults(outages=(30.0, 5.0)))))
    try:
        take_off(rig)
        assert rig.world.t < 29.0, "not tracking before the outage: the test's schedule needs a later one"
        rig.wait_for(lambda: rig.world.t >= 30.0, 30.0, "the outage")
        rig.wait_for(lambda: rig.service.link is None or not rig.service.link.connected, 5.0, "link declared lost")
        assert 30.0 <= rig.world.t < 35.0 and not rig.service.supervisor.in_control
        rig.wait_for(lambda: rig.service.link is not None and rig.service.link.connected, 15.0, "reconnected")
        assert rig.world.t >= 35.0                                          # not before the link came back
        rig.wait_state("TRACKING", 20.0)
        assert rig.world.contact is None and rig.runner.server.link_faults.lost > 0
        rig.wait_for(lambda: deck_offset_m(rig) < 0.5, 20.0, "following the deck again")
    finally:
        rig.close()
