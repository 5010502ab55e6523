"""How closely the mock's vehicle follows velocity steps as the real autopilots did: the recorded commands of
data/*_velocity_response.csv replayed into the mock (GUIDED for ArduCopter, OFFBOARD for PX4, in the air at 4 m,
LOCAL_NED velocity at 20 Hz), and the RMS difference of the horizontal velocity.

    python -m sitl_mock.lab.velocity_response [DATA_DIR]
    python -m sitl_mock.lab.velocity_response --fit-px4 [DATA_DIR]

Prints one line per recording: its autopilot, the mock's RMS error in m/s, and the settings. --fit-px4 searches
a grid of the PX4 personality's first-order response (tau, gain) and prints each RMS and the best.
"""
from __future__ import annotations

import csv
import dataclasses
import math
import sys
from pathlib import Path

from sitl_mock.sim.autopilot import Arm, Autopilot, Frame, Mode, PositionTarget, SetMode, Takeoff
from sitl_mock.sim.personality import make_autopilot
from sitl_mock.sim.px4_autopilot import PX4_VELOCITY_RESPONSE, Px4Autopilot, Px4Mode
from sitl_mock.sim.vehicle import FirstOrderConfig
from sitl_mock.sim.ugv import UgvConfig
from sitl_mock.sim.world import World, WorldConfig

DT = 1 / 120
VEL_ONLY = 0b0000_1101_1100_0111
RECORDINGS = {"ardupilot": "arducopter_guided_velocity_response.csv", "px4": "px4_offboard_velocity_response.csv"}


def read(path: Path) -> list[dict[str, float]]:
    with open(path) as f:
        rows = [line for line in f if not line.startswith("#")]
    out = []
    for row in csv.DictReader(rows):
        out.append({"t": float(row["t_s"]), "cmd_n": float(row["cmd_vn"]), "cmd_e": float(row["cmd_ve"]),
                    "vn": float(row.get("vn", row.get("vx"))), "ve": float(row.get("ve", row.get("vy")))})
    return out


def airborne(personality: str, px4_response: FirstOrderConfig = PX4_VELOCITY_RESPONSE) -> Autopilot:
    world = World(WorldConfig(ugv=UgvConfig(trajectory="stationary")))
    ap = make_autopilot(personality, world) if personality == "ardupilot" else Px4Autopilot(world, response=px4_response)
    hold = PositionTarget(Frame.LOCAL_NED, VEL_ONLY)
    if personality == "ardupilot":
        ap.command(SetMode(Mode.GUIDED)); ap.command(Arm()); ap.command(Takeoff(4.0))
        steps = int(8.0 / DT)
    else:
        for _ in range(int(4.5 / DT)):
            ap.set_position_target(hold)
            ap.step(DT)
        ap.command(SetMode(Px4Mode.OFFBOARD)); ap.command(Arm())
        climb = PositionTarget(Frame.LOCAL_NED, VEL_ONLY, velocity=(0.0, 0.0, -1.0))
        for _ in range(int(4.0 / DT)):
            ap.set_position_target(climb)
            ap.step(DT)
        steps = int(2.0 / DT)
    for _ in range(steps):
        ap.set_position_target(hold)
        ap.step(DT)
    return ap


def rms_error(personality: str, rows: list[dict[str, float]],
              px4_response: FirstOrderConfig = PX4_VELOCITY_RESPONSE) -> float:
    ap = airborne(personality, px4_response)
    t0 = ap.t
    errors, i, every = [], 0, int(round(1 / (20.0 * DT)))
    k = 0
    while i < len(rows):
        t = ap.t - t0
        while i < len(rows) and rows[i]["t"] <= t:
            v = ap.world.sensors.ekf.v_local
            errors.append((v[0] - rows[i]["vn"]) ** 2 + (v[1] - rows[i]["ve"]) ** 2)
            i += 1
        j = max(0, min(len(rows) - 1, i))
        if k % every == 0:
            ap.set_position_target(PositionTarget(Frame.LOCAL_NED, VEL_ONLY,
                                                  velocity=(rows[j]["cmd_n"], rows[j]["cmd_e"], 0.0)))
        ap.step(DT)
        k += 1
    return math.sqrt(sum(errors) / len(errors))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    fit = "--fit-px4" in argv
    argv = [a for a in argv if a != "--fit-px4"]
    folder = Path(argv[0]) if argv else Path(__file__).resolve().parents[2] / "data"
    if fit:
        rows = read(folder / RECORDINGS["px4"])
        grid = [(rms_error("px4", rows, dataclasses.replace(PX4_VELOCITY_RESPONSE, tau_s=tau, gain=gain)), tau, gain)
                for tau in (0.7, 0.8, 0.9, 0.95, 1.0, 1.1) for gain in (0.84, 0.86, 0.88, 0.9, 0.95, 1.0)]
        for rms, tau, gain in grid:
            print(f"px4 tau {tau:.2f} s gain {gain:.2f}: RMS {rms:.3f} m/s")
        rms, tau, gain = min(grid)
        print(f"best: tau {tau:.2f} s, gain {gain:.2f}, RMS {rms:.3f} m/s")
        return 0
    for personality, name in RECORDINGS.items():
        path = folder / name
        if not path.is_file():
            print(f"{personality}: {path} not found")
            continue
        rows = read(path)
        print(f"{personality}: mock vs {name}: horizontal velocity RMS error {rms_error(personality, rows):.3f} m/s "
              f"over {rows[-1]['t']:.0f} s ({len(rows)} samples; mock vehicle at its defaults, 20 Hz LOCAL_NED "
              f"velocity setpoints at 4 m)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
