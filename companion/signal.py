"""Operator signals from the command line: `companion signal takeoff|land|abort`.

The running companion takes these as COMMAND_LONGs addressed to its component
(link.OPERATOR_COMMANDS), as a ground station would send them: NAV_TAKEOFF,
NAV_LAND, DO_GO_AROUND. This sends one through the autopilot (or a MAVLink
router), which passes it on, and waits for the companion's COMMAND_ACK.
"""
from __future__ import annotations

from companion.mavlink.link import DEFAULT_COMPONENT, OPERATOR_COMMANDS, CommandResult, MavlinkLink
from companion.mavlink.signing import Signing

SIGNALS = {name: command for command, name in OPERATOR_COMMANDS.items()}

# A ground station's ids, distinct from the companion's own (vehicle id, 191):
# the companion answers whoever asked, so its ack comes back addressed to us.
SOURCE_SYSTEM = 255
SOURCE_COMPONENT = 190          # MAV_COMP_ID_MISSIONPLANNER
ATTEMPTS = 3


async def send_signal(connect: str, name: str, target_system: int | None = None,
                      target_component: int = DEFAULT_COMPONENT, timeout_s: float = 5.0,
                      source: tuple[int, int] = (SOURCE_SYSTEM, SOURCE_COMPONENT),
                      signing: Signing | None = None) -> CommandResult:
    """Send signal `name` to (target_system, target_component) and return the companion's answer.

    target_system None is the autopilot's system id, which the companion adopts. timeout_s bounds
    the wait for the autopilot's heartbeat, and then again the wait for the answer (ATTEMPTS sends).
    LinkError (CommandTimeout if nobody answers) when the signal cannot be delivered. With signing, the
    command goes out after the autopilot's first signed heartbeat, so it carries the autopilot's timestamp.
    """
    link = MavlinkLink(connect, source_system=source[0], source_component=source[1],
                       ack_timeout_s=timeout_s / ATTEMPTS, command_attempts=ATTEMPTS, signing=signing)
    try:
        await link.connect(timeout_s)
        # MavlinkLink sends commands, and takes their acks, only from its target; it has no public way to
        # command another component. Retargeting it at the companion reuses its resend-and-match logic,
        # including _command, until link.py offers a command(target, ...) of its own.
        link.target = (target_system if target_system is not None else link.target[0], target_component)
        return await link._command(SIGNALS[name])
    finally:
        link.close()
