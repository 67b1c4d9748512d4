"""DeepIPC's controllers: the two PID agents, the control policy of Algorithm 1, and Algorithm 2.

Sign conventions:

- Waypoints and route points: local frame, x right, y forward, metres.
- Steering in [-1, 1], **positive = turn left**: the lateral error is (heading angle - 90 deg) * 0.075 and the
  heading angle of an aim point on the left is above 90 deg. The MLP agent learns the recorded steering level, so
  its training data must use the same sign. The bus and the WHILL (``vehicle.whill``) take positive = right: this
  module holds the one conversion between the two (:func:`model_to_bus_steering`, :func:`bus_to_model_steering`),
  which the inference node applies to what it publishes and the data set to what was recorded.
- Throttle in [0, 1]; there is no brake (throttle 0 stops the WHILL).
- Wheel angular speeds in rad/s, positive when that wheel drives the vehicle forward. The speed PID takes their
  magnitudes, as the authors' code does (:func:`measured_speed`).

PID (gains from the authors' code): the integral term is the mean of the last 15 errors and the derivative the
difference of the last two, with no dt; the history starts as 15 zeros, so the first call's integral is e/15 and
its derivative e. The controller state persists across calls (the node calls at 4 Hz) until :meth:`reset`.

Everything here is plain Python/numpy, cheap enough to run per step.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from vehicle.whill import WHEEL_RADIUS_M

# The model steers positive = left, the bus and the WHILL positive = right: steering on the bus = this * steering
# of the model, and back.
MODEL_TO_BUS_STEERING = -1.0
BUS_TO_MODEL_STEERING = 1.0 / MODEL_TO_BUS_STEERING


def model_to_bus_steering(steering):
    """The model's steering (+ = left) as the bus and the WHILL take it (+ = right)."""
    return MODEL_TO_BUS_STEERING * steering


def bus_to_model_steering(steering):
    """A steering of the bus or the WHILL (+ = right; recorded ``control.manual``) in the model's convention
    (+ = left)."""
    return BUS_TO_MODEL_STEERING * steering


@dataclass(frozen=True)
class PIDGains:
    kp: float
    ki: float
    kd: float

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"PID gain {name} must be finite, got {getattr(self, name)}")


@dataclass(frozen=True)
class ControlConfig:
    """Constants of Algorithm 1 (paper / authors' code values)."""

    lateral: PIDGains = field(default_factory=lambda: PIDGains(0.5, 0.25, 0.15))
    longitudinal: PIDGains = field(default_factory=lambda: PIDGains(1.5, 0.25, 0.5))
    integral_window: int = 15
    lateral_error_per_deg: float = 0.075  # lateral error = (heading angle - 90) * this
    desired_speed_gain: float = 1.75  # desired speed (m/s) = gain * ||wp2 - wp1|| (waypoints are 1 s apart)
    wheel_radius_m: float = WHEEL_RADIUS_M  # vehicle.whill
    agent_threshold: float = 0.1  # Algorithm 1's minimum |command| for an agent to act

    def __post_init__(self) -> None:
        if not isinstance(self.integral_window, int) or self.integral_window < 2:
            raise ValueError(f"integral_window must be an integer >= 2, got {self.integral_window!r}")
        for name in ("lateral_error_per_deg", "desired_speed_gain", "wheel_radius_m", "agent_threshold"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ControlConfig.{name} must be a positive number, got {value!r}")


class PIDController:
    """PID with a windowed-mean integral and a last-difference derivative (no dt)."""

    def __init__(self, gains: PIDGains, window: int = 15) -> None:
        self.gains = gains
        self.window = window
        self._errors: deque[float] = deque([0.0] * window, maxlen=window)

    def reset(self) -> None:
        self._errors = deque([0.0] * self.window, maxlen=self.window)

    @property
    def history(self) -> tuple[float, ...]:
        return tuple(self._errors)

    def step(self, error: float) -> float:
        error = float(error)
        if not math.isfinite(error):
            raise ValueError(f"PID error must be finite, got {error}")
        self._errors.append(error)
        integral = sum(self._errors) / self.window
        derivative = self._errors[-1] - self._errors[-2]
        return self.gains.kp * error + self.gains.ki * integral + self.gains.kd * derivative


@dataclass(frozen=True)
class PolicyWeights:
    """The beta weights of Algorithm 1: final = beta_mlp * MLP + beta_pid * PID, per command.

    Paper names: beta_00 = mlp_steering, beta_10 = pid_steering, beta_01 = mlp_throttle, beta_11 = pid_throttle.
    The default (all 0.5) is what a model trained without working loss-weight adaptation gets."""

    mlp_steering: float = 0.5
    pid_steering: float = 0.5
    mlp_throttle: float = 0.5
    pid_throttle: float = 0.5

    def __post_init__(self) -> None:
        for name in ("mlp_steering", "pid_steering", "mlp_throttle", "pid_throttle"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"PolicyWeights.{name} must be in [0, 1], got {value!r}")
        if not math.isclose(self.mlp_steering + self.pid_steering, 1.0, abs_tol=1e-6) or not math.isclose(
                self.mlp_throttle + self.pid_throttle, 1.0, abs_tol=1e-6):
            raise ValueError(f"MLP and PID weights must sum to 1 per command, got {self}")

    @classmethod
    def from_loss_weights(cls, waypoint: float, steering: float, throttle: float) -> "PolicyWeights":
        """Betas from the converged MGN loss weights (a1 waypoints, a2 steering, a3 throttle):
        beta_pid_steer = a1/(a1+a2), beta_pid_throttle = a1/(a1+a3); the MLP betas are 1 minus those."""
        for name, value in (("waypoint", waypoint), ("steering", steering), ("throttle", throttle)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} loss weight must be a positive number, got {value!r}")
        pid_st = waypoint / (waypoint + steering)
        pid_th = waypoint / (waypoint + throttle)
        return cls(mlp_steering=1.0 - pid_st, pid_steering=pid_st, mlp_throttle=1.0 - pid_th, pid_throttle=pid_th)

    def to_dict(self) -> dict[str, float]:
        return {"mlp_steering": self.mlp_steering, "pid_steering": self.pid_steering,
                "mlp_throttle": self.mlp_throttle, "pid_throttle": self.pid_throttle}


class PolicyBranch(str, Enum):
    """Which case of Algorithm 1 produced the command."""

    BLEND = "blend"  # both agents' throttle >= threshold; steering and throttle mixed
    MLP_STEERS = "mlp_steers"  # both throttle; only the MLP's |steering| >= threshold -> MLP steering, mixed throttle
    PID_STEERS = "pid_steers"  # both throttle; only the PID's |steering| >= threshold -> PID steering, mixed throttle
    MLP_ONLY = "mlp_only"  # only the MLP's throttle >= threshold: the MLP drives
    PID_ONLY = "pid_only"  # only the PID's throttle >= threshold: the PID drives
    STOP = "stop"  # neither: steering 0, throttle 0


def _check_waypoints(waypoints) -> np.ndarray:
    wp = np.asarray(waypoints, dtype=np.float64)
    if wp.ndim != 2 or wp.shape[1] != 2 or wp.shape[0] < 2:
        raise ValueError(f"waypoints must be an (N >= 2, 2) array of local (x, y) metres, got shape {wp.shape}")
    if not np.all(np.isfinite(wp)):
        raise ValueError(f"waypoints contain NaN or inf: {wp.tolist()}")
    return wp


def _check_wheels(wheel_speeds) -> np.ndarray:
    ws = np.asarray(wheel_speeds, dtype=np.float64)
    if ws.shape != (2,) or not np.all(np.isfinite(ws)):
        raise ValueError(f"wheel_speeds must be 2 finite values (left, right) in rad/s, got {wheel_speeds!r}")
    return ws


def aim_point(waypoints) -> np.ndarray:
    """Midpoint of the first two waypoints."""
    wp = _check_waypoints(waypoints)
    return (wp[0] + wp[1]) / 2.0


def heading_angle_deg(aim) -> float:
    """Angle of the aim point from the +x (right) axis, clipped to [0, 180] degrees; 90 = straight ahead."""
    return math.degrees(min(max(math.atan2(float(aim[1]), float(aim[0])), 0.0), math.pi))


def desired_speed(waypoints, gain: float = 1.75) -> float:
    """gain * ||wp2 - wp1|| in m/s (waypoints are 1 s apart)."""
    wp = _check_waypoints(waypoints)
    return gain * float(np.linalg.norm(wp[1] - wp[0]))


def measured_speed(wheel_speeds, wheel_radius_m: float = WHEEL_RADIUS_M) -> float:
    """Mean of the two wheels' absolute angular speeds times the wheel radius, m/s (never negative).

    The authors' data loader stores |left| and |right| (xr14/data.py: ``np.abs(meta_current[
    'whill_LR_wheel_angular_velo'][0])``, "LR speeds made all positive") and their controller averages what it is
    given (xr14/model.py ``mlp_pid_control``: ``np.mean(angular_velo) * wheel_radius``), so a wheel turning
    backwards in a tight turn still counts as speed; the model's own wheel-speed input is |.| too
    (``deepipc.model.WaypointDecoder``)."""
    ws = _check_wheels(wheel_speeds)
    return float(np.abs(ws).mean()) * wheel_radius_m


def combine_agents(mlp_steering: float, mlp_throttle: float, pid_steering: float, pid_throttle: float,
                   weights: PolicyWeights = PolicyWeights(),
                   threshold: float = 0.1) -> tuple[float, float, PolicyBranch]:
    """The decision part of Algorithm 1 on already-clipped agent commands -> (steering, throttle, branch).

    The paper's pseudo-code writes the two steering cases as two separate ``if``s, which read literally would let
    the final ``else`` overwrite the MLP-only case with the mix; we implement the stated intent (one agent takes the
    steering when only it is confident, otherwise the mix), as REFERENCE.md describes it."""
    values = (mlp_steering, mlp_throttle, pid_steering, pid_throttle)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"agent commands must be finite, got {values}")
    mlp_moves, pid_moves = mlp_throttle >= threshold, pid_throttle >= threshold
    if mlp_moves and pid_moves:
        mlp_turns, pid_turns = abs(mlp_steering) >= threshold, abs(pid_steering) >= threshold
        if mlp_turns and not pid_turns:
            steering, branch = mlp_steering, PolicyBranch.MLP_STEERS
        elif pid_turns and not mlp_turns:
            steering, branch = pid_steering, PolicyBranch.PID_STEERS
        else:
            steering = weights.mlp_steering * mlp_steering + weights.pid_steering * pid_steering
            branch = PolicyBranch.BLEND
        throttle = weights.mlp_throttle * mlp_throttle + weights.pid_throttle * pid_throttle
    elif mlp_moves:
        steering, throttle, branch = mlp_steering, mlp_throttle, PolicyBranch.MLP_ONLY
    elif pid_moves:
        steering, throttle, branch = pid_steering, pid_throttle, PolicyBranch.PID_ONLY
    else:
        steering, throttle, branch = 0.0, 0.0, PolicyBranch.STOP
    return float(np.clip(steering, -1.0, 1.0)), float(np.clip(throttle, 0.0, 1.0)), branch


@dataclass(frozen=True)
class ControlDecision:
    """One step of Algorithm 1, with the intermediate quantities for logging."""

    steering: float
    throttle: float
    branch: PolicyBranch
    mlp_steering: float
    mlp_throttle: float
    pid_steering: float
    pid_throttle: float
    aim_point: tuple[float, float]
    heading_deg: float
    lateral_error: float
    desired_speed_mps: float
    measured_speed_mps: float


@dataclass(frozen=True)
class PIDAgentsStep:
    """What the two PID agents make of one step's waypoints and wheel speeds (the names of the decisions' fields)."""

    pid_steering: float  # [-1, 1]
    pid_throttle: float  # [0, 1]
    aim_point: tuple[float, float]
    heading_deg: float
    lateral_error: float
    desired_speed_mps: float
    measured_speed_mps: float


class PIDAgents:
    """The two PID agents on the waypoints: lateral (the aim point's heading -> steering) and longitudinal (desired
    minus measured speed -> throttle). DeepIPC's controller and the AIM-MT baseline's (PID only) are both built on
    it, so the baseline drives with DeepIPC's very gains, windows and clipping.

    Stateful (the PIDs' histories); call :meth:`reset` when the vehicle stops being driven by this controller or an
    input source is swapped."""

    def __init__(self, config: ControlConfig | None = None) -> None:
        self.config = config or ControlConfig()
        self.lateral_pid = PIDController(self.config.lateral, self.config.integral_window)
        self.longitudinal_pid = PIDController(self.config.longitudinal, self.config.integral_window)

    def reset(self) -> None:
        self.lateral_pid.reset()
        self.longitudinal_pid.reset()

    def pid_step(self, waypoints, wheel_speeds) -> PIDAgentsStep:
        cfg = self.config
        aim = aim_point(waypoints)
        heading = heading_angle_deg(aim)
        lateral_error = (heading - 90.0) * cfg.lateral_error_per_deg
        pid_st = float(np.clip(self.lateral_pid.step(lateral_error), -1.0, 1.0))
        target_speed = desired_speed(waypoints, cfg.desired_speed_gain)
        speed = measured_speed(wheel_speeds, cfg.wheel_radius_m)
        pid_th = float(np.clip(self.longitudinal_pid.step(target_speed - speed), 0.0, 1.0))
        return PIDAgentsStep(pid_steering=pid_st, pid_throttle=pid_th, aim_point=(float(aim[0]), float(aim[1])),
                             heading_deg=heading, lateral_error=lateral_error, desired_speed_mps=target_speed,
                             measured_speed_mps=speed)


class DeepIPCController(PIDAgents):
    """Algorithm 1: two PID agents on the waypoints plus the MLP agent's commands -> final steering and throttle.

    Stateful (the PIDs' histories); call :meth:`reset` when the vehicle stops being driven by this controller or an
    input source is swapped."""

    def __init__(self, config: ControlConfig | None = None, weights: PolicyWeights | None = None) -> None:
        super().__init__(config)
        self.weights = weights or PolicyWeights()

    def step(self, waypoints, mlp_steering: float, mlp_throttle: float, wheel_speeds) -> ControlDecision:
        """``waypoints`` (N >= 2, 2) local metres; MLP commands (clipped to [-1, 1] / [0, 1] here); wheel speeds
        (left, right) rad/s."""
        cfg = self.config
        wp = _check_waypoints(waypoints)
        ws = _check_wheels(wheel_speeds)
        if not (math.isfinite(mlp_steering) and math.isfinite(mlp_throttle)):
            raise ValueError(f"MLP commands must be finite, got steering={mlp_steering}, throttle={mlp_throttle}")
        mlp_st = float(np.clip(mlp_steering, -1.0, 1.0))
        mlp_th = float(np.clip(mlp_throttle, 0.0, 1.0))
        pid = self.pid_step(wp, ws)
        steering, throttle, branch = combine_agents(mlp_st, mlp_th, pid.pid_steering, pid.pid_throttle,
                                                    self.weights, cfg.agent_threshold)
        return ControlDecision(steering=steering, throttle=throttle, branch=branch, mlp_steering=mlp_st,
                               mlp_throttle=mlp_th, **vars(pid))


class RouteCommand(str, Enum):
    LEFT = "left"
    STRAIGHT = "straight"
    RIGHT = "right"


def route_command(route_points, near_m: float = 4.0, far_m: float = 8.0) -> RouteCommand:
    """Algorithm 2 (the high-level command for the Huang et al. baseline) from the two local route points:
    rp1.x <= -4 m or rp2.x <= -8 m: left; rp1.x >= 4 m or rp2.x >= 8 m: right; otherwise straight.
    Left is tested first, as in the paper."""
    rp = np.asarray(route_points, dtype=np.float64)
    if rp.shape != (2, 2) or not np.all(np.isfinite(rp)):
        raise ValueError(f"route_points must be a finite (2, 2) array of local (x, y) metres, got {route_points!r}")
    x1, x2 = rp[0, 0], rp[1, 0]
    if x1 <= -near_m or x2 <= -far_m:
        return RouteCommand.LEFT
    if x1 >= near_m or x2 >= far_m:
        return RouteCommand.RIGHT
    return RouteCommand.STRAIGHT
