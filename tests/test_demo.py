"""`make demo` end to end: the mock and `companion run` as two processes over MAVLink, judged by the mock."""
from sitl_mock.lab.demo import run_demo


def test_one_cycle_over_the_wire_lands_on_the_moving_platform():
    lines = []
    ok, summary = run_demo(speedup=2.0, cycles=1, timeout_s=120.0, echo=lines.append)
    assert ok, summary + "\n" + "\n".join(lines[-30:])
    assert summary.startswith("demo OK: 1/1 landed on the platform, 0 re-localizations")
    assert any("LANDING -> LANDED: touchdown" in line for line in lines)
