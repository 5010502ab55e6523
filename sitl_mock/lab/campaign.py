"""Campaigns: the paper's simulated experiments, flown in lockstep (section 4.2).

* `lifelong` (section 4.2.3, Table 2): one flight on a circular UGV path at
  (vx, wz); `cycles` attempts, the land signal 10 s after each takeoff, 1 s of
  rest on the deck between landings.
* `same-start` (sections 4.2.1-4.2.2, Figure 10): the system re-launched for
  every try: one attempt per flight, the land signal 30 s after tracking
  starts, the UGV starting when the UAV takes off; a linear (0.5 m/s) and a
  circular (0.5 m/s, 0.05 rad/s) path, `runs` flights per box (seeds seed ..
  seed + runs - 1), with and without prediction.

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

from companion.config import CompanionConfig, load_config
from companion.core.cycle_mission import CycleConfig
from sitl_mock.lab.harness import LINK_LATENCY_S, PHYSICS_DT_S, AttemptResult, FlightResult, run_flight
from sitl_mock.sim.scenario import Scenario

SCENARIOS = ("lifelong", "same-start")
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

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario: {self.scenario!r} is not one of {', '.join(SCENARIOS)}")
        if self.cycles < 1 or self.runs < 1:
            raise ValueError("cycles and runs must be >= 1")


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


def _with_ugv(scenario: Scenario, **changes) -> Scenario:
    ugv = dataclasses.replace(scenario.world.ugv, **changes)
    return dataclasses.replace(scenario, world=dataclasses.replace(scenario.world, ugv=ugv))


def _controller_slug(name_or_path: str) -> str:
    return Path(name_or_path).stem


def lifelong_speeds(settings: CampaignSettings) -> tuple[float, float]:
    return (LIFELONG_DEFAULT[0] if settings.vx is None else settings.vx,
            LIFELONG_DEFAULT[1] if settings.wz is None else settings.wz)


def lifelong_jobs(settings: CampaignSettings, base: Scenario, log_dir: Path | None = None,
                  keep_trace: bool = False) -> list[Job]:
    vx, wz = lifelong_speeds(settings)
    config = controller_config(settings.controller, settings.prediction)
    name = _controller_slug(settings.controller)
    slug = f"lifelong-{name}-vx{vx:g}-wz{wz:g}-seed{settings.seed}" + _prediction_suffix(settings.prediction)
    return [Job(
        label=f"{name} lifelong ({vx:g}, {wz:g}) seed {settings.seed}", slug=slug,
        scenario=_with_ugv(base, trajectory="circular", v_mps=vx, w_radps=wz),
        config=config, cycles=CycleConfig(attempts=settings.cycles, **LIFELONG_CYCLES), seed=settings.seed,
        max_sim_s=settings.cycles * MAX_SIM_PER_ATTEMPT_S + MAX_SIM_MARGIN_S,
        log_path=str(log_dir / f"{slug}.csv") if log_dir else None, keep_trace=keep_trace,
        autopilot=settings.autopilot,
    )]


def same_start_boxes(settings: CampaignSettings) -> list[tuple[str, float, float, bool]]:
    """(trajectory, vx, wz, prediction) of each box."""
    variants = (True, False) if settings.prediction is None else (settings.prediction,)
    boxes = []
    for trajectory, vx, wz in SAME_START_PATHS:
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
        config = controller_config(settings.controller, prediction)
        # Section 4.2.1: "the UGV starts moving at the same time that the UAV takes off".
        scenario = _with_ugv(base, trajectory=trajectory, v_mps=vx, w_radps=wz, start_s=cycles.first_takeoff_s)
        for seed in range(settings.seed, settings.seed + settings.runs):
            pred = "w" if prediction else "wo"
            slug = f"same-start-{name}-{trajectory}-{pred}-pred-seed{seed}"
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
    processes = max(1, min(processes, len(jobs)))
    if processes == 1:
        return [run_job(job) for job in jobs]
    jobs = [dataclasses.replace(job, single_thread=True) for job in jobs]
    with multiprocessing.get_context("spawn").Pool(processes) as pool:
        return pool.map(run_job, jobs, chunksize=1)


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


def campaign_settings_dict(settings: CampaignSettings, base: Scenario) -> dict:
    vx, wz = lifelong_speeds(settings) if settings.scenario == "lifelong" else (settings.vx, settings.wz)
    prediction = settings.prediction
    if prediction is None and settings.scenario == "lifelong":
        prediction = load_config(settings.controller).prediction.enabled
    out = {"scenario": settings.scenario, "vx": vx, "wz": wz, "cycles": settings.cycles,
           "controller": settings.controller, "prediction": "both" if prediction is None else prediction,
           "seed": settings.seed, "autopilot": settings.autopilot}
    if settings.scenario == "same-start":
        out["runs"] = settings.runs
    out["simulator"] = settings.sim or "built-in defaults"
    out.update(simulator_settings(base))
    return out


def summarize(settings: CampaignSettings, base: Scenario, jobs: list[Job], results: list[FlightResult]) -> dict:
    """The campaign's JSON: Table 2 for lifelong, the Figure 10 boxes for same-start."""
    if settings.scenario == "lifelong":
        out = results[0].table2()
    else:
        out = {"boxes": same_start_summary(jobs, results)}
    out["settings"] = campaign_settings_dict(settings, base)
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
