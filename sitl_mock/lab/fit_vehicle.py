"""`python -m sitl_mock.lab.fit_vehicle`: fit the ArduCopter vehicle model to a recorded SITL flight.

The recording (data/arducopter_guided_velocity_response.csv, see data/README.md) is ArduCopter SITL
in GUIDED answering velocity setpoints: steps, sines, circles and a vertical step. Each part is
replayed through a model from the recorded state at its first sample, the setpoint in force held
between samples, the model stepped at the simulator's physics rate; the error is the model's
velocity against the recorded one at every sample.

The model starts from the recording's own parameters (its first line); the airframe's terms
(`attitude_lag_s`, `drag_per_s`, `climb_tau_s`: no ArduCopter parameter sets them) are fitted on the
STEP segments only (horizontal steps for the first two, the vertical step for the third), and the
SINES and CIRCLES are held out for validation. Printed: the RMS velocity error of each part for the
old first-order model, the ArduCopter model with its starting values, and the fitted one.
"""
from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitl_mock.sim.vehicle import ArduCopterConfig, Multicopter, MulticopterConfig, VehicleCommand, VehicleState

ROOT = Path(__file__).resolve().parents[2]
RECORDING = ROOT / "data" / "arducopter_guided_velocity_response.csv"
PHYSICS_DT_S = 1.0 / 120.0           # the lockstep harness's physics step

# Segments of the recording (data/README.md): the parts fitted on and the parts held out.
PARTS = {
    "steps": range(0, 16),           # 0.5, 1, 2 m/s forward and back, a lateral step, with the rests between
    "sines": range(16, 22),          # 1 m/s at 0.1, 0.3, 0.6 Hz
    "circles": range(22, 28),        # a point on 12 m circles at 0.6, 0.84, 1.5 m/s
    "vertical": range(28, 31),       # 0.5 m/s down, up, rest
}
FIT_PARTS = ("steps", "vertical")
VALIDATION_PARTS = ("sines", "circles")
# What the fit moves, on which part, from where (no lag, no drag; the climb rate lag 1/PSC_VELZ_P = 0.2 s).
FREE = {"attitude_lag_s": ("steps", 0.0), "drag_per_s": ("steps", 0.0), "climb_tau_s": ("vertical", 0.2)}


@dataclass(frozen=True)
class Recording:
    params: dict[str, float]         # the first line's NAME=value pairs
    t: np.ndarray
    segment: np.ndarray
    cmd: np.ndarray                  # (n, 3) setpoint in force, NED m/s
    p: np.ndarray                    # (n, 3) LOCAL_POSITION_NED
    v: np.ndarray                    # (n, 3)
    yaw: np.ndarray


def load_recording(path: Path = RECORDING) -> Recording:
    with open(path) as f:
        first = f.readline()
    if not first.startswith("#") or "params" not in first:
        raise ValueError(f"{path}: the first line should be a comment naming the parameters, got {first[:60]!r}")
    params = {}
    for word in first.split("params", 1)[1].split():
        name, _, value = word.partition("=")
        params[name] = float(value)
    data = np.genfromtxt(path, delimiter=",", skip_header=1, names=True)
    col = lambda *names: np.column_stack([data[n] for n in names])   # noqa: E731
    return Recording(params, data["t_s"], data["segment"].astype(int), col("cmd_vn", "cmd_ve", "cmd_vd"),
                     col("x_n", "y_e", "z_d"), col("vn", "ve", "vd"), data["yaw_rad"])


def recorded_config(rec: Recording, **airframe) -> MulticopterConfig:
    """The ArduCopter model with the recording's parameters (the rest ArduCopter's defaults)."""
    names = {f.name for f in dataclasses.fields(ArduCopterConfig)}
    known = {k: v for k, v in rec.params.items() if k in names}
    return MulticopterConfig(model="arducopter", arducopter=ArduCopterConfig(**known, **airframe))


def starting_config(rec: Recording) -> MulticopterConfig:
    return recorded_config(rec, **{name: start for name, (_, start) in FREE.items()})


def first_order_config() -> MulticopterConfig:
    """The simulator's former vehicle, as it was (tau 0.35 s, 3 m/s^2, 20 deg), with no speed limit below the recording's."""
    return MulticopterConfig(model="first_order", vmax_xy_mps=10.0)


def replay(config: MulticopterConfig, rec: Recording, part: str) -> np.ndarray:
    """The model's velocity at each sample of the part, from the recorded state at its first sample."""
    idx = np.flatnonzero(np.isin(rec.segment, PARTS[part]))
    i0 = idx[0]
    state = VehicleState(p_world=rec.p[i0].copy(), v_world=rec.v[i0].copy(), yaw=float(rec.yaw[i0]))
    vehicle = Multicopter(config, state)
    out = np.empty((len(idx), 3))
    out[0] = state.v_world
    t = rec.t[i0]
    for k in range(1, len(idx)):
        cmd = VehicleCommand(tuple(rec.cmd[idx[k - 1]]), 0.0, motors_on=True)
        state.yaw = float(rec.yaw[idx[k - 1]])          # the recorded heading (only the camera's tilt depends on it)
        t_next = rec.t[idx[k]]
        while t < t_next - 1e-9:
            dt = min(PHYSICS_DT_S, t_next - t)
            vehicle.step(dt, cmd, np.zeros(3))
            t += dt
        out[k] = state.v_world
    return out


def rms_errors(config: MulticopterConfig, rec: Recording, part: str) -> tuple[float, float]:
    """RMS of the horizontal velocity error (vector length) and of the vertical one, m/s."""
    idx = np.flatnonzero(np.isin(rec.segment, PARTS[part]))
    err = replay(config, rec, part) - rec.v[idx]
    return float(np.sqrt(np.mean(err[:, 0] ** 2 + err[:, 1] ** 2))), float(np.sqrt(np.mean(err[:, 2] ** 2)))


def _part_cost(config: MulticopterConfig, rec: Recording, part: str) -> float:
    horizontal, vertical = rms_errors(config, rec, part)
    return vertical if part == "vertical" else horizontal


def fit(rec: Recording, rounds: int = 4, log=None) -> MulticopterConfig:
    """Coordinate search over the free terms, each on its own part: step halved round by round."""
    config = starting_config(rec)
    steps = {name: 0.05 for name in FREE}
    for _ in range(rounds):
        for name, (part, _) in FREE.items():
            best = _part_cost(config, rec, part)
            while True:
                moved = False
                for sign in (1.0, -1.0):
                    value = getattr(config.arducopter, name) + sign * steps[name]
                    if value < 0.0:
                        continue
                    trial = dataclasses.replace(config, arducopter=dataclasses.replace(config.arducopter, **{name: value}))
                    cost = _part_cost(trial, rec, part)
                    if cost < best - 1e-6:
                        config, best, moved = trial, cost, True
                        break
                if not moved:
                    break
            if log:
                log(f"  {name} = {getattr(config.arducopter, name):.4f} ({part} RMS {best:.4f} m/s)")
            steps[name] /= 2.0
    return config


def table(rec: Recording, models: dict[str, MulticopterConfig]) -> list[str]:
    parts = list(PARTS)
    lines = ["| model | " + " | ".join(f"{p} ({'fit' if p in FIT_PARTS else 'held out'})" for p in parts) + " |",
             "|---|" + "---|" * len(parts)]
    for label, config in models.items():
        cells = []
        for part in parts:
            horizontal, vertical = rms_errors(config, rec, part)
            cells.append(f"{vertical:.3f}" if part == "vertical" else f"{horizontal:.3f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sitl_mock.lab.fit_vehicle", description=__doc__.split("\n\n")[0])
    parser.add_argument("--recording", type=Path, default=RECORDING, help="the CSV (default: %(default)s)")
    parser.add_argument("--rounds", type=int, default=4, help="coordinate-search rounds (default 4)")
    args = parser.parse_args(argv)
    try:
        rec = load_recording(args.recording)
    except (OSError, ValueError) as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    print(f"recording: {args.recording} ({len(rec.t)} samples); parameters: "
          + " ".join(f"{k}={v:g}" for k, v in rec.params.items()))
    print(f"fitting {', '.join(FREE)} on {' and '.join(FIT_PARTS)}:")
    fitted = fit(rec, args.rounds, log=print)
    a = fitted.arducopter
    print("fitted: " + ", ".join(f"{name}={getattr(a, name):g}" for name in FREE))
    print("\nRMS velocity error, m/s (horizontal: length of the NE error; vertical: down)\n")
    models = {"first_order (tau 0.35 s, the former default)": first_order_config(),
              "arducopter, starting values": starting_config(rec),
              "arducopter, fitted": fitted,
              "arducopter, the simulator's defaults": recorded_config(rec)}
    for line in table(rec, models):
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
