"""Gymnasium ids for the worlds, registered by ``import csweep_mj``.

* ``gymnasium.make("csweep/Grid-v0", events="periodic", bound=1, instance=0)``: the gridworld
  (``grid_env``); render modes ``ansi`` and ``rgb_array``.
* ``gymnasium.make("csweep/House-v0", scene="house_default")``: the MuJoCo house under physics
  (``house_env``); render mode ``rgb_array``, a top-down picture through MuJoCo's offscreen
  renderer (headless: ``MUJOCO_GL=egl`` or ``osmesa``, chosen as for ``csweep render``).

Both return the world wrapped in ``core.gym_conventions.GymConventions``: an ``int8``
``action_mask``, infos of one size (so that ``gymnasium.make_vec`` works in ``sync`` and
``async`` mode; ``ragged_info=True`` keeps the world's per-step lists), and ``time_limit_s``,
the simulated seconds of a run. Gymnasium's ``max_episode_steps`` counts decisions. Each
decision's reward is the paper's telescoping reward, so the return of a run of ``n`` decisions
is ``n * phi_n / t_n - phi_1 / t_1``: about ``n`` times the run's detections per second, not the
detections themselves (``info["detections_total"]``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

GRID_ID = "csweep/Grid-v0"
HOUSE_ID = "csweep/House-v0"


def register_envs() -> None:
    """Registers ``GRID_ID`` and ``HOUSE_ID`` with Gymnasium (once; nothing is imported)."""
    from gymnasium.envs.registration import register, registry

    for env_id, entry_point in ((GRID_ID, "grid_env"), (HOUSE_ID, "house_env")):
        if env_id not in registry:
            register(id=env_id, entry_point=f"csweep_mj.envs:{entry_point}")


def grid_env(
    events: str = "periodic",
    bound: int | None = 1,
    instance: int = 0,
    *,
    map_path: str | Path | None = None,
    time_limit_s: float = math.inf,
    render_mode: str | None = None,
    ragged_info: bool = False,
    **spec: Any,
) -> gym.Env:
    """The gridworld of the paper, as ``csweep/Grid-v0``.

    Args:
        events: "binomial", "periodic" or "person".
        bound: most pending events per cell (None: unbounded).
        instance: the instance seed (event places and rates).
        map_path: a map file or a shipped map's name (None: house20).
        time_limit_s: simulated seconds of a run (``inf``: never truncated).
        render_mode: "ansi", "rgb_array" or None.
        ragged_info: keep the world's per-step info lists (no vector env then).
        **spec: other fields of ``GridWorldSpec`` (``lifetime_s``, ``person_channel``, ...).
    """
    from csweep_mj.core.gridworld import GridWorldSpec
    from csweep_mj.core.gym_conventions import GymConventions
    from csweep_mj.paths import resolve_shipped

    path = None if map_path is None else str(resolve_shipped("maps", str(map_path)))
    world = GridWorldSpec(
        events=events, bound=bound, instance=instance, map_path=path, **spec
    ).make()
    if render_mode is not None and render_mode not in world.metadata["render_modes"]:
        raise ValueError(f"render_mode {render_mode!r}: one of {world.metadata['render_modes']}")
    world.render_mode = render_mode
    return GymConventions(world, time_limit_s=time_limit_s, ragged_info=ragged_info)


def house_env(
    scene: str | Path = "house_default",
    *,
    cubicle: tuple[float, float, float] | None = None,
    event_instance: int = 0,
    config: Any = None,
    time_limit_s: float = math.inf,
    render_mode: str | None = None,
    render_size_px: int = 480,
    ragged_info: bool = False,
    robots: int = 1,
    team_channel: bool = False,
) -> gym.Env:
    """The MuJoCo house under physics, as ``csweep/House-v0``.

    Args:
        scene: a scene file or a shipped scene's name (``csweep list scenes``).
        cubicle: ``(x_m, y_m, yaw_deg)`` of the cubicle (None: where the scene has it).
        event_instance: seed of drawn sources (scenes that declare none).
        config: a ``HouseConfig`` (None: the defaults).
        time_limit_s: simulated seconds of a run (``inf``: never truncated).
        render_mode: "rgb_array" or None.
        render_size_px: edge of the square ``rgb_array`` picture.
        ragged_info: keep the world's per-step info lists (no vector env then).
        robots: robots sweeping together (beyond the paper; ``csweep_mj.sim.team_house``: each
            step is the decision of the robot in ``info["robot"]``).
        team_channel: a team's observation channel of the other robots' cells and goals.
    """
    from csweep_mj.core.gym_conventions import GymConventions
    from csweep_mj.paths import resolve_shipped
    from csweep_mj.sim.house_env import HouseWorld
    from csweep_mj.sim.scene import Pose2D, load_scene
    from csweep_mj.sim.team_house import TeamHouseWorld

    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode {render_mode!r}: the house renders rgb_array only")
    pose = None if cubicle is None else Pose2D(cubicle[0], cubicle[1], math.radians(cubicle[2]))
    path = resolve_shipped("scenes", str(scene))
    scene = load_scene(path, cubicle_pose=pose, robots=robots)
    world = (
        HouseWorld(scene, config, event_instance)
        if robots == 1
        else TeamHouseWorld(scene, robots, config, event_instance, team_channel)
    )
    if render_mode is not None:
        world = HouseTopDown(world, render_size_px)
    return GymConventions(world, time_limit_s=time_limit_s, ragged_info=ragged_info)


class HouseTopDown(gym.Wrapper):
    """The house with ``render_mode="rgb_array"``: the scene as it is now, seen from straight
    above through MuJoCo's offscreen renderer (``record.render.TopDownRenderer``), the robot
    where the physics has it and the cubicle where it stands.

    Args:
        env: a ``HouseWorld``.
        size_px: edge of the square picture.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 1}  # noqa: RUF012

    def __init__(self, env: gym.Env, size_px: int) -> None:
        super().__init__(env)
        env.unwrapped.render_mode = "rgb_array"
        self._size_px = size_px
        self._renderer: Any = None

    def render(self) -> np.ndarray:
        """(size_px, size_px, 3) uint8 RGB, image up = world +y."""
        from csweep_mj.record.render import TopDownRenderer, TopDownView, scene_bounds_m

        scene = self.env.unwrapped.scene
        if self._renderer is None:
            bounds = scene_bounds_m(scene.model, scene.data)
            view = TopDownView.fit(bounds[[0, 1, 3, 4]], self._size_px, self._size_px, 0.5)
            self._renderer = TopDownRenderer(scene.model, view, (bounds[2], bounds[5]))
        return self._renderer.render(scene.data)

    def close(self) -> None:
        """Frees the renderer's OpenGL context, then closes the world."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()
