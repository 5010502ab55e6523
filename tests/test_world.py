import dataclasses
import math

import numpy as np
import pytest

from sitl_mock.sim.platform import PlatformConfig
from sitl_mock.sim.sensors import SensorConfig
from sitl_mock.sim.ugv import UgvConfig
from sitl_mock.sim.vehicle import GRAVITY_MPS2, MODELS, ArduCopterConfig, MulticopterConfig, VehicleCommand
from sitl_mock.sim.world import WindConfig, World, WorldConfig

DT = 1 / 120
QUIET = SensorConfig(rangefinder_noise_m=0.0, accel_noise_mps2=0.0, attitude_noise_rad=0.0,
                     ekf_pos_noise_m=0.0, ekf_vel_noise_mps=0.0, ekf_drift_m_per_sqrt_s=0.0)


def fly(world: World, seconds: float, v=(0.0, 0.0, 0.0), motors=True) -> None:
    for _ in range(int(round(seconds / DT))):
        world.step(DT, VehicleCommand(v, 0.0, motors), armed=True)


def airborne_world(height_m: float = 4.0, **kw) -> World:
    w = World(WorldConfig(ugv=UgvConfig(trajectory="stationary"), sensors=QUIET, **kw))
    fly(w, height_m / 1.0, v=(0.0, 0.0, -1.0))
    fly(w, 2.0)
    return w


def test_velocity_setpoint_is_reached_as_arducopter_reaches_it():
    # The recording (data/README.md): a 1 m/s step reaches 63 % in 0.70-0.74 s, 90 % in 1.1-1.3 s.
    w = airborne_world()
    fly(w, 0.6, v=(1.0, 0.0, 0.0))
    assert 0.4 < w.truth.v_world[0] < 0.63
    fly(w, 0.2, v=(1.0, 0.0, 0.0))
    assert 0.63 < w.truth.v_world[0] < 0.8
    fly(w, 5.0, v=(1.0, 0.0, 0.0))
    assert w.truth.v_world[0] == pytest.approx(1.0, abs=0.03)   # the position loop catches up: ArduCopter's 3 %


def test_the_first_order_vehicle_reaches_the_setpoint_with_its_lag():
    w = airborne_world(vehicle=MulticopterConfig(model="first_order"))
    fly(w, 0.35, v=(1.0, 0.0, 0.0))
    assert 0.4 < w.truth.v_world[0] < 0.9          # not there yet after one time constant
    fly(w, 3.0, v=(1.0, 0.0, 0.0))
    assert w.truth.v_world[0] == pytest.approx(1.0, abs=0.01)


@pytest.mark.parametrize("model", MODELS)
def test_horizontal_speed_is_limited_to_the_configured_limit(model):
    w = airborne_world(vehicle=MulticopterConfig(model=model, vmax_xy_mps=2.0))
    fly(w, 6.0, v=(3.0, 3.0, 0.0))
    # The setpoint is limited; ArduCopter's position loop overshoots it by up to 3 % (2.05 at 2 m/s recorded).
    assert math.hypot(*w.truth.v_world[:2]) == pytest.approx(2.0, abs=0.06 if model == "arducopter" else 0.01)


def test_arducopters_own_horizontal_limit_is_wpnav_speed():
    w = airborne_world(vehicle=MulticopterConfig(arducopter=ArduCopterConfig(WPNAV_SPEED=300.0)))
    fly(w, 8.0, v=(5.0, 0.0, 0.0))
    assert w.truth.v_world[0] == pytest.approx(3.0, abs=0.01)


@pytest.mark.parametrize("model", MODELS)
def test_accelerating_forward_pitches_nose_down(model):
    w = airborne_world(vehicle=MulticopterConfig(model=model))
    fly(w, 0.4, v=(2.0, 0.0, 0.0))
    assert w.truth.pitch < math.radians(-5)
    assert abs(w.truth.roll) < 1e-6
    fly(w, 5.0, v=(2.0, 0.0, 0.0))
    # Steady speed: level but for what holds the drag (ArduCopter's recording: 3.7 deg at 2 m/s).
    drag = w.config.vehicle.arducopter.drag_per_s * 2.0 if model == "arducopter" else 0.0
    assert w.truth.pitch == pytest.approx(-math.atan2(drag, GRAVITY_MPS2), abs=math.radians(0.5))


def test_drone_resting_on_deck_rides_with_it():
    w = World(WorldConfig(ugv=UgvConfig(trajectory="circular", drift_std_mps=0.0), sensors=QUIET))
    fly(w, 20.0, motors=False)
    deck = w.deck_pose()
    assert w.contact == "deck"
    assert w.truth.p_world[0] == pytest.approx(deck.north, abs=1e-9)
    assert w.truth.p_world[1] == pytest.approx(deck.east, abs=1e-9)
    assert w.truth.p_world[2] == pytest.approx(-0.5)
    assert np.allclose(w.truth.v_world, w.ugv.v_world(), atol=1e-9)
    assert w.truth.yaw == pytest.approx(deck.yaw)


def test_descending_beside_the_deck_stops_on_the_ground():
    w = airborne_world()
    fly(w, 3.0, v=(1.0, 0.0, 0.0))
    fly(w, 3.0)
    fly(w, 6.0, v=(0.0, 0.0, 1.0))
    assert w.contact == "ground"
    assert w.truth.p_world[2] == 0.0
    assert not w.touchdowns[-1].on_deck
    fly(w, 1.0, v=(1.0, 0.0, 0.0))                   # horizontal demand on the ground does nothing
    assert np.all(w.truth.v_world == 0.0)


def test_touchdown_on_deck_is_recorded_with_offset():
    w = airborne_world()
    fly(w, 6.0, v=(0.0, 0.0, 0.8))
    td = w.touchdowns[-1]
    assert td.surface == "deck" and td.on_deck and not td.crashed
    assert math.hypot(*td.offset_deck_m) < 0.05


def test_rangefinder_reads_deck_above_it_and_ground_beside_it():
    w = airborne_world()
    r = w.sensors.range
    assert r.on_deck and r.distance_m == pytest.approx(4.0, abs=0.02)
    fly(w, 3.0, v=(1.0, 0.0, 0.0))
    fly(w, 3.0)
    r = w.sensors.range
    assert not r.on_deck and r.distance_m == pytest.approx(4.5, abs=0.02)


def test_rangefinder_samples_at_10_hz():
    w = airborne_world()
    stamps = set()
    for _ in range(120):
        w.step(DT, VehicleCommand(motors_on=True), armed=True)
        stamps.add(w.sensors.range.t)
    assert len(stamps) == pytest.approx(10, abs=1)


def test_imu_reads_minus_g_at_rest_with_noise():
    w = World(WorldConfig(ugv=UgvConfig(trajectory="stationary")))
    zs = []
    for _ in range(600):
        w.step(DT, VehicleCommand(), armed=False)
        zs.append(w.sensors.imu.accel_body_mps2[2])
    zs = np.unique(zs)
    assert np.mean(zs) == pytest.approx(-GRAVITY_MPS2, abs=0.1)
    assert np.std(zs) == pytest.approx(0.35, rel=0.25)


def test_ekf_is_noisy_and_relative_to_the_boot_position():
    w = World(WorldConfig(ugv=UgvConfig(trajectory="stationary")))
    fly(w, 1.0, motors=False)
    p = np.array(w.sensors.ekf.p_local)
    assert np.linalg.norm(p) < 0.2                       # the origin is where it booted (on the deck)
    assert np.linalg.norm(p) > 0.0                       # but it is not ground truth


def test_battery_drains_faster_in_flight():
    w = airborne_world()
    before = w.sensors.battery.consumed_mah
    fly(w, 60.0)
    assert w.sensors.battery.consumed_mah - before == pytest.approx(12.0 * 60 / 3.6, rel=0.05)
    assert w.sensors.battery.remaining_pct < 100


def test_wind_pushes_a_hovering_first_order_drone():
    w = airborne_world(wind=WindConfig(north_mps=3.0), vehicle=MulticopterConfig(model="first_order"))
    x0 = w.truth.p_world[0]
    fly(w, 10.0)
    assert w.truth.p_world[0] - x0 > 1.0


def test_arducopter_holds_its_position_in_wind_after_a_transient():
    # Its position loop and velocity integrator take the wind out, as ArduCopter's do.
    w = airborne_world()
    x0 = w.truth.p_world[0]
    w.config = dataclasses.replace(w.config, wind=WindConfig(north_mps=3.0))
    fly(w, 1.0)
    pushed = w.truth.p_world[0] - x0
    assert pushed > 0.05                         # the gust moves it first
    fly(w, 15.0)
    assert abs(w.truth.p_world[0] - x0) < 0.2 * pushed
    assert w.truth.pitch > math.radians(3)      # nose up into the wind (3 m/s at 0.27 /s of drag: 4.7 deg)


def test_same_seed_same_world():
    def run(seed):
        w = World(WorldConfig(seed=seed, ugv=UgvConfig(trajectory="random")))
        fly(w, 5.0, v=(0.0, 0.0, -1.0))
        fly(w, 5.0, v=(0.5, 0.2, 0.0))
        return np.array(w.sensors.ekf.p_local), w.sensors.range.distance_m
    a, b, c = run(7), run(7), run(8)
    assert np.array_equal(a[0], b[0]) and a[1] == b[1]
    assert not np.array_equal(a[0], c[0])


def test_platform_size_is_configurable():
    w = World(WorldConfig(platform=PlatformConfig(size_m=2.0, height_m=0.3),
                          ugv=UgvConfig(trajectory="stationary"), sensors=QUIET))
    assert w.truth.p_world[2] == pytest.approx(-0.3)
    assert w.deck_pose().contains(0.9, 0.9, 2.0)
