"""What the kernel says about a process: its resident memory, for the service's health line and the soaks."""
from __future__ import annotations


def resident_mb(pid: int | str = "self") -> float:
    """The process's resident set (VmRSS of /proc/PID/status), MB; nan where it cannot be read (no /proc, the
    process gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")
