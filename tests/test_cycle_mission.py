from companion.core.cycle_mission import CycleConfig, CycleMission
from companion.core.mission import Signal, State


def run(mission: CycleMission, timeline):
    """timeline: (t, state) pairs the pipeline went through; returns the signals seen at each."""
    seen = []
    for t, state in timeline:
        seen.append((t, mission.signals(t)))
        mission.observe(t, state)
    return seen


def test_lifelong_land_signal_10_s_after_takeoff_and_rest_1_s():
    m = CycleMission(CycleConfig(attempts=2, land_after_s=10.0, rest_s=1.0, first_takeoff_s=1.0))
    assert m.signals(0.5) == frozenset()
    assert m.signals(1.0) == {Signal.TAKEOFF}
    m.observe(1.0, State.TAKING_OFF)
    m.observe(5.0, State.TRACKING)
    assert m.signals(10.9) == frozenset()
    assert m.signals(11.0) == {Signal.LAND}
    m.observe(11.0, State.LANDING)
    m.observe(20.0, State.LANDED)
    assert m.attempts[0].outcome == "touchdown"
    assert m.signals(20.5) == frozenset()
    assert m.signals(21.0) == {Signal.TAKEOFF}
    assert not m.done


def test_relocalization_fails_the_attempt_and_the_next_land_comes_10_s_after_tracking_resumes():
    m = CycleMission(CycleConfig(attempts=2))
    for t, s in ((1, State.TAKING_OFF), (5, State.TRACKING), (11, State.LANDING), (15, State.RELOCALIZING),
                 (17, State.TRACKING)):
        m.observe(t, s)
    assert m.attempts[0].outcome == "relocalized"
    assert m.signals(26.9) == frozenset()
    assert m.signals(27.0) == {Signal.LAND}


def test_same_start_counts_from_tracking():
    m = CycleMission(CycleConfig(attempts=1, land_after_s=30.0, land_after="tracking"))
    m.observe(1.0, State.TAKING_OFF)
    m.observe(6.0, State.TRACKING)
    assert m.signals(35.9) == frozenset() and m.signals(36.0) == {Signal.LAND}
    m.observe(36.0, State.LANDING)
    m.observe(50.0, State.LANDED)
    assert m.done
    assert m.signals(60.0) == frozenset()     # no more attempts
