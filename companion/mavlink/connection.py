"""Where the autopilot is: `--connect` strings and the transports pymavlink opens for them.

Forms are MAVProxy's: tcp:HOST:PORT, udpin:, udpout:, udp: (= udpin) and a
serial DEVICE[,BAUD]. `parse_connection` is the one place that knows them;
the CLI, the service settings and the link all use it and its default. No pymavlink here, so the
command line is parsed without loading it.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_CONNECTION = "tcp:127.0.0.1:5760"     # the simulator's (and ArduPilot SITL's) first port
DEFAULT_SERIAL_BAUD = 57600
DEFAULT_COMPONENT = 191                       # MAV_COMP_ID_ONBOARD_COMPUTER: ours, and where operators send


class LinkError(Exception):
    """The MAVLink link failed, or was asked for something it cannot do."""


_FORMS = ("tcp:HOST:PORT, udpin:HOST:PORT, udpout:HOST:PORT, udp:HOST:PORT (= udpin), "
          f"or a serial DEVICE[,BAUD] such as /dev/ttyACM0,921600 (baud {DEFAULT_SERIAL_BAUD} if omitted)")
_NETWORK_KINDS = {"tcp": "tcp", "udpin": "udpin", "udpout": "udpout", "udp": "udpin"}
_SERIAL_DEVICE = re.compile(r"(/\S+|COM\d+)", re.IGNORECASE)


@dataclass(frozen=True)
class ConnectionSpec:
    """Where the autopilot is: kind tcp, udpin, udpout (host, port) or serial (device, baud)."""

    kind: str
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int | None = None

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


def parse_connection(text: str = DEFAULT_CONNECTION) -> ConnectionSpec:
    """A --connect string as a ConnectionSpec; LinkError naming the accepted forms if it is not one."""
    def bad(reason: str) -> LinkError:
        return LinkError(f"bad connection {text!r} ({reason}): expected {_FORMS}")

    stripped = text.strip()
    prefix, colon, rest = stripped.partition(":")
    if colon and prefix.lower() in _NETWORK_KINDS:
        host, _, port = rest.rpartition(":")
        if not host or any(c.isspace() or c == ":" for c in host):
            raise bad("HOST must be a name or an IPv4 address")
        if not port.isdecimal() or not 1 <= int(port) <= 65535:
            raise bad("port must be 1..65535")
        return ConnectionSpec(_NETWORK_KINDS[prefix.lower()], host=host, port=int(port))
    device, comma, baud = stripped.partition(",")
    if not _SERIAL_DEVICE.fullmatch(device):
        raise bad("unknown form")
    if comma and (not baud.isdecimal() or int(baud) == 0):
        raise bad("baud must be a positive integer")
    return ConnectionSpec("serial", device=device, baud=int(baud) if comma else DEFAULT_SERIAL_BAUD)
