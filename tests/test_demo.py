from sitl_mock.demo import main


def test_demo_flight_goes_as_arducopter_would(capsys):
    assert main(speedup=0) == 0
    out = capsys.readouterr().out
    assert "landed and disarmed" in out
    assert "touched down on the ground" in out      # it flew away from the deck: RTL/LAND hazards are real
