"""Where the platform is and will be: a constant-velocity Kalman filter in the world frame (section 3.3.2).

State [x, y, vx, vy] in local NED (north, east). The paper's settings: time
step 0.1 s, path time 0.1 s (so the path holds the current position and one
prediction 0.1 s ahead), Q = 2 I and R = 2 I (eq. 10). The filter runs on
the real time between measurements. Optional robustness (default config):
a principled process noise (filterpy's discrete white-noise model, scaled by
the time step), gating of outliers by their Mahalanobis distance, and a reset
when the platform is re-acquired after a loss.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

Q_MODELS = ("constant", "white_noise")


@dataclass(frozen=True)
class PredictionConfig:
    enabled: bool = True
    time_step_s: float = 0.1            # paper: 0.1 s
    path_time_s: float = 0.1            # paper: 0.1 s -> path of 2 points
    target_index: int = 1               # which path point the controller chases (paper: 1)
    q_model: str = "constant"           # "constant": Q = q I per step (paper); "white_noise": filterpy's
    q: float = 2.0                      # paper: Q = 2 I; for white_noise, the acceleration variance (m^2/s^4)
    r: float = 2.0                      # paper: R = 2 I (m^2)
    initial_velocity_var: float = 1.0
    gate_sigma: float = 0.0             # reject a measurement this many sigmas away; 0 disables (paper)
    reset_after_s: float = 0.0          # re-initialise when no measurement for this long; 0: never (paper)

    def __post_init__(self) -> None:
        if self.q_model not in Q_MODELS:
            raise ValueError(f"q_model: {self.q_model!r} is not one of {', '.join(Q_MODELS)}")
        if self.time_step_s <= 0 or self.path_time_s < 0:
            raise ValueError("time_step_s must be > 0 and path_time_s >= 0")
        if not 0 <= self.target_index <= round(self.path_time_s / self.time_step_s):
            raise ValueError(f"target_index: {self.target_index} is outside the path "
                             f"(0..{round(self.path_time_s / self.time_step_s)})")


@dataclass(frozen=True)
class PlatformEstimate:
    t: float
    p_world: tuple[float, float]          # current position (north, east)
    v_world: tuple[float, float]          # velocity
    path_world: tuple[tuple[float, float], ...]   # path[k] = position k * time_step ahead
    target_world: tuple[float, float]     # the path point the controller chases


def _F(dt: float) -> np.ndarray:
    return np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)


class PlatformPredictor:
    """Kalman filter over the platform's world position; time comes in with each call."""

    def __init__(self, config: PredictionConfig):
        self.config = config
        self.kf: KalmanFilter | None = None
        self.t_last: float | None = None
        self.rejected = 0

    def reset(self) -> None:
        self.kf, self.t_last = None, None

    def _Q(self, dt: float) -> np.ndarray:
        c = self.config
        if c.q_model == "constant":
            return c.q * np.eye(4)
        q1 = Q_discrete_white_noise(dim=2, dt=dt, var=c.q)       # per axis: [pos, vel]
        Q = np.zeros((4, 4))
        Q[np.ix_([0, 2], [0, 2])] = q1
        Q[np.ix_([1, 3], [1, 3])] = q1
        return Q

    def update(self, t: float, p_world_xy: tuple[float, float]) -> bool:
        """Fuse one measurement of the platform's (north, east); False if it was gated out."""
        c = self.config
        if self.kf is not None and c.reset_after_s > 0 and t - self.t_last > c.reset_after_s:
            self.reset()
        if self.kf is None:
            kf = KalmanFilter(dim_x=4, dim_z=2)
            kf.x = np.array([p_world_xy[0], p_world_xy[1], 0.0, 0.0])
            kf.P = np.diag([c.r, c.r, c.initial_velocity_var, c.initial_velocity_var])
            kf.H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
            kf.R = c.r * np.eye(2)
            self.kf, self.t_last = kf, t
            return True
        dt = max(t - self.t_last, 1e-3)
        kf = self.kf
        kf.F, kf.Q = _F(dt), self._Q(dt)
        kf.predict()
        self.t_last = t
        z = np.array(p_world_xy, dtype=float)
        if c.gate_sigma > 0:
            y = z - kf.H @ kf.x
            S = kf.H @ kf.P @ kf.H.T + kf.R
            if float(y @ np.linalg.solve(S, y)) > c.gate_sigma ** 2:
                self.rejected += 1
                return False
        kf.update(z)
        return True

    def estimate(self, t: float) -> PlatformEstimate | None:
        """The estimate propagated to time t (no update), with the predicted path."""
        if self.kf is None:
            return None
        c = self.config
        x = _F(max(t - self.t_last, 0.0)) @ self.kf.x
        steps = int(round(c.path_time_s / c.time_step_s))
        path = tuple((x[0] + k * c.time_step_s * x[2], x[1] + k * c.time_step_s * x[3]) for k in range(steps + 1))
        return PlatformEstimate(t, (x[0], x[1]), (x[2], x[3]), path, path[c.target_index])
