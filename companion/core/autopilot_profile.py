"""Autopilot profiles: how each flight controller is asked for what the companion means, and how it is read.

The core speaks in intents: take control, take off to a height, hold, let go, disarm after the touchdown.
A profile turns them into one autopilot's requests (`companion.core.requests`) and reads its states (is the
companion in control, which mode is a hold). It is pure: the supervisor and the mission call it with what the
telemetry says, the link uses its mode numbers, and the lockstep harness flies the same rules.

ArduPilot (ArduCopter): the companion commands in GUIDED; the takeoff is GUIDED, arm, NAV_TAKEOFF (a landed
ArduCopter ignores velocity setpoints), then velocity setpoints once airborne.

PX4 (as a real PX4 1.17 SITL did, ../shared/PX4_SITL.md):
- custom_mode is main << 16 | sub << 24;
- the companion commands in OFFBOARD, entered only after its setpoint stream has run for
  `stream_before_control_s` (PX4's documentation asks for a running stream; PX4 acks a switch without one and
  stays where it was, so control is read from the heartbeat, never from the ack);
- in OFFBOARD the stream never lapses (PX4 goes to AUTO.RTL after COM_OF_LOSS_T + ~1 s, climbing to 30 m above
  a home the deck has left): the companion hands over to AUTO.LOITER whenever it lets go, and streams a stop
  until the heartbeat shows the handover;
- the takeoff is an OFFBOARD climb from the deck: stream, OFFBOARD, arm, climb. Chosen over NAV_TAKEOFF because
  NAV_TAKEOFF holds its world position (2.5 m took 6.1 s on the real SITL, 4.3 m of a 0.7 m/s deck's travel),
  wants an AMSL altitude from a home that drifts between arms, and ends in AUTO.LOITER, from which OFFBOARD must
  be entered again; the climb is the paper's TAKING_OFF, with the horizontal controller on from the first frame
  that shows the deck;
- PX4 disarms itself COM_DISARM_LAND (2 s) after its land detector says landed: the companion asks only if it
  is still armed a margin after that, so the two never race;
- its land detector needs the horizontal speed under LNDMC_XY_VEL_MAX (1.5 m/s): on a faster deck it never
  says landed, and the touchdown comes from the rangefinder and the deck's velocity alone.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from companion.core.control import ControlConfig
from companion.core.requests import Arm, AutopilotRequest, SetMode, Takeoff

# MAV_AUTOPILOT values of the HEARTBEAT's autopilot field.
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
# MAV_LANDED_STATE
_ON_GROUND = 1

# ArduCopter's custom_mode numbers (pymavlink's mode_mapping_acm has the same; this module stays pymavlink-free).
ARDUCOPTER_MODES: dict[str, int] = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "CIRCLE": 7,
    "POSITION": 8, "LAND": 9, "OF_LOITER": 10, "DRIFT": 11, "SPORT": 13, "FLIP": 14, "AUTOTUNE": 15,
    "POSHOLD": 16, "BRAKE": 17, "THROW": 18, "AVOID_ADSB": 19, "GUIDED_NOGPS": 20, "SMART_RTL": 21,
    "FLOWHOLD": 22, "FOLLOW": 23, "ZIGZAG": 24, "SYSTEMID": 25, "AUTOROTATE": 26, "AUTO_RTL": 27,
    "TURTLE": 28, "RATE_ACRO": 29,
}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's custom_mode: main mode in bits 16-23, sub mode in bits 24-31."""
    return main << 16 | sub << 24


# PX4 modes by name: (main, sub). PX4_CUSTOM_MAIN_MODE / PX4_CUSTOM_SUB_MODE_AUTO.
PX4_MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "AUTO.READY": (4, 1), "AUTO.TAKEOFF": (4, 2),
    "AUTO.LOITER": (4, 3), "AUTO.MISSION": (4, 4), "AUTO.RTL": (4, 5), "AUTO.LAND": (4, 6),
    "AUTO.FOLLOW_TARGET": (4, 8), "AUTO.PRECLAND": (4, 9), "ACRO": (5, 0), "OFFBOARD": (6, 0),
    "STABILIZED": (7, 0),
}

# The service's hold settings (SafetySettings.hold_mode), per autopilot. RTL is never one: its home is where
# the vehicle armed, not where the deck is now.
HOLD_SETTINGS = ("BRAKE", "LOITER", "LAND")


_PX4_MODE_NAMES = {mode: name for name, mode in PX4_MODES.items()}

# COM_OBL_RC_ACT, PX4's action when OFFBOARD setpoints stop. Without RC, 0-2 cannot be flown: the real SITL
# (COM_OBL_RC_ACT 0) went to AUTO.RTL.
PX4_OFFBOARD_LOSS_ACTIONS = {0: "position mode", 1: "altitude mode", 2: "manual", 3: "return", 4: "land",
                             5: "hold", 6: "terminate", 7: "disarm"}


@dataclass(frozen=True)
class AutopilotProfile:
    """One autopilot's way of being flown by the companion. Subclasses set the class constants."""

    name: str = ""
    autopilot_id: int = 0                      # MAV_AUTOPILOT of its heartbeat
    control_mode: str = ""                     # the mode in which the companion's setpoints fly it
    stream_before_control_s: float = 0.0       # the setpoint stream must have run this long before control
    disarm_wait_s: float = 0.0                 # after ON_GROUND, before the companion asks to disarm
    land_detector_max_xy_mps: float = math.inf  # faster than this horizontally, its land detector never agrees
    height_from_relative_alt: bool = False     # height above home from GLOBAL_POSITION_INT.relative_alt
    default_connection: str = "tcp:127.0.0.1:5760"
    preflight_params: tuple[str, ...] = ()     # read at connect, checked by `parameter_problems`
    params_bit_packed: bool = False            # integer parameters' bytes in PARAM_VALUE's float (PX4)
    anchors_position: bool = False             # a setpoint can hold the vehicle where it is as it arrives: position
                                               # offset 0 in the body frame (ArduCopter's BODY_NED: the offset from
                                               # the vehicle's position), with the velocity
    attitude_mode: str | None = None           # a mode flown on attitude targets that needs no position (and so
                                               # no EKF failsafe acts in it); None: none is used

    # -- modes -----------------------------------------------------------------------------------------
    def mode_name(self, custom_mode: int) -> str:
        raise NotImplementedError

    def set_mode_params(self, name: str) -> tuple[float, float, float]:
        """DO_SET_MODE's param1-3 for a mode by name; ValueError naming the known modes."""
        raise NotImplementedError

    def custom_mode(self, name: str) -> int:
        """The HEARTBEAT's custom_mode of a mode by name; ValueError naming the known modes."""
        raise NotImplementedError

    def in_control(self, mode: str) -> bool:
        """The companion's setpoints fly the vehicle in this mode."""
        return mode == self.control_mode

    def hold_mode(self, setting: str) -> str:
        """The mode a hold setting (BRAKE, LOITER, LAND) means on this autopilot."""
        raise NotImplementedError

    # -- intents ---------------------------------------------------------------------------------------
    def take_control(self, mode: str, stream_s: float) -> AutopilotRequest | None:
        """Take control: the request to make now, given how long the setpoint stream has run (None: none yet)."""
        if self.in_control(mode) or stream_s < self.stream_before_control_s:
            return None
        return SetMode(self.control_mode)

    def take_off(self, mode: str, armed: bool, landed_state: int, altitude_m: float) -> AutopilotRequest | None:
        """Take off from the ground to altitude_m above home: the next request (None: nothing to ask)."""
        raise NotImplementedError

    @property
    def climbs_with_setpoints(self) -> bool:
        """A landed vehicle in control takes off on an upward velocity setpoint (no NAV_TAKEOFF)."""
        return False

    def keep_streaming(self, mode: str, armed: bool) -> bool:
        """Setpoints must keep coming even when the companion has nothing to fly (a stop, then)."""
        return False

    def let_go(self, mode: str, armed: bool) -> AutopilotRequest | None:
        """The companion is done with the vehicle (landed and disarmed, or released): hand it over."""
        return None

    def may_disarm(self, on_ground_for_s: float) -> bool:
        """After the touchdown: whether the companion asks to disarm now (not racing the autopilot's own)."""
        return on_ground_for_s >= self.disarm_wait_s

    def parameter_problems(self, values: dict[str, float], control: ControlConfig | None = None) -> list[str]:
        """What the read parameters mean for a companion that can crash, or that flies with `control`: settings
        that end badly."""
        return []


@dataclass(frozen=True)
class ArduPilotProfile(AutopilotProfile):
    name: str = "ardupilot"
    autopilot_id: int = MAV_AUTOPILOT_ARDUPILOTMEGA
    control_mode: str = "GUIDED"
    anchors_position: bool = True
    attitude_mode: str | None = "GUIDED_NOGPS"
    preflight_params: tuple[str, ...] = ("WPNAV_SPEED_UP", "WPNAV_SPEED_DN")

    def mode_name(self, custom_mode: int) -> str:
        for name, number in ARDUCOPTER_MODES.items():
            if number == custom_mode:
                return name
        return f"MODE_{custom_mode}"

    def set_mode_params(self, name: str) -> tuple[float, float, float]:
        number = ARDUCOPTER_MODES.get(name.upper())
        if number is None:
            raise ValueError(f"unknown mode {name!r} for ArduCopter; known: {', '.join(ARDUCOPTER_MODES)}")
        return 1.0, float(number), 0.0

    def custom_mode(self, name: str) -> int:
        return int(self.set_mode_params(name)[1])

    def hold_mode(self, setting: str) -> str:
        return setting

    def parameter_problems(self, values: dict[str, float], control: ControlConfig | None = None) -> list[str]:
        """GUIDED_NOGPS reads an attitude target's thrust as a climb rate scaled by WPNAV_SPEED_UP and _DN: the
        companion's scale (control.attitude_speed_*) must be the same, or an EKF-lost landing descends at
        another rate than its law's (twice as fast with WPNAV_SPEED_DN 300)."""
        problems = []
        for name, key in (("WPNAV_SPEED_UP", "attitude_speed_up_mps"), ("WPNAV_SPEED_DN", "attitude_speed_down_mps")):
            value = values.get(name)
            if value is None or control is None:
                continue
            ours = getattr(control, key)
            if abs(value / 100.0 - ours) > 0.01:
                problems.append(f"{name} {value:g} cm/s: attitude targets would climb or descend at "
                                f"{value / 100.0 / ours:.2g} times the landing law's rates "
                                f"(set control.{key}: {value / 100.0:g})")
        return problems

    def take_off(self, mode, armed, landed_state, altitude_m):
        if mode != self.control_mode:
            return SetMode(self.control_mode)
        if not armed:
            return Arm()
        if landed_state == _ON_GROUND:
            return Takeoff(altitude_m)
        return None


@dataclass(frozen=True)
class Px4Profile(AutopilotProfile):
    name: str = "px4"
    autopilot_id: int = MAV_AUTOPILOT_PX4
    control_mode: str = "OFFBOARD"
    stream_before_control_s: float = 1.0       # PX4's documentation: a stream running before OFFBOARD
    disarm_wait_s: float = 3.0                 # COM_DISARM_LAND (2 s) and a margin
    land_detector_max_xy_mps: float = 1.5      # LNDMC_XY_VEL_MAX
    height_from_relative_alt: bool = True      # PX4's local z is not 0 on the ground (-1.1 m on the SITL)
    default_connection: str = "udpin:0.0.0.0:14540"    # PX4's onboard link sends to 14540
    preflight_params: tuple[str, ...] = ("COM_OBL_RC_ACT", "COM_OF_LOSS_T", "COM_DISARM_LAND")
    params_bit_packed: bool = True
    hold: str = "AUTO.LOITER"

    def mode_name(self, custom_mode: int) -> str:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        return _PX4_MODE_NAMES.get((main, sub)) or _PX4_MODE_NAMES.get((main, 0) if main != 4 else None) \
            or f"PX4_{main}.{sub}"

    def set_mode_params(self, name: str) -> tuple[float, float, float]:
        if name.upper() not in PX4_MODES:
            raise ValueError(f"unknown mode {name!r} for PX4; known: {', '.join(PX4_MODES)}")
        main, sub = PX4_MODES[name.upper()]
        return 1.0, float(main), float(sub)

    def custom_mode(self, name: str) -> int:
        _, main, sub = self.set_mode_params(name)
        return px4_custom_mode(int(main), int(sub))

    def hold_mode(self, setting: str) -> str:
        return "AUTO.LAND" if setting == "LAND" else self.hold

    def take_off(self, mode, armed, landed_state, altitude_m):
        # OFFBOARD first (the supervisor's take_control, once the stream has run), then arm; the climb is a
        # setpoint, not a request.
        return Arm() if self.in_control(mode) and not armed else None

    @property
    def climbs_with_setpoints(self) -> bool:
        return True

    def keep_streaming(self, mode: str, armed: bool) -> bool:
        return armed and self.in_control(mode)

    def let_go(self, mode: str, armed: bool) -> AutopilotRequest | None:
        return SetMode(self.hold) if self.in_control(mode) else None

    def parameter_problems(self, values: dict[str, float], control: ControlConfig | None = None) -> list[str]:
        problems = []
        action = values.get("COM_OBL_RC_ACT")
        if action is not None:
            meaning = PX4_OFFBOARD_LOSS_ACTIONS.get(int(action), f"value {action:g}")
            if int(action) == 3:
                problems.append("COM_OBL_RC_ACT 3: losing the companion ends in RTL, to a home the deck has left "
                                "(set 5, hold)")
            elif int(action) in (0, 1, 2):
                problems.append(f"COM_OBL_RC_ACT {int(action)} ({meaning}): without RC PX4 falls back to RTL "
                                "when the companion's setpoints stop (set 5, hold)")
        timeout = values.get("COM_OF_LOSS_T")
        if timeout is not None and timeout > 2.0:
            problems.append(f"COM_OF_LOSS_T {timeout:g} s: a silent companion flies its last setpoint this long")
        return problems


ARDUPILOT = ArduPilotProfile()
PX4 = Px4Profile()
PROFILES: dict[str, AutopilotProfile] = {ARDUPILOT.name: ARDUPILOT, PX4.name: PX4}
AUTOPILOT_CHOICES = ("auto", *PROFILES)


def profile_for(autopilot_id: int, forced: str = "auto") -> AutopilotProfile:
    """The profile for a HEARTBEAT's autopilot field, or the forced one (`service.link.autopilot`)."""
    if forced != "auto":
        if forced not in PROFILES:
            raise ValueError(f"autopilot: {forced!r} is not one of {', '.join(AUTOPILOT_CHOICES)}")
        return PROFILES[forced]
    return PX4 if autopilot_id == MAV_AUTOPILOT_PX4 else ARDUPILOT
