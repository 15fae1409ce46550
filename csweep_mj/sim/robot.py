"""The robot's physics layer: named queries and commands, so no other code indexes qpos or ctrl.

A :class:`RobotPhysics` is bound to a compiled model that holds the project's robot (see
``assets/robot/robot.xml``): a root body ``robot`` with a free joint, wheel bodies
``left_wheel_link`` / ``right_wheel_link`` on hinge joints, velocity actuators ``left_wheel`` and
``right_wheel`` (rad/s), and a floor geom named ``floor``. Every dimension it reports (wheel
radius, track width, top wheel speed) is read from the model, never restated here.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import mujoco
import numpy as np

ROBOT_BODY = "robot"
FLOOR_GEOM = "floor"
LEFT_WHEEL_BODY = "left_wheel_link"
RIGHT_WHEEL_BODY = "right_wheel_link"
LEFT_WHEEL_ACTUATOR = "left_wheel"
RIGHT_WHEEL_ACTUATOR = "right_wheel"
_ROUND_GEOMS = (int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_CYLINDER))


class RobotError(ValueError):
    """The model lacks a part of the robot, or the robot is in a state it must never reach."""


@dataclass(frozen=True)
class RobotConfig:
    """Limits of a healthy robot."""

    max_tilt_deg: float = 30.0
    """Largest angle between the robot's up axis and the world's that still counts as upright."""
    max_height_above_floor_m: float = 0.05
    """Highest the robot's origin (on the ground between the wheels) may rise above the floor."""
    max_depth_below_floor_m: float = 0.05
    """Deepest the robot's origin may sink below the floor (it has fallen through it)."""


def _require_id(model: mujoco.MjModel, obj: mujoco.mjtObj, name: str, what: str) -> int:
    """Id of the named element, or RobotError saying which part is missing."""
    idx = mujoco.mj_name2id(model, obj, name)
    if idx < 0:
        raise RobotError(f"the model has no {what} named {name!r}")
    return int(idx)


def _wheel_radius_m(model: mujoco.MjModel, wheel_body_id: int) -> float:
    """Radius of the collision sphere or cylinder of a wheel body."""
    for geom_id in range(model.ngeom):
        if model.geom_bodyid[geom_id] != wheel_body_id:
            continue
        if model.geom_contype[geom_id] == 0 and model.geom_conaffinity[geom_id] == 0:
            continue
        if int(model.geom_type[geom_id]) in _ROUND_GEOMS:
            return float(model.geom_size[geom_id, 0])
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, wheel_body_id)
    raise RobotError(f"wheel body {name!r} has no collision sphere or cylinder")


class RobotPhysics:
    """Named access to the robot in one compiled model (ids resolved once, at construction).

    Attributes:
        model: the model the ids refer to.
        body_id: id of the root body ``robot``.
        geom_ids: (n,) int64, ids of every geom in the robot's subtree.
        floor_geom_id: id of the geom ``floor``.
        floor_height_m: world z of the floor plane.
        wheel_radius_m: radius of the wheels' collision geoms.
        track_width_m: distance between the two wheel centres.
        max_wheel_speed_radps: largest wheel speed both actuators accept, in either direction.
        config: the health limits in use.
    """

    def __init__(
        self, model: mujoco.MjModel, config: RobotConfig | None = None, prefix: str = ""
    ) -> None:
        """Resolve the robot's parts in ``model``.

        Args:
            model: a compiled model holding the project's robot and a floor.
            config: health limits; the defaults when None.
            prefix: the robot's name prefix (``""`` for the first robot; a team's others are
                attached as ``robot<k>/``, see ``csweep_mj.sim.scene.robot_prefix``).

        Raises:
            RobotError: a part is missing or the wheels do not match.
        """
        self.model = model
        self.config = config or RobotConfig()
        self.prefix = prefix
        self.body_id = _require_id(model, mujoco.mjtObj.mjOBJ_BODY, prefix + ROBOT_BODY, "body")
        self.floor_geom_id = _require_id(model, mujoco.mjtObj.mjOBJ_GEOM, FLOOR_GEOM, "geom")
        joint_id = int(model.body_jntadr[self.body_id])
        if joint_id < 0 or model.jnt_type[joint_id] != int(mujoco.mjtJoint.mjJNT_FREE):
            raise RobotError(f"body {prefix + ROBOT_BODY!r} must have a free joint")
        self._qpos_adr = int(model.jnt_qposadr[joint_id])
        self.geom_ids = np.flatnonzero(model.body_rootid[model.geom_bodyid] == self.body_id)
        self._robot_geom_set = frozenset(self.geom_ids.tolist())
        self.floor_height_m = float(model.geom_pos[self.floor_geom_id, 2])

        wheel_bodies = [
            _require_id(model, mujoco.mjtObj.mjOBJ_BODY, prefix + name, "body")
            for name in (LEFT_WHEEL_BODY, RIGHT_WHEEL_BODY)
        ]
        self._actuator_ids = np.array(
            [
                _require_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, prefix + name, "actuator")
                for name in (LEFT_WHEEL_ACTUATOR, RIGHT_WHEEL_ACTUATOR)
            ]
        )
        self._wheel_dof_adrs = np.array(
            [int(model.jnt_dofadr[model.actuator_trnid[a, 0]]) for a in self._actuator_ids]
        )
        radii = [_wheel_radius_m(model, body) for body in wheel_bodies]
        if not math.isclose(radii[0], radii[1], rel_tol=1e-9):
            raise RobotError(f"wheel radii differ: {radii[0]} m and {radii[1]} m")
        self.wheel_radius_m = radii[0]
        self.track_width_m = float(
            np.linalg.norm(model.body_pos[wheel_bodies[0]] - model.body_pos[wheel_bodies[1]])
        )
        if not all(model.actuator_ctrllimited[self._actuator_ids]):
            raise RobotError("the wheel actuators must have a ctrlrange")
        self._ctrl_low = model.actuator_ctrlrange[self._actuator_ids, 0].copy()
        self._ctrl_high = model.actuator_ctrlrange[self._actuator_ids, 1].copy()
        self.max_wheel_speed_radps = float(min(np.min(-self._ctrl_low), np.min(self._ctrl_high)))

    @property
    def max_speed_mps(self) -> float:
        """Top forward speed: the top wheel speed times the wheel radius."""
        return self.max_wheel_speed_radps * self.wheel_radius_m

    def pose(self, data: mujoco.MjData) -> tuple[float, float, float]:
        """The robot's planar pose ``(x_m, y_m, yaw_rad)`` now, yaw in (-pi, pi]."""
        x_m, y_m = data.qpos[self._qpos_adr : self._qpos_adr + 2]
        return (
            float(x_m),
            float(y_m),
            yaw_of_quat(data.qpos[self._qpos_adr + 3 : self._qpos_adr + 7]),
        )

    def base_height_m(self, data: mujoco.MjData) -> float:
        """Height of the robot's origin above the floor (about 0 when it stands on its wheels)."""
        return float(data.qpos[self._qpos_adr + 2]) - self.floor_height_m

    def tilt_deg(self, data: mujoco.MjData) -> float:
        """Angle between the robot's up axis and the world's up axis, in degrees."""
        w, qx, qy, qz = data.qpos[self._qpos_adr + 3 : self._qpos_adr + 7]
        norm2 = w * w + qx * qx + qy * qy + qz * qz
        up_z = 1.0 - 2.0 * (qx * qx + qy * qy) / norm2
        return math.degrees(math.acos(min(1.0, max(-1.0, up_z))))

    def is_upright(self, data: mujoco.MjData) -> bool:
        """Whether the tilt is within ``config.max_tilt_deg``."""
        return self.tilt_deg(data) <= self.config.max_tilt_deg

    def is_on_floor(self, data: mujoco.MjData) -> bool:
        """Whether the robot's origin is within the configured band around the floor's height."""
        height_m = self.base_height_m(data)
        return (
            -self.config.max_depth_below_floor_m <= height_m <= self.config.max_height_above_floor_m
        )

    def wheel_speeds(self, data: mujoco.MjData) -> tuple[float, float]:
        """Measured ``(left_radps, right_radps)`` wheel speeds; positive drives forward."""
        left, right = data.qvel[self._wheel_dof_adrs]
        return float(left), float(right)

    def place(self, data: mujoco.MjData, x_m: float, y_m: float, yaw_rad: float) -> None:
        """Put the robot at rest at ``(x_m, y_m)`` facing ``yaw_rad``, wheels on the floor.

        For the start of a run only (the robot is never moved this way while it drives); call
        ``mj_forward`` afterwards.
        """
        adr = self._qpos_adr
        data.qpos[adr : adr + 3] = (x_m, y_m, self.model.qpos0[adr + 2])
        data.qpos[adr + 3 : adr + 7] = (math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2))
        data.qvel[:] = 0.0
        data.ctrl[self._actuator_ids] = 0.0

    def set_wheel_speeds(self, data: mujoco.MjData, left_radps: float, right_radps: float) -> None:
        """Command the wheel speeds, clipped to the actuators' ctrlrange."""
        data.ctrl[self._actuator_ids] = np.clip(
            [left_radps, right_radps], self._ctrl_low, self._ctrl_high
        )

    def _contacts_with_obstacles(self, data: mujoco.MjData) -> Iterator[tuple[int, int]]:
        """``(robot_geom_id, other_geom_id)`` of each contact of the robot with a non-floor geom.

        A plain loop: the last step has a handful of contacts, so numpy would cost more.
        """
        robot = self._robot_geom_set
        for g1, g2 in data.contact.geom[: data.ncon].tolist():
            if (g1 in robot) != (g2 in robot) and self.floor_geom_id not in (g1, g2):
                yield (g1, g2) if g1 in robot else (g2, g1)

    def collisions(self, data: mujoco.MjData) -> list[tuple[str, str]]:
        """``(robot geom, other geom)`` names of every contact of the robot with a non-floor geom.

        The contacts are those found by the last ``mj_step`` / ``mj_forward``; an unnamed geom is
        reported as ``"geom <id>"``.
        """
        return [
            (geom_label(self.model, mine), geom_label(self.model, other))
            for mine, other in self._contacts_with_obstacles(data)
        ]

    def is_colliding(self, data: mujoco.MjData) -> bool:
        """Whether a contact of the last step joins the robot and a geom other than the floor."""
        return next(self._contacts_with_obstacles(data), None) is not None


def yaw_of_quat(quat: np.ndarray) -> float:
    """Yaw in (-pi, pi] of a quaternion (w, x, y, z): its rotation about +z, projected."""
    w, x, y, z = quat
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def geom_label(model: mujoco.MjModel, geom_id: int) -> str:
    """A geom's name, or ``"geom <id>"`` when it has none."""
    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom_id) or f"geom {geom_id}"
