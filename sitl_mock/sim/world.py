"""The simulated world: multicopter, UGV with its deck, wind and sensors.

Pure and deterministic under a seed: `step(dt, cmd, armed)` advances
everything by dt. Faults to inject in the sensors and the air (scenario key
`faults:`, sitl_mock/sim/faults.py) are the `faults` model, which a campaign may
replace while it runs. The world holds the ground truth; what the autopilot and
the companion see comes from `sensors`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sitl_mock.sim.faults import Faults, SensorFaultModel
from sitl_mock.sim.frames import wrap_pi
from sitl_mock.sim.platform import PlatformConfig, PlatformPose
from sitl_mock.sim.sensors import SensorConfig, Sensors
from sitl_mock.sim.ugv import Ugv, UgvConfig
from sitl_mock.sim.vehicle import Multicopter, MulticopterConfig, VehicleCommand, VehicleState

LIFTOFF_CLIMB_MPS = 0.1  # an upward demand larger than this leaves the surface


@dataclass(frozen=True)
class WindConfig:
    """Mean wind plus gusts (an Ornstein-Uhlenbeck process); off by default."""

    north_mps: float = 0.0
    east_mps: float = 0.0
    gust_std_mps: float = 0.0
    gust_tau_s: float = 2.0


@dataclass(frozen=True)
class WorldConfig:
    vehicle: MulticopterConfig = field(default_factory=MulticopterConfig)
    ugv: UgvConfig = field(default_factory=UgvConfig)
    platform: PlatformConfig = field(default_factory=PlatformConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    wind: WindConfig = field(default_factory=WindConfig)
    start_on_deck: bool = True
    crash_speed_mps: float = 3.0   # touching down faster than this is a crash
    seed: int = 0


@dataclass(frozen=True)
class Touchdown:
    """One contact with a surface, from ground truth."""

    t: float
    surface: str                          # "deck" or "ground"
    p_world: tuple[float, float, float]
    offset_deck_m: tuple[float, float]    # drone centre relative to the deck centre, deck frame (fwd, right)
    on_deck: bool                         # centre inside the deck's footprint
    v_down_mps: float                     # vertical speed relative to the surface at contact
    crashed: bool
    yaw_from_deck_rad: float = 0.0        # the drone's heading relative to the deck's (-pi..pi)


class World:
    def __init__(self, config: WorldConfig | None = None, faults: Faults | None = None):
        self.config = config = config or WorldConfig()
        self.rng = np.random.default_rng(config.seed)
        self.t = 0.0
        self.ugv = Ugv(config.ugv, np.random.default_rng(self.rng.integers(2**63)))
        deck = self.deck_pose()
        state = VehicleState(yaw=deck.yaw)
        if config.start_on_deck:
            state.p_world = deck.p_world_top.copy()
        self.vehicle = Multicopter(config.vehicle, state)
        self.contact: str | None = "deck" if config.start_on_deck else "ground"
        self._deck_offset = (0.0, 0.0, 0.0)    # fwd, right, yaw relative to the deck while riding it
        self.touchdowns: list[Touchdown] = []
        self._gust = np.zeros(2)
        self.sensors = Sensors(config.sensors, state.p_world.copy(),
                               np.random.default_rng(self.rng.integers(2**63)))
        self.faults = SensorFaultModel(faults or Faults(), config.seed)
        self.sensors.sample(0.0, 0.0, state, deck, config.platform, flying=False, armed=False)

    # -- queries -----------------------------------------------------------
    def deck_pose(self) -> PlatformPose:
        return self.ugv.pose(self.config.platform.height_m)

    @property
    def truth(self) -> VehicleState:
        return self.vehicle.state

    @property
    def faults(self) -> SensorFaultModel:
        return self.sensors.faults

    @faults.setter
    def faults(self, model: SensorFaultModel) -> None:
        self.sensors.faults = model

    def wind_world(self) -> np.ndarray:
        w = self.config.wind
        gust = self._gust + self.faults.gust_ne_mps(self.t)
        return np.array([w.north_mps + gust[0], w.east_mps + gust[1], 0.0])

    def offset_from_deck(self) -> tuple[float, float]:
        """Drone centre relative to the deck centre, in the deck's frame (fwd, right)."""
        d, p = self.deck_pose(), self.vehicle.state.p_world
        dn, de = p[0] - d.north, p[1] - d.east
        c, s = math.cos(d.yaw), math.sin(d.yaw)
        return c * dn + s * de, -s * dn + c * de

    def surface_z_below(self) -> float:
        """World z of the surface under the drone centre: the deck top or the ground."""
        d, p = self.deck_pose(), self.vehicle.state.p_world
        return -d.height_m if d.contains(p[0], p[1], self.config.platform.size_m) else 0.0

    # -- dynamics ----------------------------------------------------------
    def step(self, dt: float, cmd: VehicleCommand, armed: bool) -> None:
        self._step_wind(dt)
        self.ugv.step(self.t, dt)
        self.t += dt
        s = self.vehicle.state
        if self.contact and cmd.motors_on and cmd.v_world_sp[2] < -LIFTOFF_CLIMB_MPS:
            self.contact = None                       # lift-off
            self.vehicle.reset()                      # the controller starts from the deck's motion
        if self.contact:
            self.vehicle.step_carried(dt, cmd, self.wind_world())
        if self.contact == "deck":
            self._ride_deck()
        elif self.contact == "ground":
            s.v_world[:] = 0.0
            s.a_world[:] = 0.0
        else:
            self.vehicle.step(dt, cmd, self.wind_world())
            self._resolve_contact()
        flying = self.contact is None
        self.sensors.sample(self.t, dt, s, self.deck_pose(), self.config.platform, flying, armed)

    def _step_wind(self, dt: float) -> None:
        w = self.config.wind
        if w.gust_std_mps > 0:
            a = dt / w.gust_tau_s
            self._gust += -a * self._gust + w.gust_std_mps * math.sqrt(2 * a) * self.rng.standard_normal(2)

    def _ride_deck(self) -> None:
        # Friction holds the drone where it touched down on the deck: it moves
        # and turns with the deck and reports the deck's velocity.
        d, s = self.deck_pose(), self.vehicle.state
        fwd, right, dyaw = self._deck_offset
        c, sn = math.cos(d.yaw), math.sin(d.yaw)
        s.p_world = np.array([d.north + c * fwd - sn * right, d.east + sn * fwd + c * right, -d.height_m])
        v_deck = self.ugv.v_world()
        w = self.ugv.state.w_radps
        s.v_world = v_deck + np.array([-w * (sn * fwd + c * right), w * (c * fwd - sn * right), 0.0])
        s.a_world = np.array([-w * s.v_world[1], w * s.v_world[0], 0.0]) if w else np.zeros(3)
        s.roll = s.pitch = s.roll_rate = s.pitch_rate = 0.0
        s.yaw, s.yaw_rate = wrap_pi(d.yaw + dyaw), w

    def _resolve_contact(self) -> None:
        s = self.vehicle.state
        surface_z = self.surface_z_below()
        if s.p_world[2] < surface_z:
            return
        if s.p_world[2] == surface_z and s.v_world[2] <= 0.0:
            return          # on the surface and not sinking into it: lifting off (the climb starts from rest)
        d = self.deck_pose()
        on_deck = surface_z < 0.0
        v_surface = self.ugv.v_world() if on_deck else np.zeros(3)
        v_down = float(s.v_world[2])
        fwd, right = self.offset_from_deck()
        s.p_world[2] = surface_z
        self.touchdowns.append(Touchdown(
            t=self.t, surface="deck" if on_deck else "ground", p_world=tuple(s.p_world),
            offset_deck_m=(fwd, right), on_deck=on_deck, v_down_mps=v_down,
            crashed=v_down > self.config.crash_speed_mps, yaw_from_deck_rad=wrap_pi(s.yaw - d.yaw),
        ))
        if on_deck:
            self.contact = "deck"
            self._deck_offset = (fwd, right, wrap_pi(s.yaw - d.yaw))
            self._ride_deck()
        else:
            self.contact = "ground"
            s.v_world[:] = v_surface
            s.roll = s.pitch = 0.0
