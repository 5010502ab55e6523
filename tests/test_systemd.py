"""systemd/companion.service, its environment file, and companion/sd_notify.py.

The unit is read with a small parser of our own: systemd allows a key more than
once (a list setting accumulates), which configparser does not model. ExecStart
is expanded with the example environment as systemd would and parsed with the
real `companion` parser, so a renamed option or a missing variable fails here,
not on the drone.
"""
from __future__ import annotations

import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from companion import sd_notify
from companion.camera import parse_camera_source
from companion.cli import build_parser
from companion.mavlink.connection import parse_connection

REPO = Path(__file__).resolve().parent.parent
UNIT = REPO / "systemd" / "companion.service"
ENV_EXAMPLE = REPO / "systemd" / "companion.env.example"
INSTALL_ROOT = Path("/opt/companion")          # where systemd/README.md puts the repository


def read_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """section -> key -> every value given, in order (a backslash at the end of a line continues it)."""
    sections: dict[str, dict[str, list[str]]] = {}
    section = None
    text = re.sub(r"\\\n", " ", path.read_text())
    for line in text.splitlines():
        line = line.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section = sections.setdefault(line.strip("[]"), {})
            continue
        key, _, value = line.partition("=")
        section.setdefault(key.strip(), []).append(value.strip())
    return sections


def read_env(path: Path) -> dict[str, str]:
    env = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            key, _, value = line.partition("=")
            value = value.strip()
            if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
                value = value[1:-1]
            env[key.strip()] = value
    return env


def expand_command(command: str, env: dict[str, str]) -> list[str]:
    """systemd's expansion (systemd.service(5), "Command lines"): ${VAR} is one argument,
    $VAR as a word of its own is split at whitespace into zero or more."""
    argv = []
    for word in shlex.split(command):
        whole = re.fullmatch(r"\$(\w+)", word)
        if whole:
            argv += env.get(whole[1], "").split()
        else:
            argv.append(re.sub(r"\$\{(\w+)\}", lambda m: env.get(m[1], ""), word))
    return argv


def seconds(text: str) -> float:
    """A systemd time span such as 5s, 90, 1min 30s or 500ms, in seconds."""
    units = {"": 1, "s": 1, "sec": 1, "ms": 1e-3, "m": 60, "min": 60, "h": 3600}
    parts = re.findall(r"(\d+(?:\.\d+)?)\s*([a-z]*)", text)
    assert parts, f"not a time span: {text!r}"
    return sum(float(n) * units[u] for n, u in parts)


@pytest.fixture(scope="module")
def service() -> dict[str, list[str]]:
    return read_unit(UNIT)["Service"]


def one(service: dict[str, list[str]], key: str) -> str:
    assert key in service, f"{key}= is not set"
    return service[key][-1]         # the last assignment wins for single-valued settings


def words(service: dict[str, list[str]], key: str) -> list[str]:
    return [w for value in service.get(key, []) for w in value.split()]


# -- the unit ------------------------------------------------------------------------------------
def test_service_is_type_notify_with_a_watchdog(service):
    assert one(service, "Type") == "notify"
    assert one(service, "NotifyAccess") == "main"
    assert 1 <= seconds(one(service, "WatchdogSec")) <= 30
    # Connecting waits for the autopilot to boot; the watchdog only starts after READY=1.
    assert seconds(one(service, "TimeoutStartSec")) >= 30


def test_service_restarts_on_failure_but_not_on_usage_or_unavailable(service):
    assert one(service, "Restart") == "on-failure"
    assert seconds(one(service, "RestartSec")) > 0
    assert "2" in words(service, "RestartPreventExitStatus")
    # The default start limit would leave the unit failed after a few quick failures at boot.
    assert read_unit(UNIT)["Unit"]["StartLimitIntervalSec"][-1] == "0"


def test_service_stops_with_sigterm_and_time_to_hold(service):
    assert one(service, "KillSignal") == "SIGTERM"
    assert seconds(one(service, "TimeoutStopSec")) >= 5


def test_service_runs_as_its_own_user_with_device_groups(service):
    assert one(service, "User") == "companion"
    assert {"dialout", "video"} <= set(words(service, "SupplementaryGroups"))


def test_service_is_hardened_without_hiding_devices(service):
    for key, value in {"NoNewPrivileges": "yes", "ProtectSystem": "strict", "ProtectHome": "yes",
                       "PrivateTmp": "yes", "ProtectKernelTunables": "yes", "ProtectKernelModules": "yes",
                       "ProtectControlGroups": "yes", "LockPersonality": "yes"}.items():
        assert one(service, key) == value, key
    assert set(words(service, "RestrictAddressFamilies")) >= {"AF_UNIX", "AF_INET", "AF_INET6"}
    # Code generated at run time (libffi, GStreamer's ORC) needs writable+executable memory.
    assert "MemoryDenyWriteExecute" not in service
    # Each of these puts the unit on a device allow-list: no serial port, no camera.
    for key in ("PrivateDevices", "DeviceAllow", "ProtectClock"):
        assert key not in service, key


def test_service_can_write_its_logs_and_recordings(service):
    assert one(service, "StateDirectory") == "companion"
    assert one(service, "LogsDirectory") == "companion"
    writable = {w.lstrip("-") for w in words(service, "ReadWritePaths")}
    assert {"/var/log/companion", "/var/lib/companion"} <= writable
    assert read_env(ENV_EXAMPLE)["COMPANION_LOG_DIR"] in writable


def test_service_logs_to_the_journal(service):
    assert one(service, "StandardOutput") == "journal"
    assert one(service, "SyslogIdentifier") == "companion"


# -- ExecStart and the environment file ----------------------------------------------------------
def test_exec_start_runs_companion_run_from_the_venv(service):
    assert one(service, "EnvironmentFile").lstrip("-") == "/etc/companion/companion.env"
    argv = shlex.split(one(service, "ExecStart"))
    assert argv[:2] == [str(INSTALL_ROOT / ".venv" / "bin" / "companion"), "run"]


def test_every_variable_of_exec_start_is_in_the_example_and_every_example_variable_is_used(service):
    used = set(re.findall(r"\$\{?(\w+)\}?", one(service, "ExecStart")))
    defined = set(read_env(ENV_EXAMPLE))
    assert used == defined
    assert {"COMPANION_CONNECT", "COMPANION_CAMERA", "COMPANION_CONFIG", "COMPANION_MISSION",
            "COMPANION_LOG_DIR"} <= used


def test_exec_start_with_the_example_environment_is_a_valid_companion_run(service):
    env = read_env(ENV_EXAMPLE)
    argv = expand_command(one(service, "ExecStart"), env)
    args = build_parser().parse_args(argv[1:])      # a wrong option exits 2 (SystemExit) here
    assert args.command == "run"
    assert args.mission == env["COMPANION_MISSION"] == "wait"
    assert str(args.log_dir) == env["COMPANION_LOG_DIR"]


def test_example_values_are_well_formed():
    env = read_env(ENV_EXAMPLE)
    assert parse_connection(env["COMPANION_CONNECT"]).kind == "serial"
    parse_camera_source(env["COMPANION_CAMERA"])
    # An absolute path into the installed repository, since a config name is looked up next to the
    # package, which a non-editable install does not have.
    config = Path(env["COMPANION_CONFIG"])
    assert (REPO / config.relative_to(INSTALL_ROOT)).is_file()


def test_the_commented_connection_examples_are_well_formed():
    examples = re.findall(r"^#\s+(\S+)\s{2,}", ENV_EXAMPLE.read_text(), re.MULTILINE)
    connections = [e for e in examples if e.startswith(("/dev/tty", "udpin:"))]
    assert len(connections) == 3
    for text in connections:
        parse_connection(text)


# -- systemd's own check -------------------------------------------------------------------------
# The only complaints accepted: what a build machine cannot have (the installed program, the user).
TOLERATED = re.compile(r"is not executable: No such file or directory|"
                       r"(user|User)[^\n]*companion[^\n]*(not found|does not exist|No such|[Ff]ailed to resolve)")


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_analyze_verify_accepts_the_unit(tmp_path):
    # verify insists that ExecStart's program exists: point it at one that does.
    text = re.sub(r"^ExecStart=\S+", "ExecStart=/bin/true", UNIT.read_text(), flags=re.MULTILINE)
    unit = tmp_path / UNIT.name
    unit.write_text(text)
    result = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True,
                            timeout=60, env={**os.environ, "SYSTEMD_LOG_COLOR": "0"})
    complaints = [line for line in (result.stdout + result.stderr).splitlines()
                  if line.strip() and not TOLERATED.search(line)]
    assert complaints == []


# -- sd_notify -----------------------------------------------------------------------------------
@pytest.fixture
def notify_socket(tmp_path, monkeypatch):
    """A unix datagram socket standing in for systemd's, named in NOTIFY_SOCKET."""
    path = tmp_path / "notify"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(path))
        sock.settimeout(2.0)
        monkeypatch.setenv("NOTIFY_SOCKET", str(path))
        yield sock


def test_notify_sends_ready_to_notify_socket(notify_socket):
    assert sd_notify.notify("READY=1") is True
    assert notify_socket.recv(4096) == b"READY=1"
    assert sd_notify.notify("WATCHDOG=1") is True
    assert notify_socket.recv(4096) == b"WATCHDOG=1"


@pytest.mark.skipif(sys.platform != "linux", reason="abstract unix sockets are Linux's")
def test_notify_reaches_an_abstract_socket(monkeypatch):
    name = f"companion-test-{os.getpid()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind("\0" + name)
        sock.settimeout(2.0)
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        assert sd_notify.notify("READY=1") is True
        assert sock.recv(4096) == b"READY=1"


def test_notify_is_a_no_op_outside_systemd_and_never_raises(tmp_path, monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert sd_notify.notify("READY=1") is False
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "nobody-listens"))
    assert sd_notify.notify("READY=1") is False


def test_watchdog_interval_reads_watchdog_usec(monkeypatch):
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    monkeypatch.setenv("WATCHDOG_USEC", "5000000")
    assert sd_notify.watchdog_interval_s() == 5.0
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert sd_notify.watchdog_interval_s() == 5.0


def test_watchdog_interval_is_none_without_a_watchdog_for_this_process(monkeypatch):
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    assert sd_notify.watchdog_interval_s() is None
    monkeypatch.setenv("WATCHDOG_USEC", "0")
    assert sd_notify.watchdog_interval_s() is None
    monkeypatch.setenv("WATCHDOG_USEC", "5000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))     # a parent's watchdog, inherited
    assert sd_notify.watchdog_interval_s() is None
