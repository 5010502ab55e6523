"""Where the platform is and will be: a Kalman filter in the world frame (section 3.3.2).

State [x, y, vx, vy] in local NED (north, east): constant velocity, as the
paper. A turning deck accelerates, which a constant-velocity model lags; the
`constant_acceleration` model adds [ax, ay] (driven by white jerk), so that
the velocity can be predicted to the time a command takes effect. A ground
vehicle's acceleration does not last (the UGV's speed-ups and turns end within
seconds), and a constant acceleration extrapolated over a deck unseen for long
runs away quadratically: `acceleration_tau_s` makes it Singer's model instead
(the acceleration decays with that time constant, Singer 1970), which tends to
constant velocity when the deck is not seen. The paper's settings: time
step 0.1 s, path time 0.1 s (so the path holds the current position and one
prediction 0.1 s ahead), Q = 2 I and R = 2 I (eq. 10). The filter runs on
the real time between measurements. Optional robustness (default config):
a principled process noise (filterpy's discrete white-noise model, scaled by
the time step), gating of outliers by their Mahalanobis distance, a reset
when the platform is re-acquired after a loss, and a shift of the estimate
when the world frame itself jumps (the EKF's local position steps when it
follows a GPS glitch or resets: the platform has not moved, only the frame it
is measured in; without the shift the controller would chase the old frame's
position, and the gate would refuse every new measurement).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Q_MODELS = ("constant", "white_noise")
MOTION_MODELS = ("constant_velocity", "constant_acceleration")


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
    motion_model: str = "constant_velocity"   # paper; constant_acceleration: q is then the jerk's variance
    initial_acceleration_var: float = 0.25
    acceleration_tau_s: float = math.inf  # constant_acceleration: the acceleration's time constant (Singer's
                                          # model; the process noise stays the white jerk's); inf: constant
    frame_jump_m: float = 0.0           # a local-position step beyond this moves the estimate with it; 0: never (paper)
    ride_deck: bool = False             # on the deck, the UAV's own position (at its touchdown offset) is the
                                        # deck's: the estimate keeps the deck's motion for the takeoff (not the paper)
    gate_reset_s: float = 0.0           # every measurement gated out for this long: the estimate has lost the deck
                                        # (it no longer gates the deck out but keeps itself out): re-initialise
                                        # at the measurement; 0: never

    def __post_init__(self) -> None:
        if self.motion_model not in MOTION_MODELS:
            raise ValueError(f"motion_model: {self.motion_model!r} is not one of {', '.join(MOTION_MODELS)}")
        if self.motion_model == "constant_acceleration" and self.q_model != "white_noise":
            raise ValueError("motion_model constant_acceleration needs q_model white_noise (q: the jerk's variance)")
        if self.q_model not in Q_MODELS:
            raise ValueError(f"q_model: {self.q_model!r} is not one of {', '.join(Q_MODELS)}")
        if not self.gate_reset_s >= 0:
            raise ValueError(f"gate_reset_s: must be >= 0 (0: never), got {self.gate_reset_s!r}")
        if not self.acceleration_tau_s > 0:
            raise ValueError(f"acceleration_tau_s: must be > 0 (inf: a constant acceleration), got "
                             f"{self.acceleration_tau_s!r}")
        if not (self.r > 0 and self.q >= 0):
            raise ValueError(f"r must be > 0 (the measurement's variance) and q >= 0, got r={self.r!r}, q={self.q!r}")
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
    a_world: tuple[float, float] = (0.0, 0.0)   # acceleration (constant_acceleration; else 0)
    a_tau_s: float = math.inf                   # the acceleration's time constant (PredictionConfig)

    def velocity_after(self, lead_s: float) -> tuple[float, float]:
        """The velocity lead_s after t, as the motion model predicts it."""
        gain = _acceleration_reach(lead_s, self.a_tau_s)[1]
        return self.v_world[0] + gain * self.a_world[0], self.v_world[1] + gain * self.a_world[1]


def _F(dt: float, order: int = 2, tau_s: float = math.inf) -> np.ndarray:
    """Transition over dt of the state [x, y, vx, vy(, ax, ay)]: order 2 (constant velocity) or 3, with the
    acceleration constant (tau_s inf) or decaying with time constant tau_s (Singer's model)."""
    reach_p, reach_v, keep = _acceleration_reach(dt, tau_s)
    per_axis = ((1.0, dt, reach_p), (0.0, 1.0, reach_v), (0.0, 0.0, keep))
    return _per_axis_to_state([row[:order] for row in per_axis[:order]])


def _acceleration_reach(dt: float, tau_s: float) -> tuple[float, float, float]:
    """What an acceleration a adds over dt, per unit a: to the position, to the velocity, and what is left of it."""
    if math.isinf(tau_s):
        return 0.5 * dt * dt, dt, 1.0
    gone = -math.expm1(-dt / tau_s)                        # 1 - e^(-dt / tau), exact for small dt / tau
    return tau_s * (dt - tau_s * gone), tau_s * gone, 1.0 - gone


def _per_axis_to_state(per_axis) -> np.ndarray:
    """The order x order matrix of one axis [p, v(, a)] for both axes of the interleaved state
    [x, y, vx, vy, ...] (np.kron(per_axis, np.eye(2)), built directly: this runs at the frame rate)."""
    m = np.asarray(per_axis, dtype=float)
    out = np.zeros((2 * len(m), 2 * len(m)))
    out[0::2, 0::2] = m
    out[1::2, 1::2] = m
    return out


def white_noise_Q(order: int, dt: float, var: float) -> np.ndarray:
    """One axis's process noise of the discrete white-noise model over dt (Bar-Shalom, Estimation with
    Applications to Tracking and Navigation, 2001, p. 274; filterpy's Q_discrete_white_noise): piecewise
    constant white acceleration (order 2, [p, v]) or jerk (order 3, [p, v, a]) of variance var."""
    if order == 2:
        q = [[.25 * dt**4, .5 * dt**3],
             [.5 * dt**3, dt**2]]
    elif order == 3:
        q = [[.25 * dt**4, .5 * dt**3, .5 * dt**2],
             [.5 * dt**3, dt**2, dt],
             [.5 * dt**2, dt, 1.0]]
    else:
        raise ValueError(f"order must be 2 or 3, got {order}")
    return np.array(q) * var


class _Kalman:
    """A linear Kalman filter whose measurement is the state's first two components (the position), with
    filterpy's equations (the Joseph form of the covariance update) written out for this one case: with filterpy's
    general KalmanFilter a frame's update and estimate took 63 us here, with this 25 us."""

    __slots__ = ("x", "P", "R")

    def __init__(self, x: np.ndarray, P: np.ndarray, r: float):
        self.x, self.P, self.R = x, P, r * np.eye(2)

    def predict(self, F: np.ndarray, Q: np.ndarray) -> None:
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + Q

    def innovation(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The measurement's residual and its covariance."""
        return z - self.x[:2], self.P[:2, :2] + self.R

    def update(self, z: np.ndarray) -> None:
        y, S = self.innovation(z)
        K = self.P[:, :2] @ _inverse_2x2(S)
        I_KH = np.eye(len(self.x))
        I_KH[:, :2] -= K
        self.x = self.x + K @ y
        self.P = I_KH @ self.P @ I_KH.T + K @ self.R @ K.T


def _inverse_2x2(m: np.ndarray) -> np.ndarray:
    """The inverse of a 2 x 2 matrix in closed form (np.linalg's per-call cost is several times the arithmetic)."""
    (a, b), (c, d) = m.tolist()
    det = a * d - b * c
    return np.array(((d / det, -b / det), (-c / det, a / det)))


class PlatformPredictor:
    """Kalman filter over the platform's world position; time comes in with each call."""

    def __init__(self, config: PredictionConfig):
        self.config = config
        self.kf: _Kalman | None = None
        self.t_last: float | None = None
        self.rejected = 0
        self.gate_resets = 0                 # re-initialisations after gate_reset_s of rejections
        self._rejected_since: float | None = None
        self._order = 3 if config.motion_model == "constant_acceleration" else 2
        steps = int(round(config.path_time_s / config.time_step_s))
        self._tau_s = config.acceleration_tau_s
        self._path_F = tuple(_F(k * config.time_step_s, self._order, self._tau_s) for k in range(steps + 1))
        self._step: tuple[float | None, np.ndarray | None, np.ndarray | None] = (None, None, None)   # dt, F, Q

    def reset(self) -> None:
        self.kf, self.t_last, self._rejected_since = None, None, None

    def shift(self, d_north_m: float, d_east_m: float) -> None:
        """The world frame moved by (d_north, d_east): the estimate moves with it."""
        if self.kf is not None:
            self.kf.x[:2] += (d_north_m, d_east_m)

    def _Q(self, dt: float) -> np.ndarray:
        c = self.config
        if c.q_model == "constant":
            return c.q * np.eye(2 * self._order)
        # Per axis [pos, vel(, acc)], interleaved over the axes as the state is: x, y, vx, vy, ...
        return _per_axis_to_state(white_noise_Q(self._order, dt, c.q))

    def update(self, t: float, p_world_xy: tuple[float, float]) -> bool:
        """Fuse one measurement of the platform's (north, east); False if it was gated out."""
        c = self.config
        if self.kf is not None and c.reset_after_s > 0 and t - self.t_last > c.reset_after_s:
            self.reset()
        if self.kf is None:
            n = 2 * self._order
            x = np.zeros(n)
            x[:2] = p_world_xy
            P = np.diag([c.r, c.r, c.initial_velocity_var, c.initial_velocity_var,
                         c.initial_acceleration_var, c.initial_acceleration_var][:n])
            self.kf, self.t_last = _Kalman(x, P, c.r), t
            return True
        dt = max(t - self.t_last, 1e-3)
        kf = self.kf
        if self._step[0] != dt:                 # the frames' interval repeats: built once for it
            self._step = (dt, _F(dt, self._order, self._tau_s), self._Q(dt))
        kf.predict(*self._step[1:])
        self.t_last = t
        z = np.array(p_world_xy, dtype=float)
        if c.gate_sigma > 0:
            y, S = kf.innovation(z)
            if float(y @ _inverse_2x2(S) @ y) > c.gate_sigma ** 2:
                self.rejected += 1
                self._rejected_since = t if self._rejected_since is None else self._rejected_since
                if not (c.gate_reset_s > 0 and t - self._rejected_since >= c.gate_reset_s):
                    return False
                # Locked out: the estimate ran away (a bad first velocity after a re-acquisition, a deck that
                # sped up unseen) and its own gate keeps the deck's measurements out.
                self.gate_resets += 1
                self.reset()
                return self.update(t, p_world_xy)
        self._rejected_since = None
        kf.update(z)
        return True

    def estimate(self, t: float) -> PlatformEstimate | None:
        """The estimate propagated to time t (no update), with the predicted path."""
        if self.kf is None:
            return None
        c = self.config
        ahead = t - self.t_last
        x = self.kf.x if ahead <= 0.0 else _F(ahead, self._order, self._tau_s) @ self.kf.x
        path = tuple((float(p[0]), float(p[1])) for p in (F @ x for F in self._path_F))
        a = (float(x[4]), float(x[5])) if self._order == 3 else (0.0, 0.0)
        return PlatformEstimate(t, (float(x[0]), float(x[1])), (float(x[2]), float(x[3])), path, path[c.target_index], a,
                                self._tau_s)
