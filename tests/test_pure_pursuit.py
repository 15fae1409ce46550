"""Pure pursuit: the step as a pure function, wheel limits, and closed-loop tracking."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from csweep_mj.sim.pure_pursuit import (
    PursuitCommand,
    PursuitConfig,
    PursuitError,
    PursuitStatus,
    pursuit_step,
    twist_from_wheel_speeds,
    wheel_speeds_from_twist,
)

CONFIG = PursuitConfig()
CONTROL_PERIOD_S = 0.05
L_PATH = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]])
U_PATH = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 1.0], [0.0, 1.0]])
HAIRPIN_PATH = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 0.15]])


def distance_to_path_m(point: np.ndarray, path: np.ndarray) -> float:
    """Distance from a point to a polyline."""
    starts, ends = path[:-1], path[1:]
    seg = ends - starts
    t = np.clip(np.einsum("ij,ij->i", point - starts, seg) / np.einsum("ij,ij->i", seg, seg), 0, 1)
    return float(np.min(np.linalg.norm(starts + t[:, None] * seg - point, axis=1)))


def drive(pose: tuple[float, float, float], left_radps: float, right_radps: float) -> tuple:
    """Exact differential-drive motion over one control period at constant wheel speeds."""
    v, omega = twist_from_wheel_speeds(left_radps, right_radps, CONFIG)
    x, y, yaw = pose
    dt = CONTROL_PERIOD_S
    if abs(omega) < 1e-12:
        return x + v * math.cos(yaw) * dt, y + v * math.sin(yaw) * dt, yaw, v
    radius = v / omega
    new_yaw = yaw + omega * dt
    return (
        x + radius * (math.sin(new_yaw) - math.sin(yaw)),
        y - radius * (math.cos(new_yaw) - math.cos(yaw)),
        new_yaw,
        v,
    )


def closed_loop(path: np.ndarray, pose: tuple[float, float, float], max_time_s: float = 60.0):
    """Run the controller on exact kinematics until it arrives; the per-step log."""
    progress, speed = 0, 0.0
    log = []
    for _ in range(int(max_time_s / CONTROL_PERIOD_S)):
        cmd = pursuit_step(pose, path, progress, speed, math.inf, CONFIG)
        log.append((pose, cmd))
        if cmd.status is PursuitStatus.ARRIVED:
            break
        progress = cmd.progress_index
        *xy_yaw, speed = drive(pose, cmd.left_wheel_radps, cmd.right_wheel_radps)
        pose = tuple(xy_yaw)
    return log


@pytest.mark.parametrize(
    ("path", "corner_xy"), [(L_PATH, (4.0, 0.0)), (U_PATH, (4.0, 0.0)), (U_PATH, (4.0, 1.0))]
)
def test_closed_loop_arrives_stays_near_path_and_slows_in_the_turn(path, corner_xy) -> None:
    log = closed_loop(path, (0.0, 0.0, 0.0))
    final_pose, final = log[-1]
    assert final.status is PursuitStatus.ARRIVED
    assert np.hypot(*(np.array(final_pose[:2]) - path[-1])) <= CONFIG.goal_tolerance_m
    positions = np.array([pose[:2] for pose, _ in log])
    assert max(distance_to_path_m(p, path) for p in positions) < 0.15
    speeds = np.array([cmd.linear_mps for _, cmd in log])
    to_corner_m = np.hypot(*(positions - corner_xy).T)
    on_first_straight = (positions[:, 0] > 0.5) & (positions[:, 0] < 2.5) & (positions[:, 1] < 0.2)
    assert speeds[on_first_straight].min() == pytest.approx(CONFIG.max_linear_speed_mps)
    assert speeds[to_corner_m < 0.5].min() < 0.6 * CONFIG.max_linear_speed_mps
    # The first turn is to the left: on the way to it the robot never steers right.
    angular = np.array([cmd.angular_radps for _, cmd in log])
    first_leg = (positions[:, 1] < 0.05) & (positions[:, 0] < path[1, 0] - 0.05)
    assert angular[first_leg].min() >= 0.0
    assert all(cmd.status is PursuitStatus.DRIVING for _, cmd in log[:-1])


def test_closed_loop_rotates_in_place_where_the_path_turns_back() -> None:
    log = closed_loop(HAIRPIN_PATH, (0.0, 0.0, 0.0))
    assert log[-1][1].status is PursuitStatus.ARRIVED
    statuses = [cmd.status for _, cmd in log]
    first_rotation = statuses.index(PursuitStatus.ROTATING)
    assert log[first_rotation][0][0] > 2.0  # at the hairpin, not at the start
    positions = np.array([pose[:2] for pose, _ in log])
    assert max(distance_to_path_m(p, HAIRPIN_PATH) for p in positions) < 0.2


def test_closed_loop_is_deterministic() -> None:
    first = closed_loop(U_PATH, (0.1, -0.05, 0.2))
    again = closed_loop(U_PATH, (0.1, -0.05, 0.2))
    assert first == again


def test_step_is_pure_same_inputs_same_output_and_inputs_untouched() -> None:
    path = U_PATH.copy()
    path.setflags(write=False)
    pose = (1.0, 0.1, 0.3)
    first = pursuit_step(pose, path, 0, 0.4, 1.2, CONFIG)
    again = pursuit_step(pose, path, 0, 0.4, 1.2, CONFIG)
    assert first == again
    assert isinstance(first, PursuitCommand)
    assert np.array_equal(path, U_PATH)
    assert pose == (1.0, 0.1, 0.3)


def test_rotates_in_place_when_the_path_is_behind() -> None:
    cmd = pursuit_step((0.0, 0.0, math.pi - 0.2), L_PATH, 0, 0.0, math.inf, CONFIG)
    assert cmd.status is PursuitStatus.ROTATING
    assert cmd.linear_mps == pytest.approx(0.0, abs=1e-12)
    assert cmd.left_wheel_radps == pytest.approx(-cmd.right_wheel_radps)
    # Facing up-left, the short way round to +x is clockwise; mirrored, anticlockwise.
    assert cmd.angular_radps == pytest.approx(-CONFIG.max_angular_speed_radps)
    mirrored = pursuit_step((0.0, 0.0, -math.pi + 0.2), L_PATH, 0, 0.0, math.inf, CONFIG)
    assert mirrored.angular_radps == pytest.approx(CONFIG.max_angular_speed_radps)


def test_arrives_within_goal_tolerance_only_on_the_last_segment() -> None:
    inside = (4.0, 4.0 - 0.9 * CONFIG.goal_tolerance_m, math.pi / 2)
    cmd = pursuit_step(inside, L_PATH, 1, 0.1, math.inf, CONFIG)
    assert cmd.status is PursuitStatus.ARRIVED
    assert (cmd.left_wheel_radps, cmd.right_wheel_radps) == (0.0, 0.0)
    outside = (4.0, 4.0 - 1.5 * CONFIG.goal_tolerance_m, math.pi / 2)
    assert pursuit_step(outside, L_PATH, 1, 0.1, math.inf, CONFIG).status is PursuitStatus.DRIVING
    loop = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.05, 0.05]])
    start = pursuit_step((0.0, 0.0, 0.0), loop, 0, 0.0, math.inf, CONFIG)
    assert start.status is PursuitStatus.DRIVING and start.progress_index == 0


def test_slows_near_obstacles() -> None:
    clear = pursuit_step((1.0, 0.0, 0.0), L_PATH, 0, 0.6, math.inf, CONFIG)
    close = pursuit_step((1.0, 0.0, 0.0), L_PATH, 0, 0.6, 0.2, CONFIG)
    assert clear.linear_mps == pytest.approx(CONFIG.max_linear_speed_mps)
    expected = CONFIG.max_linear_speed_mps * 0.2 / CONFIG.obstacle_slowdown_distance_m
    assert close.linear_mps == pytest.approx(expected)


def test_progress_never_goes_back() -> None:
    cmd = pursuit_step((0.0, 0.0, 0.0), U_PATH, 2, 0.0, math.inf, CONFIG)
    assert cmd.progress_index == 2


def test_single_waypoint_path_drives_to_it() -> None:
    goal = np.array([[1.0, 0.5]])
    cmd = pursuit_step((0.0, 0.0, 0.4), goal, 0, 0.0, math.inf, CONFIG)
    assert cmd.status is PursuitStatus.DRIVING and cmd.target_xy_m == (1.0, 0.5)
    assert pursuit_step((1.0, 0.45, 0.0), goal, 0, 0.0, math.inf, CONFIG).status is (
        PursuitStatus.ARRIVED
    )


@settings(max_examples=200, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-10.0, 10.0))
def test_wheel_speeds_respect_the_limit_and_keep_the_turn_radius(v_mps, omega_radps) -> None:
    left, right = wheel_speeds_from_twist(v_mps, omega_radps, CONFIG)
    assert max(abs(left), abs(right)) <= CONFIG.max_wheel_speed_radps * (1 + 1e-12)
    v_out, omega_out = twist_from_wheel_speeds(left, right, CONFIG)
    # Same direction of travel, same curvature: (v_out, omega_out) is (v, omega) scaled by k > 0.
    assert v_out * omega_radps == pytest.approx(omega_out * v_mps, abs=1e-9)
    assert v_out * v_mps >= -1e-12 and omega_out * omega_radps >= -1e-12
    half_track = 0.5 * CONFIG.track_width_m
    fits = (abs(v_mps) + abs(omega_radps) * half_track) / CONFIG.wheel_radius_m
    if fits <= CONFIG.max_wheel_speed_radps:
        assert (v_out, omega_out) == (pytest.approx(v_mps), pytest.approx(omega_radps))


paths = st.integers(1, 6).flatmap(
    lambda n: arrays(np.float64, (n, 2), elements=st.floats(-5.0, 5.0, allow_subnormal=False))
)


@settings(max_examples=300, deadline=None)
@given(
    paths,
    st.tuples(st.floats(-6, 6), st.floats(-6, 6), st.floats(-4, 4)),
    st.data(),
    st.floats(-1.0, 1.0),
    st.one_of(st.just(math.inf), st.floats(0.0, 3.0)),
)
def test_step_output_is_within_limits_for_any_input(path, pose, data, speed, clearance) -> None:
    progress = data.draw(st.integers(0, max(len(path) - 2, 0)))
    cmd = pursuit_step(pose, path, progress, speed, clearance, CONFIG)
    limit = CONFIG.max_wheel_speed_radps * (1 + 1e-12)
    assert abs(cmd.left_wheel_radps) <= limit and abs(cmd.right_wheel_radps) <= limit
    assert abs(cmd.angular_radps) <= CONFIG.max_angular_speed_radps * (1 + 1e-9)
    assert 0.0 <= cmd.linear_mps <= CONFIG.max_linear_speed_mps * (1 + 1e-9)
    assert progress <= cmd.progress_index <= max(len(path) - 2, 0)
    if cmd.status is PursuitStatus.ROTATING:
        assert cmd.linear_mps == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(
    ("pose", "path", "progress", "clearance", "message"),
    [
        ((0.0, 0.0), L_PATH, 0, 1.0, "three finite numbers"),
        ((0.0, math.nan, 0.0), L_PATH, 0, 1.0, "three finite numbers"),
        ((0.0, 0.0, 0.0), np.zeros((0, 2)), 0, 1.0, "non-empty"),
        ((0.0, 0.0, 0.0), np.zeros((3, 3)), 0, 1.0, r"\(m, 2\)"),
        ((0.0, 0.0, 0.0), L_PATH, 2, 1.0, "progress_index 2 is outside"),
        ((0.0, 0.0, 0.0), L_PATH, -1, 1.0, "progress_index -1 is outside"),
        ((0.0, 0.0, 0.0), L_PATH, 0, -0.1, "clearance_m must be non-negative"),
    ],
)
def test_bad_input_raises_pursuit_error(pose, path, progress, clearance, message) -> None:
    with pytest.raises(PursuitError, match=message):
        pursuit_step(pose, path, progress, 0.0, clearance, CONFIG)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"wheel_radius_m": 0.0}, "wheel_radius_m must be positive"),
        ({"max_wheel_speed_radps": math.inf}, "max_wheel_speed_radps must be positive"),
        ({"lookahead_min_m": 2.0}, "lookahead_min_m must not exceed"),
        ({"min_linear_speed_mps": 1.0}, "min_linear_speed_mps must not exceed"),
        ({"rotate_threshold_rad": 4.0}, "below pi"),
    ],
)
def test_bad_config_raises_pursuit_error(change, message) -> None:
    with pytest.raises(PursuitError, match=message):
        dataclasses.replace(CONFIG, **change)
