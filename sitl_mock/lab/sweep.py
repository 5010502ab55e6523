"""Monte-Carlo sweeps: many independent lockstep attempts over randomized conditions (`sitl-mock sweep`).

A sweep file (YAML, config/sweeps/) names a distribution for each condition
that varies (the UGV's path and speeds, wind, camera and link latency, sensor
noise, the companion's configuration) and the number of attempts. Attempt i
(1-based) is one take-off-track-land cycle from the deck (`CycleConfig` with
attempts=1) flown by `harness.run_flight`; its conditions and its world seed
are drawn from the sweep's seed and i alone (one random stream per condition),
so any attempt is flown again by itself (`sitl-mock sweep replay`) and a row
never depends on which worker ran it or on the attempts before it.

Attempts run as Ray tasks (`ray.init()` on this machine, or `address` of a
running cluster) or in a process pool; each finished attempt is one row in
the results file (`sweep_store`), and a rerun skips the attempts already there.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.util
import json
import math
import multiprocessing
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from companion.config import CompanionConfig, load_config
from companion.config_loader import ConfigError, build, find_yaml, read_yaml
from companion.core.cycle_mission import CycleConfig
from sitl_mock.lab.campaign import describe
from sitl_mock.lab.harness import LINK_LATENCY_S, AttemptResult, FlightResult, run_flight
from sitl_mock.lab.scenarios import CONFIG_DIR, load_scenario, with_wind
from sitl_mock.sim.scenario import Scenario
from sitl_mock.sim.ugv import TRAJECTORIES

SWEEP_DIR = CONFIG_DIR / "sweeps"
# landed: on the deck, by the truth. off_deck: the attempt's last touchdown was on the ground or a crash, or the
# companion ended it in a touchdown the truth does not find on the deck. no_landing: anything else (no
# touchdown, or the deck touched and the landing abandoned: its detail says so).
OUTCOMES = ("landed", "off_deck", "no_landing")
DEFAULT_CYCLE = dict(land_after_s=10.0, land_after="takeoff", rest_s=1.0, first_takeoff_s=1.0)
DEFAULT_MAX_SIM_S = 60.0
SENSOR_NOISE_FIELDS = ("rangefinder_noise_m", "accel_noise_mps2", "gyro_noise_radps", "attitude_noise_rad",
                       "ekf_pos_noise_m", "ekf_vel_noise_mps", "ekf_drift_m_per_sqrt_s")


class SweepError(ConfigError):
    """A sweep file that cannot be used; the message names the file and the key."""


# -- conditions ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Condition:
    name: str
    kind: type                                   # str or float
    base: Callable[[Scenario], object]           # its value when the sweep file leaves it out
    minimum: float | None = None                 # inclusive; None: any
    positive: bool = False                       # strictly above the minimum (0)
    help: str = ""


def _wind_speed(s: Scenario) -> float:
    return math.hypot(s.world.wind.north_mps, s.world.wind.east_mps)


def _wind_from(s: Scenario) -> float:
    w = s.world.wind
    return math.degrees(math.atan2(-w.east_mps, -w.north_mps)) % 360.0 if _wind_speed(s) else 0.0


# The order is fixed: condition k draws from the stream (seed, attempt, k), so adding a condition to
# the end, or changing one distribution, leaves the other conditions' draws as they were.
CONDITIONS = (
    Condition("config", str, lambda s: "default", help="companion configuration (config/NAME.yaml or a path)"),
    Condition("path", str, lambda s: s.world.ugv.trajectory, help="UGV trajectory: " + ", ".join(TRAJECTORIES)),
    Condition("v_mps", float, lambda s: s.world.ugv.v_mps, 0.0, True, help="UGV forward speed (square and "
              "back_and_forth divide by it; random: the largest)"),
    Condition("w_radps", float, lambda s: s.world.ugv.w_radps, help="UGV yaw rate (circular, square turns; "
              "random: the largest)"),
    Condition("wind_speed_mps", float, _wind_speed, 0.0, help="mean wind speed"),
    Condition("wind_from_deg", float, _wind_from, help="where the mean wind blows from: 0 north, 90 east"),
    Condition("gust_std_mps", float, lambda s: s.world.wind.gust_std_mps, 0.0, help="gusts' standard deviation"),
    Condition("camera_latency_s", float, lambda s: s.camera.latency_s, 0.0, help="capture to delivery"),
    Condition("link_latency_s", float, lambda s: LINK_LATENCY_S, 0.0, help="companion to autopilot"),
    Condition("camera_noise_std", float, lambda s: s.camera.noise_std, 0.0, help="pixel noise, 8-bit units"),
    Condition("sensor_noise_scale", float, lambda s: 1.0, 0.0,
              help="multiplies every sensor noise (" + ", ".join(SENSOR_NOISE_FIELDS) + ")"),
)
CONDITION_NAMES = tuple(c.name for c in CONDITIONS)
_BY_NAME = {c.name: c for c in CONDITIONS}


@dataclass(frozen=True)
class Distribution:
    """constant (one value), choice (uniform over values) or uniform (continuous on [low, high])."""

    kind: str
    values: tuple

    def draw(self, rng: np.random.Generator):
        if self.kind == "constant":
            return self.values[0]
        if self.kind == "choice":
            return self.values[int(rng.integers(len(self.values)))]
        low, high = self.values
        return float(rng.uniform(low, high))

    def describe(self) -> str:
        if self.kind == "constant":
            return str(self.values[0])
        if self.kind == "choice":
            return "one of " + ", ".join(str(v) for v in self.values)
        return f"uniform on [{self.values[0]:g}, {self.values[1]:g}]"


def parse_distribution(condition: Condition, data: object, where: str) -> Distribution:
    if isinstance(data, dict):
        if len(data) != 1 or next(iter(data)) not in ("choice", "uniform"):
            raise SweepError(f"{where}: expected a value, {{choice: [...]}} or {{uniform: [low, high]}}, "
                             f"got {data!r}")
        kind, values = next(iter(data.items()))
        if not isinstance(values, list) or not values:
            raise SweepError(f"{where}.{kind}: expected a non-empty list, got {values!r}")
        if kind == "uniform":
            if condition.kind is not float:
                raise SweepError(f"{where}: uniform needs numbers; {condition.name} takes choices")
            if len(values) != 2 or not values[0] <= values[1]:
                raise SweepError(f"{where}.uniform: expected [low, high] with low <= high, got {values!r}")
    else:
        kind, values = "constant", [data]
    checked = tuple(_check_value(condition, v, where) for v in values)
    return Distribution(kind, checked)


def _check_value(condition: Condition, value: object, where: str):
    if condition.kind is str:
        if not isinstance(value, str):
            raise SweepError(f"{where}: {value!r} is not a name")
        if condition.name == "path" and value not in TRAJECTORIES:
            raise SweepError(f"{where}: path {value!r} is not one of {', '.join(TRAJECTORIES)}")
        if condition.name == "config":
            try:
                load_config(value)
            except ConfigError as exc:
                raise SweepError(f"{where}: {exc}") from None
        return value
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise SweepError(f"{where}: {value!r} is not a number")
    if condition.minimum is not None and (value < condition.minimum
                                          or (condition.positive and value <= condition.minimum)):
        bound = "above" if condition.positive else "at least"
        raise SweepError(f"{where}: {value!r} must be {bound} {condition.minimum:g}")
    return float(value)


# -- the sweep file ------------------------------------------------------------------------------
SWEEP_KEYS = ("attempts", "seed", "sim", "cycle", "max_sim_s", "conditions")


@dataclass(frozen=True)
class Sweep:
    attempts: int
    seed: int
    conditions: tuple[tuple[str, Distribution], ...]      # only those the file names, in CONDITIONS order
    cycle: CycleConfig
    max_sim_s: float
    sim: str | None                                       # simulator scenario the conditions are applied to
    sweep_id: str                                         # hash of everything but the number of attempts
    source: str = ""                                      # the file, as given

    def distribution(self, name: str) -> Distribution | None:
        return dict(self.conditions).get(name)


def load_sweep(name_or_path: str) -> Sweep:
    """A sweep file by path, or by name of a file in config/sweeps/; raises SweepError (a ValueError)."""
    try:
        path = find_yaml(name_or_path, SWEEP_DIR, "sweep")
        data = read_yaml(path)
    except ConfigError as exc:
        raise SweepError(str(exc)) from None
    return sweep_from_dict(data, str(path), source=name_or_path)


def sweep_from_dict(data: dict, where: str = "sweep", source: str = "") -> Sweep:
    unknown = sorted(set(data) - set(SWEEP_KEYS), key=str)
    if unknown:
        raise SweepError(f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(SWEEP_KEYS)})")
    attempts, seed = data.get("attempts"), data.get("seed", 1)
    if not isinstance(attempts, int) or isinstance(attempts, bool) or attempts < 1:
        raise SweepError(f"{where}.attempts: expected a whole number >= 1, got {attempts!r}")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise SweepError(f"{where}.seed: expected a whole number >= 0, got {seed!r}")
    cycle_data = data.get("cycle") or {}
    if not isinstance(cycle_data, dict):
        raise SweepError(f"{where}.cycle: expected a mapping, got {cycle_data!r}")
    if "attempts" in cycle_data:
        raise SweepError(f"{where}.cycle.attempts: every sweep attempt is one cycle; set the top-level attempts")
    try:
        cycle = build(CycleConfig, {**DEFAULT_CYCLE, **cycle_data, "attempts": 1}, f"{where}.cycle")
    except ConfigError as exc:
        raise SweepError(str(exc)) from None
    max_sim_s = data.get("max_sim_s", DEFAULT_MAX_SIM_S)
    if not isinstance(max_sim_s, (int, float)) or isinstance(max_sim_s, bool) or not max_sim_s > 0:
        raise SweepError(f"{where}.max_sim_s: expected a number of seconds above 0, got {max_sim_s!r}")
    sim = data.get("sim")
    if sim is not None:
        if not isinstance(sim, str):
            raise SweepError(f"{where}.sim: expected a scenario name or path, got {sim!r}")
        try:
            load_scenario(sim)
        except ConfigError as exc:
            raise SweepError(f"{where}.sim: {exc}") from None
    given = data.get("conditions") or {}
    if not isinstance(given, dict):
        raise SweepError(f"{where}.conditions: expected a mapping, got {given!r}")
    for key in given:
        if key not in _BY_NAME:
            raise SweepError(f"{where}.conditions.{key}: unknown condition (allowed: {', '.join(CONDITION_NAMES)})")
    conditions = tuple((c.name, parse_distribution(c, given[c.name], f"{where}.conditions.{c.name}"))
                       for c in CONDITIONS if c.name in given)
    identity = {k: v for k, v in data.items() if k != "attempts"}
    sweep_id = hashlib.sha256(json.dumps(identity, sort_keys=True, default=str).encode()).hexdigest()[:12]
    return Sweep(attempts, seed, conditions, cycle, float(max_sim_s), sim, sweep_id, source)


# -- one attempt ---------------------------------------------------------------------------------
def attempt_rng(sweep: Sweep, attempt: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([sweep.seed, attempt, stream])


def attempt_seed(sweep: Sweep, attempt: int) -> int:
    """The world's and camera's seed of an attempt (its own stream, after the conditions')."""
    return int(attempt_rng(sweep, attempt, len(CONDITIONS)).integers(2**31))


def draw_conditions(sweep: Sweep, attempt: int) -> dict:
    """Every condition's value for this attempt: drawn where the sweep names it, else the base scenario's."""
    base = _base_scenario(sweep.sim)
    values = {}
    for k, condition in enumerate(CONDITIONS):
        dist = sweep.distribution(condition.name)
        values[condition.name] = (condition.base(base) if dist is None
                                  else dist.draw(attempt_rng(sweep, attempt, k)))
    return values


@functools.lru_cache(maxsize=8)
def _base_scenario(sim: str | None) -> Scenario:
    return load_scenario(sim)


@functools.lru_cache(maxsize=8)
def _companion_config(name: str) -> CompanionConfig:
    return load_config(name)


def scenario_for(base: Scenario, values: dict) -> Scenario:
    """The base scenario with the attempt's conditions in it (link latency and config go elsewhere)."""
    w = base.world
    ugv = dataclasses.replace(w.ugv, trajectory=values["path"], v_mps=values["v_mps"], w_radps=values["w_radps"])
    scale = values["sensor_noise_scale"]
    sensors = dataclasses.replace(w.sensors, **{f: getattr(w.sensors, f) * scale for f in SENSOR_NOISE_FIELDS})
    camera = dataclasses.replace(base.camera, latency_s=values["camera_latency_s"],
                                 noise_std=values["camera_noise_std"])
    world = dataclasses.replace(w, ugv=ugv, sensors=sensors)
    return with_wind(dataclasses.replace(base, world=world, camera=camera), values["wind_speed_mps"],
                     values["wind_from_deg"], values["gust_std_mps"])


def fly_attempt(sweep: Sweep, attempt: int, keep_trace: bool = False,
                log_path: Path | str | None = None, config: str | None = None) -> tuple[dict, FlightResult]:
    """Fly one attempt; (its row, the flight). Pure function of (sweep, attempt) but for wall_time_s.

    config: another companion configuration (name or YAML path) in place of the attempt's, in the same
    conditions and seed: a candidate controller tried on the attempt a sweep found hard."""
    values = draw_conditions(sweep, attempt)
    if config is not None:
        values["config"] = config
    seed = attempt_seed(sweep, attempt)
    scenario = scenario_for(_base_scenario(sweep.sim), values)
    result = run_flight(scenario, _companion_config(values["config"]), sweep.cycle, seed, sweep.max_sim_s,
                        log_path, keep_trace=keep_trace, link_latency_s=values["link_latency_s"])
    return attempt_row(sweep, attempt, seed, values, result), result


def attempt_row(sweep: Sweep, attempt: int, seed: int, values: dict, result: FlightResult) -> dict:
    a = result.attempts[0] if result.attempts else None
    outcome, detail = attempt_outcome(a)
    e = result.tracking_errors
    return {
        "sweep_id": sweep.sweep_id, "sweep_file": sweep.source, "attempt": attempt, "seed": seed, **values,
        "outcome": outcome, "detail": detail,
        "touchdown_error_m": a.touchdown_distance_m if a is not None else None,
        "mae_x_m": _finite(e.mae_x), "mae_y_m": _finite(e.mae_y),
        "max_abs_x_m": e.max_abs_x if e.n else None, "max_abs_y_m": e.max_abs_y if e.n else None,
        "relocalizations": result.relocalizations, "sim_time_s": result.sim_time_s,
        "wall_time_s": result.wall_time_s,
    }


def attempt_outcome(a: AttemptResult | None) -> tuple[str, str]:
    """(outcome, detail) of an attempt (see OUTCOMES)."""
    if a is None:
        return "no_landing", "no land signal"
    if a.success:
        return "landed", describe(a)
    if a.surface == "ground" or a.crashed or a.outcome == "touchdown":
        return "off_deck", describe(a)
    return "no_landing", describe(a) + (" after touching the deck" if a.surface == "deck" else "")


def _finite(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


def run_attempt(task: tuple[Sweep, int]) -> dict:
    """A worker's entry point (top level, so a spawned process or a Ray worker can import it)."""
    import cv2

    cv2.setNumThreads(1)           # the attempts share the cores
    sweep, attempt = task
    return fly_attempt(sweep, attempt)[0]


# -- running many -----------------------------------------------------------------------------------
def installed(module: str) -> bool:
    """Whether an optional package (the `.[scale]` extra: ray, pyarrow) can be imported, without importing it."""
    return importlib.util.find_spec(module) is not None


def ray_available() -> bool:
    return installed("ray")


def choose_executor(jobs: int | None, address: str | None) -> str:
    """"ray" for --address, or with ray installed and no --jobs; else "pool"."""
    return "ray" if address or (jobs is None and ray_available()) else "pool"


def run_pool(sweep: Sweep, attempts: list[int], jobs: int) -> Iterator[dict]:
    """Rows as attempts finish, from `jobs` spawned processes."""
    if jobs <= 1 or len(attempts) <= 1:
        for attempt in attempts:
            yield run_attempt((sweep, attempt))
        return
    with multiprocessing.get_context("spawn").Pool(min(jobs, len(attempts))) as pool:
        yield from pool.imap_unordered(run_attempt, [(sweep, a) for a in attempts], chunksize=1)


def run_ray(sweep: Sweep, attempts: list[int], address: str | None = None) -> Iterator[dict]:
    """Rows as attempts finish, one Ray task (one CPU) each; a local Ray instance unless `address`.

    A cluster's workers must have this project installed (the same version) to import the task.
    """
    import ray

    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(run_attempt)
        pending = [task.remote((sweep, a)) for a in attempts]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        if started:
            ray.shutdown()


def run_sweep(sweep: Sweep, store, executor: str = "auto", jobs: int | None = None,
              address: str | None = None, progress: Callable[[int, int, dict], None] | None = None) -> int:
    """Fly the attempts not yet in `store`, appending each row as it finishes; returns how many were flown.

    executor: "ray", "pool" or "auto" (`choose_executor`); a pool has `jobs` processes, all cores by default.
    """
    todo = [a for a in range(1, sweep.attempts + 1) if a not in store.attempts()]
    if executor == "auto":
        executor = choose_executor(jobs, address)
    if executor == "ray":
        if not ray_available():
            raise RuntimeError("ray is not installed: pip install -e '.[scale]', or run with --jobs N")
        rows: Iterable[dict] = run_ray(sweep, todo, address)
    else:
        rows = run_pool(sweep, todo, jobs or multiprocessing.cpu_count())
    flown = 0
    try:
        for row in rows:
            store.append(row)
            flown += 1
            if progress:
                progress(flown, len(todo), row)
    finally:
        store.flush()
    return flown


class ProgressBar:
    """A text progress bar on stderr: in place on a terminal, else one line per percent."""

    def __init__(self, total: int, already: int, stream=sys.stderr):
        self.total, self.already, self.stream = total, already, stream
        self.landed = 0
        self.t0 = time.monotonic()
        self._tty = stream.isatty()
        self._last_pct = -1

    def __call__(self, done: int, todo: int, row: dict) -> None:
        self.landed += row["outcome"] == "landed"
        pct = int(100 * done / todo) if todo else 100
        if not self._tty and pct == self._last_pct and done != todo:
            return
        self._last_pct = pct
        elapsed = time.monotonic() - self.t0
        eta = elapsed / done * (todo - done)
        width = 30
        filled = int(width * done / todo) if todo else width
        line = (f"[{'#' * filled}{'.' * (width - filled)}] {self.already + done}/{self.total} "
                f"({done}/{todo} this run), landed {self.landed}/{done}, "
                f"{3600 * done / elapsed:.0f} attempts/h, ETA {eta / 60:.1f} min")
        self.stream.write(("\r" + line) if self._tty else line + "\n")
        if self._tty and done == todo:
            self.stream.write("\n")
        self.stream.flush()


def replay_command(sweep_file: str, attempt: int) -> str:
    return f"sitl-mock sweep replay {sweep_file} --attempt {attempt} --plot attempt-{attempt}.png"
