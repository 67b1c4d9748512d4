"""PID agents, Algorithm 1 (every branch) and Algorithm 2 (every branch)."""

from __future__ import annotations

import math

import pytest

from deepipc.control import (
    ControlConfig,
    DeepIPCController,
    PIDController,
    PIDGains,
    PolicyBranch,
    PolicyWeights,
    RouteCommand,
    aim_point,
    combine_agents,
    desired_speed,
    heading_angle_deg,
    measured_speed,
    route_command,
)

LATERAL = PIDGains(0.5, 0.25, 0.15)


def test_pid_hand_computed_sequence():
    pid = PIDController(LATERAL, window=15)
    # e=1: P 0.5, I 0.25 * 1/15, D 0.15 * (1 - 0)
    assert pid.step(1.0) == pytest.approx(0.5 + 0.25 / 15 + 0.15)
    # e=2: P 1.0, I 0.25 * 3/15, D 0.15 * (2 - 1)
    assert pid.step(2.0) == pytest.approx(1.0 + 0.25 * 3 / 15 + 0.15)
    # e=-1: P -0.5, I 0.25 * 2/15, D 0.15 * (-1 - 2)
    assert pid.step(-1.0) == pytest.approx(-0.5 + 0.25 * 2 / 15 - 0.45)


def test_pid_integral_is_a_window_of_15():
    pid = PIDController(PIDGains(0.0, 1.0, 0.0), window=15)
    for _ in range(15):
        pid.step(10.0)  # fills the window
    assert pid.step(1.0) == pytest.approx((14 * 10.0 + 1.0) / 15)  # the oldest 10 fell out
    for _ in range(14):
        last = pid.step(1.0)
    assert last == pytest.approx(1.0)


def test_pid_reset_clears_history():
    pid = PIDController(LATERAL)
    first = pid.step(0.7)
    pid.step(-3.0)
    pid.reset()
    assert pid.history == (0.0,) * 15
    assert pid.step(0.7) == pytest.approx(first)


def test_pid_rejects_nan():
    with pytest.raises(ValueError, match="finite"):
        PIDController(LATERAL).step(float("nan"))


def test_aim_point_heading_and_speeds():
    assert tuple(aim_point([[0.0, 1.0], [1.0, 3.0], [9.0, 9.0]])) == (0.5, 2.0)
    assert heading_angle_deg((0.0, 1.0)) == pytest.approx(90.0)
    assert heading_angle_deg((1.0, 1.0)) == pytest.approx(45.0)
    assert heading_angle_deg((-1.0, 1.0)) == pytest.approx(135.0)
    assert heading_angle_deg((1.0, -1.0)) == 0.0  # behind: clipped to [0, 180]
    assert heading_angle_deg((-1.0, -0.001)) == 0.0  # behind-left also clips to 0 (the paper's clip)
    assert desired_speed([[0.0, 1.0], [0.0, 2.5]]) == pytest.approx(1.75 * 1.5)
    assert measured_speed([4.0, 6.0]) == pytest.approx(5.0 * 0.15)
    # Magnitudes, as the authors' data loader gives their controller: a wheel turning backwards still adds speed.
    assert measured_speed([6.0, -2.0]) == pytest.approx(4.0 * 0.15)
    assert measured_speed([-4.0, -6.0]) == pytest.approx(5.0 * 0.15)


def test_policy_weights_from_loss_weights():
    w = PolicyWeights.from_loss_weights(waypoint=2.0, steering=1.0, throttle=3.0)
    assert w.pid_steering == pytest.approx(2 / 3)
    assert w.mlp_steering == pytest.approx(1 / 3)  # the paper's beta_00 = a2 / (a2 + a1)
    assert w.pid_throttle == pytest.approx(2 / 5)
    assert w.mlp_throttle == pytest.approx(3 / 5)  # beta_01 = a3 / (a3 + a1)
    with pytest.raises(ValueError, match="sum to 1"):
        PolicyWeights(0.3, 0.3, 0.5, 0.5)
    with pytest.raises(ValueError, match="positive"):
        PolicyWeights.from_loss_weights(0.0, 1.0, 1.0)


W = PolicyWeights(mlp_steering=0.2, pid_steering=0.8, mlp_throttle=0.7, pid_throttle=0.3)


@pytest.mark.parametrize("mlp_st, mlp_th, pid_st, pid_th, expected", [
    # both agents throttle >= 0.1: steering by whichever alone turns, else the mix; throttle always mixed
    (0.5, 0.6, 0.05, 0.4, (0.5, 0.7 * 0.6 + 0.3 * 0.4, PolicyBranch.MLP_STEERS)),
    (-0.05, 0.6, -0.5, 0.4, (-0.5, 0.7 * 0.6 + 0.3 * 0.4, PolicyBranch.PID_STEERS)),
    (0.5, 0.6, -0.3, 0.4, (0.2 * 0.5 + 0.8 * -0.3, 0.7 * 0.6 + 0.3 * 0.4, PolicyBranch.BLEND)),
    (0.05, 0.6, -0.02, 0.4, (0.2 * 0.05 + 0.8 * -0.02, 0.7 * 0.6 + 0.3 * 0.4, PolicyBranch.BLEND)),
    (0.1, 0.1, 0.0, 0.1, (0.1, 0.1, PolicyBranch.MLP_STEERS)),  # 0.1 itself counts (>=)
    # only one agent throttles: it drives alone
    (0.5, 0.6, -0.9, 0.05, (0.5, 0.6, PolicyBranch.MLP_ONLY)),
    (0.5, 0.05, -0.9, 0.8, (-0.9, 0.8, PolicyBranch.PID_ONLY)),
    # neither: stop
    (0.5, 0.09, -0.9, 0.0, (0.0, 0.0, PolicyBranch.STOP)),
])
def test_algorithm_1_every_branch(mlp_st, mlp_th, pid_st, pid_th, expected):
    steering, throttle, branch = combine_agents(mlp_st, mlp_th, pid_st, pid_th, W, threshold=0.1)
    assert (steering, throttle) == pytest.approx(expected[:2])
    assert branch is expected[2]


def test_algorithm_1_rejects_nan():
    with pytest.raises(ValueError, match="finite"):
        combine_agents(float("nan"), 0.5, 0.0, 0.5)


def test_controller_step_hand_computed():
    ctl = DeepIPCController(ControlConfig(), PolicyWeights())
    d = ctl.step([[0.0, 1.0], [0.0, 2.0], [0.0, 3.0]], mlp_steering=0.3, mlp_throttle=0.5, wheel_speeds=[0.0, 0.0])
    assert d.aim_point == (0.0, 1.5)
    assert d.heading_deg == pytest.approx(90.0)
    assert d.pid_steering == pytest.approx(0.0)
    # desired 1.75 m/s, measured 0: 1.5 * 1.75 + 0.25 * 1.75 / 15 + 0.5 * 1.75 = 3.53 -> clipped to 1
    assert d.desired_speed_mps == pytest.approx(1.75)
    assert d.pid_throttle == 1.0
    assert d.branch is PolicyBranch.MLP_STEERS
    assert (d.steering, d.throttle) == pytest.approx((0.3, 0.5 * 0.5 + 0.5 * 1.0))


def test_controller_speed_pid_takes_the_wheels_magnitudes():
    # Wheels (6, -2) rad/s (a tight turn), target 1.75 * 0.4 = 0.7 m/s, MLP throttle 0.5, betas 0.5.
    # Authors' code: measured (6 + 2) / 2 * 0.15 = 0.6, error 0.1 -> PID 1.5 * 0.1 + 0.25 * 0.1 / 15 + 0.5 * 0.1
    # = 0.2017, final 0.5 * 0.5 + 0.5 * 0.2017 = 0.351. The signed mean (0.3 m/s, error 0.4) would give 0.653.
    d = DeepIPCController().step([[0.0, 0.0], [0.0, 0.4]], mlp_steering=0.0, mlp_throttle=0.5,
                                 wheel_speeds=[6.0, -2.0])
    assert d.desired_speed_mps == pytest.approx(0.7)
    assert d.measured_speed_mps == pytest.approx(0.6)
    assert d.pid_throttle == pytest.approx(1.5 * 0.1 + 0.25 * 0.1 / 15 + 0.5 * 0.1)
    assert d.throttle == pytest.approx(0.351, abs=5e-4)
    assert d.throttle != pytest.approx(0.653, abs=5e-4)


def test_controller_steers_left_for_an_aim_point_on_the_left_and_keeps_state():
    ctl = DeepIPCController()
    wps = [[-1.0, 1.0], [-1.0, 1.0]]  # aim at 135 deg: lateral error (135 - 90) * 0.075 = 3.375
    first = ctl.step(wps, 0.0, 0.0, [1.0, 1.0])
    assert first.lateral_error == pytest.approx(3.375)
    assert first.pid_steering == 1.0  # clipped, positive = left
    # Same input again: the PID's integral/derivative make the raw output differ, so state persisted.
    raw_first = 0.5 * 3.375 + 0.25 * 3.375 / 15 + 0.15 * 3.375
    raw_second = 0.5 * 3.375 + 0.25 * 2 * 3.375 / 15 + 0.0
    assert ctl.lateral_pid.step(3.375) != pytest.approx(raw_first)
    ctl.reset()
    assert ctl.lateral_pid.step(3.375) == pytest.approx(raw_first)
    assert ctl.lateral_pid.step(3.375) == pytest.approx(raw_second)
    # Right of straight ahead gives negative steering.
    right = DeepIPCController().step([[1.0, 1.0], [1.0, 1.0]], 0.0, 0.0, [1.0, 1.0])
    assert right.pid_steering < 0


def test_controller_rejects_bad_inputs():
    ctl = DeepIPCController()
    with pytest.raises(ValueError, match="waypoints"):
        ctl.step([[0.0, math.nan], [0.0, 2.0]], 0.0, 0.5, [1.0, 1.0])
    with pytest.raises(ValueError, match="waypoints"):
        ctl.step([[0.0, 1.0]], 0.0, 0.5, [1.0, 1.0])
    with pytest.raises(ValueError, match="wheel_speeds"):
        ctl.step([[0.0, 1.0], [0.0, 2.0]], 0.0, 0.5, [1.0])
    with pytest.raises(ValueError, match="MLP"):
        ctl.step([[0.0, 1.0], [0.0, 2.0]], math.inf, 0.5, [1.0, 1.0])


@pytest.mark.parametrize("rp, expected", [
    ([[-4.0, 10.0], [0.0, 20.0]], RouteCommand.LEFT),  # rp1.x <= -4
    ([[0.0, 10.0], [-8.0, 20.0]], RouteCommand.LEFT),  # rp2.x <= -8
    ([[4.0, 10.0], [0.0, 20.0]], RouteCommand.RIGHT),  # rp1.x >= 4
    ([[0.0, 10.0], [8.0, 20.0]], RouteCommand.RIGHT),  # rp2.x >= 8
    ([[-3.9, 10.0], [7.9, 20.0]], RouteCommand.STRAIGHT),
    ([[-5.0, 10.0], [9.0, 20.0]], RouteCommand.LEFT),  # both rules fire: left is tested first
])
def test_algorithm_2_every_branch(rp, expected):
    assert route_command(rp) is expected


def test_algorithm_2_rejects_nan():
    with pytest.raises(ValueError, match="route_points"):
        route_command([[math.nan, 1.0], [0.0, 2.0]])
