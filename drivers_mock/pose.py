"""The true pose as the other mocks read it from ``sim.pose``, moved forward to the time they need it."""

from __future__ import annotations

from dataclasses import dataclass

from drivers_mock.kinematics import DiffDrive
from bus.codec import Message
from units import NS

MAX_EXTRAPOLATION_S = 0.1  # beyond this the pose is too old to move forward with any confidence


@dataclass(frozen=True)
class TruePose:
    x: float
    y: float
    yaw: float
    v: float
    omega: float
    stamp_ns: int
    sim_t_s: float = 0.0  # the plant's simulated clock at this pose (``sim_time_ns``): where the moving agents are


def pose_at(msg: Message, t_ns: int) -> TruePose:
    """A SimPose message's pose moved along its arc (constant v, omega) to wall time ``t_ns`` (at most
    ``MAX_EXTRAPOLATION_S`` ahead, never back)."""
    f = msg.fields
    dt = min(max((t_ns - msg.stamp_ns) / NS, 0.0), MAX_EXTRAPOLATION_S)
    x, y, yaw = DiffDrive.advance(f["x_m"], f["y_m"], f["yaw_rad"], f["v_mps"], f["omega_radps"], dt)
    return TruePose(x, y, yaw, f["v_mps"], f["omega_radps"], t_ns, f["sim_time_ns"] / NS + dt)
