"""The vehicle model against a recorded ArduCopter SITL flight (data/arducopter_guided_velocity_response.csv).

Deterministic replays: the bounds are the measured RMS errors (`python -m sitl_mock.lab.fit_vehicle`:
sines 0.028, circles 0.021 m/s) with 30 % margin, on the parts the fit never saw.
"""
import pytest

from sitl_mock.lab.fit_vehicle import (FIT_PARTS, VALIDATION_PARTS, first_order_config, load_recording, recorded_config,
                                       rms_errors)

VALIDATION_BOUND_MPS = {"sines": 0.036, "circles": 0.027}


@pytest.fixture(scope="module")
def recording():
    return load_recording()


def test_the_recording_names_the_parameters_it_ran_with(recording):
    assert recording.params["PSC_JERK_XY"] == 5 and recording.params["WPNAV_ACCEL"] == 250
    assert recording.params["ANGLE_MAX"] == 3000 and recording.params["ATC_INPUT_TC"] == 0.15
    assert set(VALIDATION_PARTS).isdisjoint(FIT_PARTS)


@pytest.mark.parametrize("part", VALIDATION_PARTS)
def test_the_default_vehicle_follows_arducopter_on_the_held_out_parts(recording, part):
    horizontal, _ = rms_errors(recorded_config(recording), recording, part)
    assert horizontal < VALIDATION_BOUND_MPS[part]


@pytest.mark.parametrize("part", VALIDATION_PARTS)
def test_the_arducopter_model_beats_the_first_order_lag_on_the_held_out_parts(recording, part):
    new, _ = rms_errors(recorded_config(recording), recording, part)
    old, _ = rms_errors(first_order_config(), recording, part)
    assert new < 0.5 * old
