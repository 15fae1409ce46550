"""Regulated pure pursuit for a differential-drive robot, as one pure step function.

Each control step takes the robot's pose and speed, the waypoint path in metres and how far along
it the robot has got, and returns wheel speeds:

1. **Progress:** the robot is projected onto the nearest path segment at or after
   ``progress_index`` within reach (never backwards), which becomes the new progress index.
2. **Look-ahead:** the target point lies ``lookahead_gain_s * |speed|`` metres further along the
   path (clipped to ``[lookahead_min_m, lookahead_max_m]``, and to the path's end).
3. **Arrival:** on the last segment within ``goal_tolerance_m`` of the goal, the robot stops.
4. **Rotate to heading:** when the target is more than ``rotate_threshold_rad`` off the heading
   (the path turns back), the robot turns in place at the maximum angular speed.
5. **Driving:** otherwise it follows the arc through the target (curvature ``2 y / d**2`` in the
   robot frame) at the maximum speed, scaled down on bends (by the arc to a point a fixed
   ``curvature_lookahead_m`` along the path, so the slow-down starts before the steering reaches
   the bend), near obstacles and near the goal (never below ``min_linear_speed_mps``), then down
   again if the arc needs more than the maximum angular speed; wheel saturation scales both
   wheels together (the arc is kept).
"""

from __future__ import annotations

import bisect
import enum
import itertools
import math
from dataclasses import dataclass, fields

import numpy as np


class PursuitError(ValueError):
    """Bad input to the controller (malformed path or pose, bad progress index or config)."""


@dataclass(frozen=True)
class PursuitConfig:
    """Tunables of the regulated pure-pursuit controller and the robot's drive."""

    lookahead_min_m: float = 0.3
    """Shortest look-ahead distance (at standstill)."""
    lookahead_max_m: float = 1.0
    """Longest look-ahead distance."""
    lookahead_gain_s: float = 0.8
    """Look-ahead grows by this many seconds of travel at the current speed."""
    max_linear_speed_mps: float = 0.6
    """Forward speed on a straight, clear path."""
    min_linear_speed_mps: float = 0.08
    """Floor of the regulated forward speed while driving (before the angular-speed cap)."""
    max_angular_speed_radps: float = 1.5
    """Largest commanded yaw rate (also the rotate-in-place rate)."""
    turn_slowdown_radius_m: float = 0.8
    """Bends whose arc is tighter than this radius scale the speed by radius / this."""
    curvature_lookahead_m: float = 1.0
    """Path distance to the point whose arc measures the bend (fixed: no speed feedback)."""
    obstacle_slowdown_distance_m: float = 0.6
    """Clearances below this scale the speed by clearance / this."""
    approach_distance_m: float = 0.6
    """Within this distance of the goal the speed scales by distance / this."""
    rotate_threshold_rad: float = math.radians(80.0)
    """Heading error to the target above which the robot turns in place."""
    goal_tolerance_m: float = 0.1
    """Distance to the goal at which the robot counts as arrived."""
    wheel_radius_m: float = 0.075
    """Drive wheel radius (the shipped robot model: 0.075 m)."""
    track_width_m: float = 0.34
    """Distance between the two drive wheels' contact points (shipped robot: 0.34 m)."""
    max_wheel_speed_radps: float = 12.0
    """Largest wheel speed the actuators accept, either sign (shipped robot: 12 rad/s)."""

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if not (math.isfinite(value) and value > 0):
                raise PursuitError(
                    f"PursuitConfig.{item.name} must be positive and finite, got {value!r}"
                )
        if self.lookahead_min_m > self.lookahead_max_m:
            raise PursuitError("PursuitConfig.lookahead_min_m must not exceed lookahead_max_m")
        if self.min_linear_speed_mps > self.max_linear_speed_mps:
            raise PursuitError(
                "PursuitConfig.min_linear_speed_mps must not exceed max_linear_speed_mps"
            )
        if self.rotate_threshold_rad >= math.pi:
            raise PursuitError("PursuitConfig.rotate_threshold_rad must be below pi")


class PursuitStatus(enum.Enum):
    """What the controller is doing."""

    DRIVING = "driving"
    ROTATING = "rotating"
    ARRIVED = "arrived"


@dataclass(frozen=True)
class PursuitCommand:
    """One control step's output.

    Attributes:
        left_wheel_radps: left wheel angular speed, within the wheel limit.
        right_wheel_radps: right wheel angular speed, within the wheel limit.
        linear_mps: forward speed the wheel speeds produce.
        angular_radps: yaw rate the wheel speeds produce (counter-clockwise positive).
        progress_index: the path segment (waypoint i to i + 1) the robot is on now; pass it back
            in on the next step.
        status: driving, rotating in place, or arrived.
        target_xy_m: the look-ahead point (x, y) steered at.
    """

    left_wheel_radps: float
    right_wheel_radps: float
    linear_mps: float
    angular_radps: float
    progress_index: int
    status: PursuitStatus
    target_xy_m: tuple[float, float]


def wheel_speeds_from_twist(
    v_mps: float, omega_radps: float, config: PursuitConfig
) -> tuple[float, float]:
    """Differential-drive wheel speeds for a twist, scaled together to respect the wheel limit.

    When a wheel would exceed ``max_wheel_speed_radps`` both wheels are scaled by the same factor,
    so the turn radius ``v / omega`` is kept and only the speed along it drops.

    Args:
        v_mps: forward speed.
        omega_radps: yaw rate, counter-clockwise positive.
        config: drive geometry and wheel limit.

    Returns:
        (left, right) wheel angular speeds in rad/s.
    """
    half_track_m = 0.5 * config.track_width_m
    left = (v_mps - omega_radps * half_track_m) / config.wheel_radius_m
    right = (v_mps + omega_radps * half_track_m) / config.wheel_radius_m
    largest = max(abs(left), abs(right))
    if largest > config.max_wheel_speed_radps:
        scale = config.max_wheel_speed_radps / largest
        left, right = left * scale, right * scale
    return left, right


def twist_from_wheel_speeds(
    left_radps: float, right_radps: float, config: PursuitConfig
) -> tuple[float, float]:
    """Forward speed and yaw rate of a differential drive turning its wheels at these speeds.

    Args:
        left_radps: left wheel angular speed.
        right_radps: right wheel angular speed.
        config: drive geometry.

    Returns:
        (v_mps, omega_radps).
    """
    v_mps = 0.5 * config.wheel_radius_m * (left_radps + right_radps)
    omega_radps = config.wheel_radius_m * (right_radps - left_radps) / config.track_width_m
    return v_mps, omega_radps


Point = tuple[float, float]


def _check_inputs(
    pose_xy_yaw: tuple[float, float, float], path_xy_m: np.ndarray, progress_index: int
) -> tuple[tuple[float, float, float], list[Point]]:
    """The pose and the path as plain floats (a single waypoint doubled), or PursuitError."""
    pose = np.asarray(pose_xy_yaw, dtype=np.float64)
    if pose.shape != (3,) or not np.isfinite(pose).all():
        raise PursuitError("pose_xy_yaw must be three finite numbers (x_m, y_m, yaw_rad)")
    path = np.asarray(path_xy_m, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 2 or len(path) == 0 or not np.isfinite(path).all():
        raise PursuitError("path_xy_m must be a non-empty (m, 2) array of finite (x, y) metres")
    if not 0 <= progress_index <= max(len(path) - 2, 0):
        raise PursuitError(
            f"progress_index {progress_index} is outside the path's {max(len(path) - 1, 1)} "
            "segments"
        )
    points = [(x, y) for x, y in path.tolist()]
    x, y, yaw = pose.tolist()
    return (x, y, yaw), points * 2 if len(points) == 1 else points


def _point_at_arc_length(path: list[Point], arc_m: list[float], s_m: float) -> Point:
    """The point ``s_m`` metres along the path (clamped to its ends)."""
    s = min(max(s_m, 0.0), arc_m[-1])
    i = min(bisect.bisect_right(arc_m, s) - 1, len(path) - 2)
    length = arc_m[i + 1] - arc_m[i]
    t = 0.0 if length <= 0 else (s - arc_m[i]) / length
    (x0, y0), (x1, y1) = path[i], path[i + 1]
    return x0 + t * (x1 - x0), y0 + t * (y1 - y0)


def _project(point: Point, a: Point, b: Point) -> tuple[float, float]:
    """Distance from ``point`` to segment ``a``-``b`` and the nearest point's fraction along it."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    length2 = dx * dx + dy * dy
    t = 0.0 if length2 <= 0 else ((point[0] - a[0]) * dx + (point[1] - a[1]) * dy) / length2
    t = min(max(t, 0.0), 1.0)
    return math.hypot(a[0] + t * dx - point[0], a[1] + t * dy - point[1]), t


def _arc_to(pose: tuple[float, float, float], point: Point) -> tuple[float, float]:
    """Heading error (rad) to ``point`` and curvature (1/m) of the arc through it, from ``pose``.

    The arc starts tangent to the heading; positive values turn counter-clockwise.
    """
    dx, dy = point[0] - pose[0], point[1] - pose[1]
    cos_yaw, sin_yaw = math.cos(pose[2]), math.sin(pose[2])
    ahead_m = cos_yaw * dx + sin_yaw * dy
    left_m = -sin_yaw * dx + cos_yaw * dy
    distance2 = ahead_m * ahead_m + left_m * left_m
    curvature_per_m = 2.0 * left_m / distance2 if distance2 > 0 else 0.0
    return math.atan2(left_m, ahead_m), curvature_per_m


def pursuit_step(
    pose_xy_yaw: tuple[float, float, float],
    path_xy_m: np.ndarray,
    progress_index: int,
    speed_mps: float,
    clearance_m: float,
    config: PursuitConfig,
) -> PursuitCommand:
    """One control step of regulated pure pursuit (pure: no state, inputs left untouched).

    Args:
        pose_xy_yaw: robot pose (x_m, y_m, yaw_rad) in the path's frame.
        path_xy_m: (m, 2) float waypoints (x, y) in metres, start to goal.
        progress_index: the segment the robot was on (0 at the start; then the value returned).
        speed_mps: the robot's current forward speed (sets the look-ahead distance).
        clearance_m: distance from the robot to the nearest obstacle (``inf`` when unknown).
        config: controller tunables.

    Returns:
        The wheel command, new progress index and status.

    Raises:
        PursuitError: malformed pose or path, progress index outside the path, or negative
            clearance.
    """
    pose, path = _check_inputs(pose_xy_yaw, path_xy_m, progress_index)
    if math.isnan(clearance_m) or clearance_m < 0:
        raise PursuitError(f"clearance_m must be non-negative, got {clearance_m!r}")
    position = (pose[0], pose[1])
    arc_m = [0.0, *itertools.accumulate(math.dist(a, b) for a, b in itertools.pairwise(path))]

    # Progress: the nearest segment (first on ties) among those from progress_index that start
    # within lookahead_max_m past the end of the current one.
    last_segment = len(path) - 2
    reach_m = arc_m[progress_index + 1] + config.lookahead_max_m
    new_index, best_m, best_t = progress_index, math.inf, 0.0
    for i in range(progress_index, last_segment + 1):
        if arc_m[i] > reach_m:
            break
        distance_m, t = _project(position, path[i], path[i + 1])
        if distance_m < best_m:
            new_index, best_m, best_t = i, distance_m, t
    s_here_m = arc_m[new_index] + best_t * (arc_m[new_index + 1] - arc_m[new_index])

    goal_distance_m = math.dist(path[-1], position)
    lookahead_m = min(
        max(config.lookahead_gain_s * abs(speed_mps), config.lookahead_min_m),
        config.lookahead_max_m,
    )
    target = _point_at_arc_length(path, arc_m, s_here_m + lookahead_m)
    if new_index == last_segment and goal_distance_m <= config.goal_tolerance_m:
        return PursuitCommand(0.0, 0.0, 0.0, 0.0, new_index, PursuitStatus.ARRIVED, target)

    heading_error_rad, curvature_per_m = _arc_to(pose, target)
    if abs(heading_error_rad) > config.rotate_threshold_rad:
        v_mps = 0.0
        omega_radps = math.copysign(config.max_angular_speed_radps, heading_error_rad)
        status = PursuitStatus.ROTATING
    else:
        bend = _point_at_arc_length(path, arc_m, s_here_m + config.curvature_lookahead_m)
        bend_curvature_per_m = abs(_arc_to(pose, bend)[1])
        v_mps = config.max_linear_speed_mps
        v_mps /= max(1.0, config.turn_slowdown_radius_m * bend_curvature_per_m)
        v_mps *= min(1.0, clearance_m / config.obstacle_slowdown_distance_m)
        v_mps *= min(1.0, goal_distance_m / config.approach_distance_m)
        v_mps = max(v_mps, config.min_linear_speed_mps)
        omega_radps = v_mps * curvature_per_m
        if abs(omega_radps) > config.max_angular_speed_radps:
            v_mps = config.max_angular_speed_radps / abs(curvature_per_m)
            omega_radps = math.copysign(config.max_angular_speed_radps, curvature_per_m)
        status = PursuitStatus.DRIVING

    left, right = wheel_speeds_from_twist(v_mps, omega_radps, config)
    v_out, omega_out = twist_from_wheel_speeds(left, right, config)
    return PursuitCommand(left, right, v_out, omega_out, new_index, status, target)
