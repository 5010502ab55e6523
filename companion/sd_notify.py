"""systemd's service notification protocol (sd_notify(3)), without libsystemd.

`systemd/companion.service` is `Type=notify` with a watchdog: systemd counts
the service as started when it says READY=1, and restarts it when WATCHDOG=1
stops coming for WatchdogSec. The protocol is one datagram per message to the
unix socket named in NOTIFY_SOCKET; a name starting with '@' is in Linux's
abstract namespace. Outside systemd NOTIFY_SOCKET is unset and every call is
a no-op, so the program runs the same from a shell.
"""
from __future__ import annotations

import os
import socket


def notify(state: str) -> bool:
    """Send state (e.g. "READY=1", "WATCHDOG=1", "STATUS=tracking") to systemd; True if it was sent.

    Never raises: a lost notification costs at most a restart, which is systemd's
    call, whereas an exception here would take the flight program down itself.
    """
    address = os.environ.get("NOTIFY_SOCKET")
    if not address or not hasattr(socket, "AF_UNIX"):
        return False
    if address.startswith("@"):
        address = "\0" + address[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
            sock.sendto(state.encode(), address)
    except OSError:
        return False
    return True


def watchdog_interval_s() -> float | None:
    """How often systemd expects WATCHDOG=1 (WatchdogSec, from WATCHDOG_USEC), or None without a watchdog.

    systemd(1) recommends pinging at half this interval. WATCHDOG_PID, when set, names
    the process the watchdog is for: a child that inherited the environment is not it.
    """
    usec = os.environ.get("WATCHDOG_USEC", "")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec.isdecimal() or int(usec) == 0 or (pid is not None and pid != str(os.getpid())):
        return None
    return int(usec) / 1e6
