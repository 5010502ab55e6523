"""Campaigns: the paper's simulated experiments, flown in lockstep (section 4.2).

* `lifelong` (section 4.2.3, Table 2): one flight on a circular UGV path at
  (vx, wz); `cycles` attempts, the land signal 10 s after each takeoff, 1 s of
  rest on the deck between landings.
* `same-start` (sections 4.2.1-4.2.2, Figure 10): the system re-launched for
  every try: one attempt per flight, the land signal 30 s after tracking
  starts, the UGV starting when the UAV takes off; a linear (0.5 m/s) and a
  circular (0.5 m/s, 0.05 rad/s) path, `runs` flights per box (seeds seed ..
  seed + runs - 1), with and without prediction.

Beyond the paper (issue 10), either scenario flies any `PATHS` (`path`, with
the square's side, the back-and-forth leg and the random segments' length),
in steady wind with gusts, and with either speed limit: the paper's AR.Drone
(2 m/s, the default without a simulator scenario) or ArduCopter's own
(WPNAV_SPEED, with ANGLE_MAX in the fitted model), which then is also the
companion's command limit (`control.v_max_mps`, the airframe's limit).

A campaign is a list of `Job`s (one flight each, picklable, so independent
flights can run in separate processes) and a summary of their results. The
optional plots follow the paper's Figures 6-13 and need matplotlib, which is
not a dependency of the project.
"""
from __future__ import annotations

import dataclasses
import math
import multiprocessing
import platform as host
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from companion.config import CompanionConfig, load_config
from companion.core.cycle_mission import CycleConfig
from sitl_mock.lab.harness import LINK_LATENCY_S, PHYSICS_DT_S, AttemptResult, FlightResult, run_flight
from sitl_mock.lab.scenarios import PAPER_VMAX_XY_MPS, with_wind
from sitl_mock.sim.scenario import Scenario

SCENARIOS = ("lifelong", "same-start")
PATHS = ("linear", "circular", "square", "back_and_forth", "random")
SPEED_LIMITS = ("paper", "arducopter")
# The path parameters a campaign may set, each with the one path it belongs to (UgvConfig's field names).
PATH_PARAMETERS = {"square_side_m": "square", "back_and_forth_m": "back_and_forth",
                   "random_segment_max_s": "random"}
TURNING_PATHS = ("circular", "square")   # wz is their yaw rate (the square's at its corners); random: the largest
LIFELONG_DEFAULT = (0.5, 0.05)                     # section 4.2.3, nominal conditions
SAME_START_PATHS = (("linear", 0.5, 0.0), ("circular", 0.5, 0.05))   # section 4.2.1
LIFELONG_CYCLES = dict(land_after_s=10.0, land_after="takeoff", rest_s=1.0)
SAME_START_CYCLES = dict(attempts=1, land_after_s=30.0, land_after="tracking", rest_s=1.0)
MAX_SIM_PER_ATTEMPT_S = 60.0    # a paper attempt takes about 21 s; a flight lost for good ends here
MAX_SIM_MARGIN_S = 60.0


@dataclass(frozen=True)
class CampaignSettings:
    scenario: str                       # lifelong, same-start
    controller: str = "default"         # config name or YAML path
    vx: float | None = None             # None: the paper's value for the scenario
    wz: float | None = None
    cycles: int = 50                    # lifelong: attempts
    runs: int = 5                       # same-start: flights per box
    prediction: bool | None = None      # None: lifelong as configured, same-start both
    seed: int = 1
    sim: str | None = None              # simulator scenario (name or YAML) the campaign starts from
    autopilot: str = "ardupilot"        # the mock's personality: ardupilot or px4
    path: str | None = None             # one of PATHS; None: the paper's (lifelong circular, same-start both)
    square_side_m: float | None = None  # None: the simulator scenario's (PATH_PARAMETERS)
    back_and_forth_m: float | None = None
    random_segment_max_s: float | None = None
    wind_mps: float | None = None       # steady wind speed; None: the simulator scenario's wind
    wind_from_deg: float = 0.0          # where it blows from: 0 north, 90 east
    gust_std_mps: float | None = None   # None: the simulator scenario's
    speed_limits: str | None = None     # one of SPEED_LIMITS; None: the simulator scenario's (without one: paper)

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario: {self.scenario!r} is not one of {', '.join(SCENARIOS)}")
        if self.cycles < 1 or self.runs < 1:
            raise ValueError("cycles and runs must be >= 1")
        if self.path is not None and self.path not in PATHS:
            raise ValueError(f"path: {self.path!r} is not one of {', '.join(PATHS)}")
        if self.speed_limits is not None and self.speed_limits not in SPEED_LIMITS:
            raise ValueError(f"speed limits: {self.speed_limits!r} is not one of {', '.join(SPEED_LIMITS)}")
        if self.vx is not None and not self.vx > 0:
            raise ValueError(f"vx: {self.vx:g} m/s must be above 0 (a path is driven forwards)")
        path = self.path or ("circular" if self.scenario == "lifelong" else None)
        if self.wz is not None:
            if path == "linear":
                raise ValueError("wz: the linear path has no yaw rate")
            if path in TURNING_PATHS and self.wz == 0:
                raise ValueError(f"wz: the {path} path needs a yaw rate other than 0 (or --path linear)")
            if path == "random" and self.wz < 0:
                raise ValueError(f"wz: {self.wz:g} rad/s is the random path's largest yaw rate, it must be >= 0")
        for name, owner in PATH_PARAMETERS.items():
            value = getattr(self, name)
            if value is None:
                continue
            if path != owner:
                given = path or "the paper's linear and circular"
                raise ValueError(f"{name}: applies to the {owner} path only (path: {given})")
            if not value > 0:
                raise ValueError(f"{name}: {value:g} must be above 0")
        for name in ("wind_mps", "gust_std_mps"):
            value = getattr(self, name)
            if value is not None and not value >= 0:
                raise ValueError(f"{name}: {value:g} m/s must be >= 0")
        if self.wind_from_deg != 0.0 and self.wind_mps is None:
            raise ValueError("wind_from_deg: give the wind's speed too (wind_mps)")
        if not math.isfinite(self.wind_from_deg):
            raise ValueError(f"wind_from_deg: {self.wind_from_deg} is not a direction")


@dataclass(frozen=True)
class Job:
    """One flight of a campaign."""

    label: str                          # for progress lines
    slug: str                           # for file names
    scenario: Scenario
    config: CompanionConfig
    cycles: CycleConfig
    seed: int
    max_sim_s: float
    log_path: str | None = None
    keep_trace: bool = False
    single_thread: bool = False         # one OpenCV thread: the flights share the cores
    autopilot: str = "ardupilot"


# -- building the jobs ----------------------------------------------------------------------
def controller_config(name_or_path: str, prediction: bool | None) -> CompanionConfig:
    """The named configuration with prediction forced on or off; raises ConfigError."""
    config = load_config(name_or_path)
    if prediction is None:
        return config
    return dataclasses.replace(config, prediction=dataclasses.replace(config.prediction, enabled=prediction))


def flight_setup(settings: CampaignSettings, base: Scenario, trajectory: str, vx: float, wz: float,
                 prediction: bool | None, start_s: float = 0.0) -> tuple[Scenario, CompanionConfig]:
    """The world and the companion's configuration of one flight; raises ValueError on a bad combination."""
    ugv = dataclasses.replace(base.world.ugv, trajectory=trajectory, v_mps=vx, w_radps=wz, start_s=start_s,
                              **{name: getattr(settings, name) for name in PATH_PARAMETERS
                                 if getattr(settings, name) is not None})
    scenario = dataclasses.replace(base, world=dataclasses.replace(base.world, ugv=ugv))
    if settings.wind_mps is not None or settings.gust_std_mps is not None:
        scenario = with_wind(scenario, settings.wind_mps, settings.wind_from_deg, settings.gust_std_mps)
    config = controller_config(settings.controller, prediction)
    if settings.speed_limits is None:
        return scenario, config
    vehicle = scenario.world.vehicle
    if settings.speed_limits == "paper":
        vmax = PAPER_VMAX_XY_MPS
        vehicle = dataclasses.replace(vehicle, vmax_xy_mps=vmax)
    else:
        if vehicle.model != "arducopter":
            raise ValueError(f"speed limits arducopter: the simulator's vehicle model is {vehicle.model!r}, "
                             "which has no WPNAV_SPEED (use the arducopter model, or --speed-limits paper)")
        vehicle = dataclasses.replace(vehicle, vmax_xy_mps=None)
        vmax = vehicle.horizontal_speed_limit_mps
    scenario = dataclasses.replace(scenario, world=dataclasses.replace(scenario.world, vehicle=vehicle))
    # The companion's command limit is the airframe's: a 2 m/s cap would keep it from following a faster deck.
    config = dataclasses.replace(config, control=dataclasses.replace(config.control, v_max_mps=vmax))
    return scenario, config


def _controller_slug(name_or_path: str) -> str:
    return Path(name_or_path).stem


_SLUG_NAMES = {"square_side_m": "side", "back_and_forth_m": "leg", "random_segment_max_s": "segment"}


def path_slug(settings: CampaignSettings) -> str:
    """What sets the flights apart beyond path and speeds, for file names: path parameters, wind, limits."""
    parts = [f"{_SLUG_NAMES[name]}{getattr(settings, name):g}" for name in PATH_PARAMETERS
             if getattr(settings, name) is not None]
    if settings.wind_mps is not None:
        parts.append(f"wind{settings.wind_mps:g}from{settings.wind_from_deg:g}")
    if settings.gust_std_mps is not None:
        parts.append(f"gust{settings.gust_std_mps:g}")
    if settings.speed_limits is not None:
        parts.append(f"{settings.speed_limits}-limits")
    return "".join(f"-{p}" for p in parts)


def lifelong_path(settings: CampaignSettings) -> tuple[str, float, float]:
    """(trajectory, vx, wz) of the life-long flight: the paper's circle at (0.5, 0.05) unless told otherwise."""
    path = settings.path or "circular"
    vx = LIFELONG_DEFAULT[0] if settings.vx is None else settings.vx
    wz = 0.0 if path == "linear" else (LIFELONG_DEFAULT[1] if settings.wz is None else settings.wz)
    return path, vx, wz


def lifelong_jobs(settings: CampaignSettings, base: Scenario, log_dir: Path | None = None,
                  keep_trace: bool = False) -> list[Job]:
    path, vx, wz = lifelong_path(settings)
    scenario, config = flight_setup(settings, base, path, vx, wz, settings.prediction)
    name = _controller_slug(settings.controller)
    where = "" if path == "circular" else f"-{path}"
    slug = (f"lifelong-{name}{where}-vx{vx:g}-wz{wz:g}{path_slug(settings)}-seed{settings.seed}"
            + _prediction_suffix(settings.prediction))
    where = "" if path == "circular" else f" {path}"
    return [Job(
        label=f"{name} lifelong{where} ({vx:g}, {wz:g}) seed {settings.seed}", slug=slug,
        scenario=scenario, config=config, cycles=CycleConfig(attempts=settings.cycles, **LIFELONG_CYCLES),
        seed=settings.seed, max_sim_s=settings.cycles * MAX_SIM_PER_ATTEMPT_S + MAX_SIM_MARGIN_S,
        log_path=str(log_dir / f"{slug}.csv") if log_dir else None, keep_trace=keep_trace,
        autopilot=settings.autopilot,
    )]


def same_start_boxes(settings: CampaignSettings) -> list[tuple[str, float, float, bool]]:
    """(trajectory, vx, wz, prediction) of each box: the paper's two paths, or the one asked for."""
    variants = (True, False) if settings.prediction is None else (settings.prediction,)
    if settings.path is None:
        paths = SAME_START_PATHS
    else:
        paths = ((settings.path, LIFELONG_DEFAULT[0], 0.0 if settings.path == "linear" else LIFELONG_DEFAULT[1]),)
    boxes = []
    for trajectory, vx, wz in paths:
        vx = vx if settings.vx is None else settings.vx
        wz = wz if settings.wz is None or trajectory == "linear" else settings.wz
        boxes.extend((trajectory, vx, wz, prediction) for prediction in variants)
    return boxes


def same_start_jobs(settings: CampaignSettings, base: Scenario, log_dir: Path | None = None,
                    keep_trace: bool = False) -> list[Job]:
    cycles = CycleConfig(**SAME_START_CYCLES)
    name = _controller_slug(settings.controller)
    jobs = []
    for trajectory, vx, wz, prediction in same_start_boxes(settings):
        # Section 4.2.1: "the UGV starts moving at the same time that the UAV takes off".
        scenario, config = flight_setup(settings, base, trajectory, vx, wz, prediction,
                                        start_s=cycles.first_takeoff_s)
        speeds = "" if settings.path is None else f"-vx{vx:g}-wz{wz:g}"
        for seed in range(settings.seed, settings.seed + settings.runs):
            pred = "w" if prediction else "wo"
            slug = f"same-start-{name}-{trajectory}{speeds}{path_slug(settings)}-{pred}-pred-seed{seed}"
            jobs.append(Job(
                label=f"{name} same-start {trajectory} {pred}/ pred seed {seed}", slug=slug,
                scenario=scenario, config=config, cycles=cycles, seed=seed,
                max_sim_s=3 * MAX_SIM_PER_ATTEMPT_S + MAX_SIM_MARGIN_S,
                log_path=str(log_dir / f"{slug}.csv") if log_dir else None,
                keep_trace=keep_trace and seed == settings.seed, autopilot=settings.autopilot,
            ))
    return jobs


def campaign_jobs(settings: CampaignSettings, base: Scenario, log_dir: Path | None = None,
                  keep_trace: bool = False) -> list[Job]:
    build = lifelong_jobs if settings.scenario == "lifelong" else same_start_jobs
    return build(settings, base, log_dir, keep_trace)


def _prediction_suffix(prediction: bool | None) -> str:
    return "" if prediction is None else ("-pred" if prediction else "-nopred")


# -- running them ---------------------------------------------------------------------------
def describe(attempt: AttemptResult) -> str:
    if attempt.success:
        return f"landed ({attempt.touchdown_error_m:.2f} m)"
    if attempt.outcome == "relocalized":
        return "re-localized"
    if attempt.outcome in (None, "aborted"):
        return attempt.outcome or "unfinished"
    if attempt.crashed:
        return "crashed"
    if attempt.surface == "ground":
        return "touched down on the ground"
    return "touchdown, but not on the deck when disarmed"


def run_job(job: Job) -> FlightResult:
    """One flight, with a progress line per attempt on stderr (top level: runs in a spawned process)."""
    if job.single_thread:
        import cv2

        cv2.setNumThreads(1)
    total = job.cycles.attempts

    def progress(attempt: AttemptResult) -> None:
        print(f"{job.label}: attempt {attempt.index}/{total}: {describe(attempt)}", file=sys.stderr, flush=True)

    result = run_flight(job.scenario, job.config, job.cycles, job.seed, job.max_sim_s, job.log_path, progress,
                        keep_trace=job.keep_trace, autopilot=job.autopilot)
    print(f"{job.label}: done: {result.successful_landings}/{len(result.attempts)} landed, "
          f"{result.relocalizations} re-localizations, {result.ground_touchdowns} ground touchdowns, "
          f"{result.crashes} crashes; {result.sim_time_s:.0f} s simulated in {result.wall_time_s:.0f} s",
          file=sys.stderr, flush=True)
    return result


def run_jobs(jobs: list[Job], processes: int = 1) -> list[FlightResult]:
    """Results in the order of the jobs; independent flights spread over `processes` processes."""
    results: list[FlightResult | None] = [None] * len(jobs)
    for i, result in iter_jobs(jobs, processes):
        results[i] = result
    return results


def _run_indexed(task: tuple[int, Job]) -> tuple[int, FlightResult]:
    return task[0], run_job(task[1])


def iter_jobs(jobs: list[Job], processes: int = 1) -> Iterator[tuple[int, FlightResult]]:
    """(index of the job, its result) as each flight ends, from `processes` processes."""
    processes = max(1, min(processes, len(jobs)))
    if processes == 1:
        for i, job in enumerate(jobs):
            yield i, run_job(job)
        return
    tasks = [(i, dataclasses.replace(job, single_thread=True)) for i, job in enumerate(jobs)]
    with multiprocessing.get_context("spawn").Pool(processes) as pool:
        yield from pool.imap_unordered(_run_indexed, tasks, chunksize=1)


# -- summaries ------------------------------------------------------------------------------
def simulator_settings(base: Scenario) -> dict:
    """The simulator settings the figures depend on."""
    w, cam = base.world, base.camera
    return {
        "physics_dt_s": PHYSICS_DT_S,
        "link_latency_s": LINK_LATENCY_S,
        "camera_rate_hz": cam.rate_hz,
        "camera_latency_s": cam.latency_s,
        "camera_noise_std": cam.noise_std,
        "vehicle_model": w.vehicle.model,
        **({"vehicle_tau_s": w.vehicle.first_order.tau_s} if w.vehicle.model == "first_order" else {}),
        "vehicle_vmax_xy_mps": w.vehicle.horizontal_speed_limit_mps,
        "ugv_slip_factor": w.ugv.slip_factor,
        "ugv_drift_std_mps": w.ugv.drift_std_mps,
        "ugv_drift_tau_s": w.ugv.drift_tau_s,
        "ekf_pos_noise_m": w.sensors.ekf_pos_noise_m,
        "ekf_vel_noise_mps": w.sensors.ekf_vel_noise_mps,
        "ekf_drift_m_per_sqrt_s": w.sensors.ekf_drift_m_per_sqrt_s,
        "rangefinder_noise_m": w.sensors.rangefinder_noise_m,
        "rangefinder_min_m": w.sensors.rangefinder_min_m,
        "rangefinder_mount_m": w.sensors.rangefinder_mount_m,
        "land_detect_s": base.autopilot.land_detect_s,
        "camera_jpeg_quality": cam.jpeg_quality,
        "attitude_noise_deg": math.degrees(w.sensors.attitude_noise_rad),
        "wind_mps": [w.wind.north_mps, w.wind.east_mps],
        "wind_gust_std_mps": w.wind.gust_std_mps,
    }


def campaign_settings_dict(settings: CampaignSettings, jobs: list[Job]) -> dict:
    """The campaign's settings, with the simulator's as its first flight has them (wind and limits applied)."""
    path, vx, wz = lifelong_path(settings) if settings.scenario == "lifelong" else (settings.path, settings.vx,
                                                                                     settings.wz)
    prediction = settings.prediction
    if prediction is None and settings.scenario == "lifelong":
        prediction = load_config(settings.controller).prediction.enabled
    out = {"scenario": settings.scenario, "path": path or "the paper's", "vx": vx, "wz": wz,
           "cycles": settings.cycles, "controller": settings.controller,
           "prediction": "both" if prediction is None else prediction,
           "seed": settings.seed, "autopilot": settings.autopilot}
    if settings.scenario == "same-start":
        out["runs"] = settings.runs
    first = jobs[0]
    ugv = first.scenario.world.ugv
    out.update({name: getattr(ugv, name) for name, owner in PATH_PARAMETERS.items() if path == owner})
    out["speed_limits"] = settings.speed_limits or "the simulator scenario's"
    out["companion_v_max_mps"] = first.config.control.v_max_mps
    out["simulator"] = settings.sim or "built-in defaults"
    out.update(simulator_settings(first.scenario))
    return out


def summarize(settings: CampaignSettings, jobs: list[Job], results: list[FlightResult]) -> dict:
    """The campaign's JSON: Table 2 for lifelong, the Figure 10 boxes for same-start."""
    if settings.scenario == "lifelong":
        out = results[0].table2()
    else:
        out = {"boxes": same_start_summary(jobs, results)}
    out["settings"] = campaign_settings_dict(settings, jobs)
    return out


def same_start_summary(jobs: list[Job], results: list[FlightResult]) -> list[dict]:
    boxes: dict[tuple, dict] = {}
    for job, result in zip(jobs, results):
        ugv = job.scenario.world.ugv
        key = (ugv.trajectory, ugv.v_mps, ugv.w_radps if ugv.trajectory != "linear" else 0.0,
               job.config.prediction.enabled)
        box = boxes.setdefault(key, {"trajectory": key[0], "vx": key[1], "wz": key[2], "prediction": key[3],
                                     "runs": []})
        attempt = result.attempts[0] if result.attempts else None
        box["runs"].append({
            "seed": job.seed,
            "mean_abs_error_x_m": result.errors.mae_x,
            "mean_abs_error_y_m": result.errors.mae_y,
            "landed": bool(attempt and attempt.success),
            "touchdown_error_m": attempt.touchdown_error_m if attempt else None,
            "relocalizations": result.relocalizations,
        })
    for box in boxes.values():
        runs = box["runs"]
        box["mean_abs_error_x_m"] = sum(r["mean_abs_error_x_m"] for r in runs) / len(runs)
        box["mean_abs_error_y_m"] = sum(r["mean_abs_error_y_m"] for r in runs) / len(runs)
        box["landings"] = sum(r["landed"] for r in runs)
    return list(boxes.values())


def machine() -> str:
    return (f"{_cpu_model()} ({host.machine()}), {multiprocessing.cpu_count()} cores, "
            f"{host.system()} {host.release()}, Python {host.python_version()}")


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return host.processor() or "unknown CPU"


# -- plots (the paper's Figures 6-13) ----------------------------------------------------------
STATE_COLOURS = {"LANDED": "#dddddd", "TAKING_OFF": "#cfe8ff", "TRACKING": "#ffffff",
                 "LANDING": "#d9f2d0", "RELOCALIZING": "#ffd6d6"}


def matplotlib_pyplot():
    """pyplot on a file-only backend, or None if matplotlib is not installed."""
    try:
        import matplotlib
    except ImportError:
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_flight(result: FlightResult, title: str, path: Path) -> None:
    """Trajectories (Figures 6, 8, 11), errors x and y (7, 9), error z with the states shaded (13)."""
    plt = matplotlib_pyplot()
    rows = result.trace
    t = [r.t for r in rows]
    fig, axes = plt.subplots(2, 2, figsize=(13, 9))
    ax = axes[0][0]
    ax.plot([r.ugv_e for r in rows], [r.ugv_n for r in rows], color="green", lw=1.0, label="UGV")
    ax.plot([r.uav_e for r in rows], [r.uav_n for r in rows], color="red", lw=0.8, label="UAV")
    ax.set(xlabel="east (m)", ylabel="north (m)", title="trajectories")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend()
    for ax, name in ((axes[0][1], "error_x"), (axes[1][0], "error_y"), (axes[1][1], "error_z")):
        _shade_states(ax, rows)
        ax.plot(t, [getattr(r, name) for r in rows], lw=0.8, color="black", label="truth")
        if name != "error_z":
            target = [getattr(r, "target_" + name) for r in rows]
            ax.plot(t, [math.nan if v is None else v for v in target], lw=0.6, color="tab:blue", alpha=0.7,
                    label="controller's error")
            ax.legend(loc="upper right")
        ax.set(xlabel="t (s)", ylabel=f"{name} (m)", title=name.replace("_", " "))
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _shade_states(ax, rows) -> None:
    start = 0
    for i in range(1, len(rows) + 1):
        if i == len(rows) or rows[i].state != rows[start].state:
            ax.axvspan(rows[start].t, rows[i - 1].t, color=STATE_COLOURS[rows[start].state], lw=0)
            start = i


def plot_boxes(boxes: list[dict], title: str, path: Path) -> None:
    """Figure 10: per-run mean |error| in x and y, one box per path and variant."""
    plt = matplotlib_pyplot()
    labels = [f"{b['trajectory']}\n{'w/' if b['prediction'] else 'w/o'} pred" for b in boxes]
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    for ax, axis in zip(axes, "xy"):
        ax.boxplot([[r[f"mean_abs_error_{axis}_m"] for r in b["runs"]] for b in boxes])
        ax.set_xticks(range(1, len(boxes) + 1), labels)
        ax.set(ylabel=f"mean |error {axis}| (m)", title=f"error {axis}")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_campaign(settings: CampaignSettings, jobs: list[Job], results: list[FlightResult], summary: dict,
                  prefix: Path) -> list[Path]:
    """The PNGs of a campaign, named prefix-*.png; returns their paths."""
    paths = []
    for job, result in zip(jobs, results):
        if result.trace:
            path = prefix.with_name(f"{prefix.name}-{job.slug}.png")
            plot_flight(result, job.label, path)
            paths.append(path)
    if settings.scenario == "same-start":
        path = prefix.with_name(f"{prefix.name}-fig10.png")
        plot_boxes(summary["boxes"], f"{settings.controller}: per-run mean errors (Figure 10)", path)
        paths.append(path)
    return paths
