"""`make demo` end to end: the mock and `companion run` as two processes over MAVLink, judged by the mock."""
from sitl_mock.lab.demo import run_demo


def test_one_cycle_over_the_wire_lands_on_the_moving_platform():
    lines = []
    ok, summary = run_demo(speedup=2.0, cycles=1, timeout_s=120.0, echo=lines.append)
    assert ok, summary + "\n" + "\n".join(lines[-30:])
    assert summary.startswith("demo OK: 1/1 landed on the platform, 0 re-localizations")
    assert any("LANDING -> LANDED: touchdown" in line for line in lines)


def test_a_demo_stopped_by_sigterm_stops_the_companion_it_started():
    # Killed by SIGTERM's default action, `sitl-mock demo` used to leave its companion running: on the real SITL
    # that orphan kept reconnecting to SERIAL0, the SITL's only slot for the next demo's companion.
    import os
    import signal
    import subprocess
    import sys
    import time

    demo = subprocess.Popen([sys.executable, "-m", "sitl_mock.cli", "demo", "--cycles", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        for line in demo.stdout:
            if "sitl-mock demo: starting" in line:
                break
        children_file = f"/proc/{demo.pid}/task/{demo.pid}/children"
        deadline = time.monotonic() + 30.0
        children: list[int] = []
        while not children and time.monotonic() < deadline:
            children = [int(p) for p in open(children_file).read().split()]
            time.sleep(0.05)
        assert children, "the demo started no companion process"
        demo.send_signal(signal.SIGTERM)
        assert demo.wait(timeout=30.0) == 128 + signal.SIGTERM
        for pid in children:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                continue
            # Still there: a zombie is only waiting for its parent's exit to be reaped by init.
            state = open(f"/proc/{pid}/stat").read().split(")")[-1].split()[0]
            assert state == "Z", f"companion {pid} still running after the demo's exit"
    finally:
        if demo.poll() is None:
            demo.kill()


def test_a_demo_keeps_the_companion_s_flight_logs_where_it_is_told(tmp_path):
    # `sitl-mock demo --log-dir DIR`: without it the logs go to a temporary folder that the demo removes, and a
    # run on the real SITL could not be studied afterwards.
    from sitl_mock.cli import main

    logs = tmp_path / "logs"
    assert main(["demo", "--cycles", "1", "--log-dir", str(logs)]) == 0
    flights = sorted(logs.glob("flight-*.csv"))
    assert flights and flights[0].stat().st_size > 0
