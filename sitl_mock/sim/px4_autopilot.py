"""A model of PX4's rules (multicopter), driven by the same typed requests as the ArduCopter model.

What a real PX4 SITL (1.17 dev, SIH) did when driven as a companion drives it (../shared/PX4_SITL.md):
- boots in AUTO.LOITER; custom_mode is main << 16 | sub << 24;
- arming is TEMPORARILY_REJECTED for the first ~4 s (preflight checks), then accepted in AUTO.LOITER, and in
  OFFBOARD with a setpoint stream; armed and idle on the ground it disarms after COM_DISARM_PRFLT (10 s),
  landed after COM_DISARM_LAND (2 s);
- NAV_TAKEOFF (param7 AMSL, the server turns it into metres above home): AUTO.TAKEOFF, landed state TAKEOFF,
  then AUTO.LOITER at the altitude (2.5 m after 6.1 s);
- OFFBOARD is acked whatever happens, but entered only with a setpoint stream (a setpoint within
  COM_OF_LOSS_T); on the ground in OFFBOARD, armed, an upward velocity setpoint takes off;
- setpoints stopping in OFFBOARD: AUTO.RTL 2.05 s after the last one (COM_OF_LOSS_T 1 s and ~1 s more, as
  measured), climbing to RTL_RETURN_ALT (30 m) above home;
- the land detector says ON_GROUND only with the horizontal speed under LNDMC_XY_VEL_MAX (1.5 m/s); there is no
  LANDING state in OFFBOARD; AUTO.LAND reports LANDING and returns to AUTO.LOITER once disarmed.

It shares ArduCopter's model for what is the same: the world, the setpoint frames, the position hold, the
return and the landing descent. Not modelled: missions, RC, the EVENT messages' contents.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from pymavlink import mavutil

from sitl_mock.sim.autopilot import (Autopilot, AutopilotConfig, Land, LandedState, MavResult, PositionTarget, Request,
                                     _Guided)
from sitl_mock.sim.frames import wrap_pi
from sitl_mock.sim.vehicle import FirstOrderConfig, Multicopter, VehicleCommand
from sitl_mock.sim.world import World

MAV_AUTOPILOT_PX4 = 12
# PX4's OFFBOARD velocity control as the real SIH flew it (data/px4_offboard_velocity_response.csv): a first-order
# lag that settles short of the setpoint (a 1 m/s step: 63 % in 0.94 s, 0.87 m/s after 6 s). Fitted with
# `python -m sitl_mock.lab.velocity_response --fit-px4`; PX4's own horizontal limit is MPC_XY_VEL_MAX, 12 m/s.
PX4_VELOCITY_RESPONSE = FirstOrderConfig(tau_s=1.0, gain=0.88)
PX4_VMAX_XY_MPS = 12.0


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's custom_mode: main mode in bits 16-23, sub mode in bits 24-31."""
    return main << 16 | sub << 24


# The modes this model implements, by pymavlink's PX4 main and sub mode numbers.
_AUTO = mavutil.PX4_CUSTOM_MAIN_MODE_AUTO
Px4Mode = IntEnum("Px4Mode", {
    "POSCTL": px4_custom_mode(mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL),
    "AUTO_TAKEOFF": px4_custom_mode(_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF),
    "AUTO_LOITER": px4_custom_mode(_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER),
    "AUTO_RTL": px4_custom_mode(_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_RTL),
    "AUTO_LAND": px4_custom_mode(_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LAND),
    "OFFBOARD": px4_custom_mode(mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD),
})

LIFTOFF_VZ_MPS = -0.1        # an upward velocity setpoint beyond this lifts a landed vehicle in OFFBOARD


@dataclass(frozen=True)
class Px4Config(AutopilotConfig):
    """PX4 parameters the model honours, at PX4's defaults as the real SITL reported them."""

    of_loss_t_s: float = 1.0              # COM_OF_LOSS_T
    of_failsafe_extra_s: float = 1.05     # measured: AUTO.RTL 2.05 s after the last setpoint
    obl_rc_act: int = 0                   # COM_OBL_RC_ACT (without RC, 0 ended in AUTO.RTL on the SITL)
    disarm_preflight_s: float = 10.0      # COM_DISARM_PRFLT: armed and never airborne
    disarm_land_s: float = 2.0            # COM_DISARM_LAND (the SITL disarmed 2.6 s after ON_GROUND)
    arm_ready_s: float = 4.0              # arming TEMPORARILY_REJECTED before this (preflight checks)
    takeoff_alt_m: float = 2.5            # MIS_TAKEOFF_ALT
    # Fitted to the SITL's NAV_TAKEOFF (2.5 m after 6.1 s): 1 s on the ground, then 0.5 m/s.
    takeoff_climb_mps: float = 0.5
    spool_up_s: float = 1.0
    land_speed_mps: float = 0.7           # MPC_LAND_SPEED
    land_speed_high_mps: float = 0.7
    rtl_alt_m: float = 30.0               # RTL_RETURN_ALT
    land_xy_vel_max_mps: float = 1.5      # LNDMC_XY_VEL_MAX
    # Contact to ON_GROUND: from 4 m at 0.7 m/s the SITL said ON_GROUND after ~9 s, ~3 s after the contact.
    land_detect_s: float = 3.0
    fs_ekf_thresh: float = 0.0            # ArduCopter's EKF failsafe; PX4's estimator failsafes are not modelled

    def params(self) -> dict[str, float]:
        """What PARAM_REQUEST_READ answers (the server packs integers as PX4 does)."""
        return {"COM_OF_LOSS_T": self.of_loss_t_s, "COM_OBL_RC_ACT": self.obl_rc_act,
                "COM_DISARM_PRFLT": self.disarm_preflight_s, "COM_DISARM_LAND": self.disarm_land_s,
                "MIS_TAKEOFF_ALT": self.takeoff_alt_m, "MPC_LAND_SPEED": self.land_speed_mps,
                "RTL_RETURN_ALT": self.rtl_alt_m, "LNDMC_XY_VEL_MAX": self.land_xy_vel_max_mps}


INT_PARAMS = frozenset({"COM_OBL_RC_ACT"})


class Px4Autopilot(Autopilot):
    """PX4's rules over a `World`."""

    autopilot_id = MAV_AUTOPILOT_PX4

    def __init__(self, world: World, config: Px4Config | None = None,
                 response: FirstOrderConfig = PX4_VELOCITY_RESPONSE):
        super().__init__(world, config or Px4Config())
        # The world's vehicle is ArduCopter's control; PX4 flies its own response, within the scenario's limit.
        vehicle = dataclasses.replace(world.config.vehicle, model="first_order", first_order=response,
                                      vmax_xy_mps=world.config.vehicle.vmax_xy_mps or PX4_VMAX_XY_MPS)
        world.vehicle = Multicopter(vehicle, world.vehicle.state)
        self.mode = Px4Mode.AUTO_LOITER
        self.home_local = self.p_est()           # PX4 sets home at boot, and again where it arms
        self._hold_p = self.p_est()
        self._setpoint_t: float | None = None    # the last setpoint, whatever the mode
        self._latest: _Guided | None = None      # ... and what it asked for
        self._armed_t = 0.0
        self._airborne_since_arm = False
        self._in_failsafe = False

    # -- state the server reports ---------------------------------------------------------------------
    @property
    def landed_state(self) -> LandedState:
        if self.armed and self.mode == Px4Mode.AUTO_TAKEOFF:
            return LandedState.TAKEOFF
        if self.land_complete:
            return LandedState.ON_GROUND
        if self.mode == Px4Mode.AUTO_LAND or (self.mode == Px4Mode.AUTO_RTL and self._rtl_phase == "land"):
            return LandedState.LANDING
        return LandedState.IN_AIR

    @property
    def ready(self) -> bool:
        """Preflight checks pass (system_status 3, not 0)."""
        return self.t >= self.config.arm_ready_s

    @property
    def in_failsafe(self) -> bool:
        return self._in_failsafe

    def relative_alt_m(self) -> float:
        """GLOBAL_POSITION_INT.relative_alt: above home (PX4's local z is not 0 on the ground)."""
        return float(self.home_local[2] - self.p_est()[2])

    def _stream_alive(self) -> bool:
        return self._setpoint_t is not None and self.t - self._setpoint_t <= self.config.of_loss_t_s

    # -- commands ---------------------------------------------------------------------------------------
    def command(self, request: Request) -> MavResult:
        if isinstance(request, Land):
            return self._set_mode(Px4Mode.AUTO_LAND)
        return super().command(request)

    def _arm(self, force: bool) -> MavResult:
        if self.armed:
            return MavResult.ACCEPTED
        if not self.ready and not force:
            return MavResult.TEMPORARILY_REJECTED      # the reason is an EVENT, not a STATUSTEXT
        if self.mode == Px4Mode.OFFBOARD and not self._stream_alive():
            return MavResult.DENIED
        self.armed = True
        self.home_local = self.p_est()
        self._armed_t = self._landed_since = self.t
        self._airborne_since_arm = False
        self._hold_p = self.p_est()
        return MavResult.ACCEPTED

    def _disarm(self, force: bool) -> MavResult:
        if not self.armed:
            return MavResult.ACCEPTED
        if not self.land_complete and not force:
            return MavResult.DENIED
        self._do_disarm("Disarmed")
        return MavResult.ACCEPTED

    def _do_disarm(self, why: str) -> None:
        super()._do_disarm(why)
        self._in_failsafe = False
        if self.mode in (Px4Mode.AUTO_LAND, Px4Mode.AUTO_RTL, Px4Mode.AUTO_TAKEOFF):
            self.mode = Px4Mode.AUTO_LOITER           # after NAV_LAND: disarm, back to AUTO.LOITER

    def _set_mode(self, custom_mode: int) -> MavResult:
        try:
            mode = Px4Mode(custom_mode)
        except ValueError:
            return MavResult.FAILED
        if mode == Px4Mode.OFFBOARD and not self._stream_alive():
            return MavResult.ACCEPTED                 # acked, and stays where it was: check the heartbeat
        if mode == Px4Mode.AUTO_RTL:
            self._rtl_phase = "climb"
        if mode in (Px4Mode.AUTO_LOITER, Px4Mode.AUTO_LAND, Px4Mode.POSCTL):
            self._hold_p = self.p_est()
        if mode == Px4Mode.OFFBOARD:
            self._guided = self._latest
        self._in_failsafe = False
        self.mode = mode
        return MavResult.ACCEPTED

    def _takeoff(self, altitude_m: float) -> MavResult:
        """NAV_TAKEOFF, altitude_m above home (NaN: MIS_TAKEOFF_ALT)."""
        if not self.armed or not self.land_complete:
            return MavResult.DENIED
        altitude_m = self.config.takeoff_alt_m if math.isnan(altitude_m) else altitude_m
        if altitude_m <= 0:
            return MavResult.DENIED
        target = self.p_est()
        target[2] = self.home_local[2] - altitude_m
        self.mode = Px4Mode.AUTO_TAKEOFF
        self._guided = _Guided(kind="takeoff", p_target=target, stamp=self.t, takeoff_start=self.t)
        return MavResult.ACCEPTED

    def set_position_target(self, target: PositionTarget) -> None:
        """PX4 takes setpoints in any mode (they keep OFFBOARD's signal alive); only OFFBOARD flies them."""
        self._setpoint_t = self.t
        self._latest = self._parse_target(target)
        if self.mode == Px4Mode.OFFBOARD:
            self._guided = self._latest
        else:
            self.ignored_setpoints += 1

    # -- control loop ---------------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        self._failsafes()
        super().step(dt)

    def _failsafes(self) -> None:
        c = self.config
        if self.mode == Px4Mode.OFFBOARD and self.armed and not self.land_complete and (
                self._setpoint_t is None or self.t - self._setpoint_t > c.of_loss_t_s + c.of_failsafe_extra_s):
            self._say(4, "Failsafe: no offboard signal, activating Return")
            self._rtl_phase = "climb"
            self.mode = Px4Mode.AUTO_RTL
            self._in_failsafe = True

    def _land_detector(self, cmd: VehicleCommand) -> None:   # PX4 checks speed, not the lean
        w, c = self.world, self.config
        if not self.armed:
            self.land_complete = True
            return
        v = self.world.sensors.ekf.v_local
        slow = math.hypot(v[0], v[1]) < c.land_xy_vel_max_mps
        if w.contact is None or not slow:
            self._contact_since = None
            if w.contact is None and self.land_complete and self.mode != Px4Mode.AUTO_TAKEOFF:
                self.land_complete = False
                self._airborne_since_arm = True
            return
        if self._contact_since is None:
            self._contact_since = w.t
        if not self.land_complete and w.t - self._contact_since >= c.land_detect_s:
            self.land_complete = True
            self._landed_since = w.t
        if self.land_complete and self.mode != Px4Mode.AUTO_TAKEOFF:
            idle = c.disarm_land_s if self._airborne_since_arm else c.disarm_preflight_s
            if w.t - self._landed_since >= idle:
                self._do_disarm("Disarmed by landing" if self._airborne_since_arm else "Disarmed: idle")

    def _control(self, dt: float) -> VehicleCommand:
        if not self.armed:
            return VehicleCommand()
        yaw_rate = 0.0
        if self.mode == Px4Mode.OFFBOARD:
            v, yaw_rate = self._offboard_control(dt)
            if self.land_complete and v[2] < LIFTOFF_VZ_MPS:
                self.land_complete = False             # an upward setpoint takes off
                self._airborne_since_arm = True
        elif self.mode == Px4Mode.AUTO_TAKEOFF:
            v = self._takeoff_control()
        elif self.mode == Px4Mode.AUTO_LAND:
            v = self._land_control()
        elif self.mode == Px4Mode.AUTO_RTL:
            v = self._rtl_control()
        else:
            v = self._hold(self._hold_p)
        if self.land_complete and self.mode != Px4Mode.AUTO_TAKEOFF:
            return VehicleCommand(motors_on=True, ground_idle=True)     # landed: idle, only a takeoff lifts it
        return VehicleCommand(tuple(v), yaw_rate, motors_on=True)

    def _offboard_control(self, dt: float) -> tuple[np.ndarray, float]:
        if not self._stream_alive():
            return self._hold(self.p_est() if self._hold_p is None else self._hold_p), 0.0
        g = self._guided
        if g.kind == "vel":
            v = g.v_target.copy()
        elif g.kind == "posvel":
            g.p_target = g.p_target + g.v_target * dt
            v = self._hold(g.p_target, g.v_target)
        else:
            v = self._hold(g.p_target)
        self._hold_p = self.p_est()                   # where a lapse of the stream starts holding
        yaw_rate = g.yaw_rate
        if g.yaw_target is not None:
            yaw_rate = self.config.yaw_gain_per_s * wrap_pi(g.yaw_target - self.yaw_est())
        return v, yaw_rate

    def _takeoff_control(self) -> np.ndarray:
        c, g = self.config, self._guided
        if self.t - g.takeoff_start < c.spool_up_s:
            return np.zeros(3)
        self.land_complete = False
        self._airborne_since_arm = True
        dz = g.p_target[2] - self.p_est()[2]
        if abs(dz) < 0.05:
            self._hold_p = g.p_target.copy()
            self.mode = Px4Mode.AUTO_LOITER           # at the altitude: AUTO.LOITER
            return self._hold(self._hold_p)
        v = self._hold(g.p_target)
        v[2] = -min(c.takeoff_climb_mps, max(0.0, -dz * c.pos_gain_per_s)) if dz < 0 else 0.0
        return v
