"""Offscreen top-down pictures and movies of a run, from a MuJoCo scene and a recording.

The scene is rendered headless by ``mujoco.Renderer`` through an orthographic camera looking
straight down (image right = world +x, image up = world +y), with shadows, reflections and
multisampling off. OpenCV then draws on it: the driven path as a line coloured by time (viridis,
dark at the start of the window, yellow at its end), goals as magenta diamonds, event sources as
orange dots (the paper's Figure 4), detections as red rings, the robot's last pose, a scale bar
and a legend.

The OpenGL backend has to be chosen before mujoco is imported: ``choose_gl_backend`` keeps an
existing ``MUJOCO_GL``, else tries ``egl`` then ``osmesa`` (each in a fresh interpreter) and sets
``MUJOCO_GL`` to the first that renders. mujoco and cv2 are imported inside the functions here
only, so importing this module costs nothing.
"""

from __future__ import annotations

import copy
import math
import os
import subprocess
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from csweep_mj.core.files import atomic_write
from csweep_mj.record.reader import Recording
from csweep_mj.record.writer import SCENE_ATTACHMENT_NAME

if TYPE_CHECKING:
    import mujoco

HEADLESS_BACKENDS = ("egl", "osmesa")
"""The backends ``choose_gl_backend`` tries, in order."""

_PROBE_TIMEOUT_S = 120.0
_PROBE_CODE = """
import mujoco
model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size="1"/></worldbody></mujoco>')
renderer = mujoco.Renderer(model, 8, 8)
renderer.update_scene(mujoco.MjData(model))
renderer.render()
renderer.close()
"""
_COLOUR_BINS = 64
"""The path is drawn as this many polylines, one per colour."""
_REFERENCE_SIZE_PX = 1024
"""Overlay sizes in ``OverlayStyle`` are for an image this big and scale with it."""
_CAMERA_CLEARANCE_M = 1.0
RGB = tuple[int, int, int]


class RenderError(ValueError):
    """A picture or movie cannot be made (no GL backend, no scene, no poses, bad window)."""


@dataclass(frozen=True)
class OverlayStyle:
    """How the overlays look; pixel sizes are for a 1024-pixel image and scale with its size."""

    path_width_px: float = 3.0
    """Width of the driven path."""
    path_rgb: RGB | None = None
    """One colour for the whole path (the paper's Figure 4: black), or None to colour it by time
    (viridis)."""
    source_radius_px: float = 9.0
    """Radius of an event source dot."""
    goal_size_px: float = 14.0
    """Size of a goal diamond."""
    detection_radius_px: float = 15.0
    """Radius of a detection ring."""
    robot_radius_px: float = 12.0
    """Radius of the robot marker."""
    source_rgb: RGB = (255, 140, 0)
    """Event sources (orange, as in the paper's Figure 4)."""
    goal_rgb: RGB = (200, 0, 200)
    """Goals."""
    detection_rgb: RGB = (220, 20, 20)
    """Detections."""
    robot_rgb: RGB = (30, 110, 255)
    """The robot."""
    outline_rgb: RGB = (0, 0, 0)
    """Outlines of dots and markers."""
    text_rgb: RGB = (20, 20, 20)
    """Legend and scale bar text."""
    panel_rgb: RGB = (255, 255, 255)
    """Background of the legend and scale bar."""
    font_scale: float = 0.6
    """OpenCV Hershey font scale."""
    scale_bar_fraction: float = 0.2
    """The scale bar is the longest 1, 2 or 5 x 10^k metres within this share of the width."""


@dataclass(frozen=True)
class RenderConfig:
    """How a run is drawn."""

    width_px: int = 1024
    """Image width."""
    height_px: int = 1024
    """Image height."""
    margin_m: float = 0.5
    """Space around the scene and the path."""
    hidden_geom_groups: tuple[int, ...] = ()
    """Geom groups not drawn (e.g. a ceiling)."""
    plane_grid_m: float = 2.0
    """Planes are drawn as quads at least this big (MuJoCo's default grid of a few cm costs
    more than the rest of a house; only point and spot lights shade coarser quads differently)."""
    robot_body: str = "robot"
    """Body whose free joint takes the recorded pose (left where it is when absent)."""
    style: OverlayStyle = field(default_factory=OverlayStyle)
    """Overlay look."""
    video_fps: float = 20.0
    """Frames per second of a movie."""
    video_duration_s: float = 10.0
    """Length of a movie (the window is sped up or slowed down to fit)."""

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            size = getattr(self, name)
            if not 16 <= size <= 8192:
                raise RenderError(f"{name} must be in [16, 8192], got {size}")
        if not self.plane_grid_m > 0:
            raise RenderError(f"plane_grid_m must be > 0, got {self.plane_grid_m}")
        if not self.margin_m >= 0:
            raise RenderError(f"margin_m must be >= 0, got {self.margin_m}")
        if not (self.video_fps > 0 and self.video_duration_s > 0):
            raise RenderError("video_fps and video_duration_s must be > 0")


def probe_gl_backend(backend: str) -> str | None:
    """Renders one frame in a fresh interpreter with ``MUJOCO_GL=backend``.

    Returns:
        None when it rendered, else the last line of its error.
    """
    env = {key: value for key, value in os.environ.items() if key != "PYOPENGL_PLATFORM"}
    env["MUJOCO_GL"] = backend
    try:
        done = subprocess.run(
            [sys.executable, "-c", _PROBE_CODE],
            env=env,
            capture_output=True,
            text=True,
            timeout=_PROBE_TIMEOUT_S,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return f"no frame within {_PROBE_TIMEOUT_S:.0f} s"
    if done.returncode == 0:
        return None
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    return lines[-1] if lines else f"exit code {done.returncode}"


def resolve_gl_backend(
    current: str | None, mujoco_imported: bool, probe: Callable[[str], str | None]
) -> str:
    """Which OpenGL backend mujoco renders with.

    Args:
        current: the ``MUJOCO_GL`` already set, if any (kept as it is).
        mujoco_imported: whether mujoco is imported already (its backend is then fixed).
        probe: renders with a backend, returning None or why it failed.

    Returns:
        The backend: ``current``, else the first of ``HEADLESS_BACKENDS`` that renders, or
        ``"glfw"`` (mujoco's own default) when mujoco was imported without ``MUJOCO_GL``.

    Raises:
        RenderError: no headless backend renders.
    """
    if current:
        return current
    if mujoco_imported:
        return "glfw"
    failures = []
    for backend in HEADLESS_BACKENDS:
        failure = probe(backend)
        if failure is None:
            return backend
        failures.append(f"{backend}: {failure}")
    raise RenderError(
        "no headless OpenGL backend renders ("
        + "; ".join(failures)
        + "): install EGL (libegl1) or OSMesa (libosmesa6), or set MUJOCO_GL"
    )


def choose_gl_backend() -> str:
    """Sets ``MUJOCO_GL`` (unless set) to a headless backend that renders; call before mujoco.

    Returns:
        The backend in use.

    Raises:
        RenderError: neither egl nor osmesa renders.
    """
    backend = resolve_gl_backend(
        os.environ.get("MUJOCO_GL"), "mujoco" in sys.modules, probe_gl_backend
    )
    if "mujoco" not in sys.modules:
        os.environ["MUJOCO_GL"] = backend
    return backend


def _mujoco() -> ModuleType:
    choose_gl_backend()
    import mujoco

    return mujoco


@dataclass(frozen=True)
class TopDownView:
    """The world rectangle an image shows: square pixels, image up = world +y."""

    center_xy_m: tuple[float, float]
    """World point at the image centre."""
    metres_per_px: float
    """Edge of a pixel in metres."""
    width_px: int
    """Image width."""
    height_px: int
    """Image height."""

    @classmethod
    def fit(
        cls, bounds_xy_m: Sequence[float], width_px: int, height_px: int, margin_m: float
    ) -> TopDownView:
        """The smallest view of ``width_px x height_px`` showing ``(xmin, ymin, xmax, ymax)``
        with ``margin_m`` around it."""
        xmin, ymin, xmax, ymax = (float(v) for v in bounds_xy_m)
        span_x = xmax - xmin + 2 * margin_m
        span_y = ymax - ymin + 2 * margin_m
        metres_per_px = max(span_x / width_px, span_y / height_px, 1e-6)
        return cls(
            center_xy_m=(0.5 * (xmin + xmax), 0.5 * (ymin + ymax)),
            metres_per_px=metres_per_px,
            width_px=width_px,
            height_px=height_px,
        )

    @property
    def half_extent_xy_m(self) -> tuple[float, float]:
        """Half the width and half the height of the view, in metres."""
        return 0.5 * self.width_px * self.metres_per_px, 0.5 * self.height_px * self.metres_per_px

    def world_to_px(self, xy_m: np.ndarray) -> np.ndarray:
        """(N, 2) world points to (N, 2) float (column, row) pixel coordinates (pixel centres
        are integers, row 0 at the top)."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        half_w, half_h = self.half_extent_xy_m
        cx, cy = self.center_xy_m
        col = (xy[:, 0] - (cx - half_w)) / self.metres_per_px - 0.5
        row = ((cy + half_h) - xy[:, 1]) / self.metres_per_px - 0.5
        return np.stack([col, row], axis=1)


def scene_bounds_m(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """(6,) ``(xmin, ymin, zmin, xmax, ymax, zmax)`` of every geom but planes, in the world
    frame, for ``data`` after ``mj_forward``.

    Raises:
        RenderError: the model has no geom other than planes.
    """
    mujoco_module = _mujoco()
    solid = np.flatnonzero(model.geom_type != mujoco_module.mjtGeom.mjGEOM_PLANE)
    if solid.size == 0:
        raise RenderError("the scene has no geom other than planes to frame")
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T  # (8, 3)
    aabb = model.geom_aabb[solid]  # (n, 6): local centre, half sizes
    corners_local = aabb[:, None, :3] + signs[None] * aabb[:, None, 3:]  # (n, 8, 3)
    rotations = data.geom_xmat[solid].reshape(-1, 3, 3)
    corners = np.einsum("nij,nkj->nki", rotations, corners_local) + data.geom_xpos[solid, None]
    flat = corners.reshape(-1, 3)
    return np.concatenate([flat.min(axis=0), flat.max(axis=0)])


class TopDownRenderer:
    """Renders a model's scene through an orthographic camera looking straight down.

    Works on a copy of the model (its offscreen buffer resized, multisampling off); use as a
    context manager or call ``close``.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        view: TopDownView,
        z_range_m: tuple[float, float],
        hidden_geom_groups: Sequence[int] = (),
        plane_grid_m: float = 2.0,
    ) -> None:
        """Creates the OpenGL context and the renderer.

        Args:
            model: the scene.
            view: what the image shows.
            z_range_m: (lowest, highest) world z of the scene, to place the clipping planes.
            hidden_geom_groups: geom groups not drawn.
            plane_grid_m: planes are drawn as quads at least this big.

        Raises:
            RenderError: no OpenGL context could be created.
        """
        mj = _mujoco()
        self._view = view
        self._model = copy.deepcopy(model)
        self._model.vis.global_.offwidth = max(view.width_px, self._model.vis.global_.offwidth)
        self._model.vis.global_.offheight = max(view.height_px, self._model.vis.global_.offheight)
        self._model.vis.quality.offsamples = 0
        planes = self._model.geom_type == mj.mjtGeom.mjGEOM_PLANE
        self._model.geom_size[planes, 2] = np.maximum(
            self._model.geom_size[planes, 2], plane_grid_m
        )
        try:
            self._renderer = mj.Renderer(self._model, view.height_px, view.width_px)
        except (RuntimeError, ImportError, AttributeError, OSError, mj.FatalError) as err:
            backend = os.environ.get("MUJOCO_GL", "")
            advice = (
                f"is {view.width_px} x {view.height_px} px more than this GL's framebuffer holds?"
                if backend
                else "set MUJOCO_GL=egl or osmesa before mujoco is imported"
            )
            raise RenderError(
                f"cannot create an OpenGL context (MUJOCO_GL={backend}): {err}; {advice}"
            ) from err
        for flag in (mj.mjtRndFlag.mjRND_SHADOW, mj.mjtRndFlag.mjRND_REFLECTION):
            self._renderer.scene.flags[flag] = 0
        self._option = mj.MjvOption()
        for group in hidden_geom_groups:
            self._option.geomgroup[group] = 0
        zmin_m, zmax_m = min(z_range_m[0], 0.0), z_range_m[1]
        self._camera_z_m = zmax_m + _CAMERA_CLEARANCE_M
        self._far_m = self._camera_z_m - zmin_m + _CAMERA_CLEARANCE_M
        self._camera = mj.MjvCamera()
        self._camera.type = mj.mjtCamera.mjCAMERA_FREE
        self._camera.lookat[:] = (*view.center_xy_m, zmin_m)
        self._camera.distance = self._camera_z_m - zmin_m
        self._camera.azimuth = 90.0
        self._camera.elevation = -90.0

    @property
    def view(self) -> TopDownView:
        """What the image shows."""
        return self._view

    def __enter__(self) -> TopDownRenderer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Frees the OpenGL context."""
        self._renderer.close()

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """The scene in ``data`` seen from above, as (H, W, 3) uint8 RGB (row 0 at the top)."""
        self._renderer.update_scene(data, camera=self._camera, scene_option=self._option)
        _, half_h = self._view.half_extent_xy_m  # the width follows from the aspect ratio
        cx, cy = self._view.center_xy_m
        for gl_camera in self._renderer.scene.camera:
            gl_camera.pos[:] = (cx, cy, self._camera_z_m)
            gl_camera.forward[:] = (0.0, 0.0, -1.0)
            gl_camera.up[:] = (0.0, 1.0, 0.0)
            gl_camera.orthographic = 1
            gl_camera.frustum_center = 0.0
            gl_camera.frustum_bottom = -half_h
            gl_camera.frustum_top = half_h
            gl_camera.frustum_near = 0.5 * _CAMERA_CLEARANCE_M
            gl_camera.frustum_far = self._far_m
        return self._renderer.render()


@dataclass(frozen=True, eq=False)
class Overlay:
    """What is drawn over the scene (world coordinates, simulated seconds)."""

    pose_t_s: np.ndarray
    """(N,) times of the driven path."""
    pose_xy_m: np.ndarray
    """(N, 2) the driven path."""
    pose_yaw_rad: np.ndarray
    """(N,) headings along it."""
    goal_xy_m: np.ndarray
    """(G, 2) goals."""
    source_xy_m: np.ndarray
    """(S, 2) event sources."""
    detection_xy_m: np.ndarray
    """(D, 2) detected events."""
    time_range_s: tuple[float, float]
    """Times that map to the two ends of the colour scale."""
    team: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    """A team's robots 1, 2, ...: each one's driven path (K, 2) and headings (K,). With a
    team every robot's path is drawn in its own colour (``TEAM_RGB``), with a legend row each."""

    @classmethod
    def from_recording(cls, recording: Recording) -> Overlay:
        """The overlay of a whole recording (cut it first with ``Recording.between``)."""
        t = recording.pose_t_s
        return cls(
            pose_t_s=t,
            pose_xy_m=recording.pose_xy_m,
            pose_yaw_rad=recording.pose_yaw_rad,
            goal_xy_m=np.concatenate([recording.goal_xy_m, *(r.goal_xy_m for r in recording.team)]),
            source_xy_m=recording.source_xy_m,
            detection_xy_m=recording.detection_xy_m,
            time_range_s=(float(t[0]), float(t[-1])) if len(t) else (0.0, 0.0),
            team=tuple((r.pose_xy_m, r.pose_yaw_rad) for r in recording.team),
        )


TEAM_RGB: tuple[RGB, ...] = (
    (31, 119, 180),
    (214, 39, 40),
    (44, 160, 44),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (23, 190, 207),
)
"""Each robot's colour in a team's picture (matplotlib's tab10, less its orange and olive: the
sources are orange), robot k in ``TEAM_RGB[k % 8]``."""


def viridis_rgb(fraction: np.ndarray) -> np.ndarray:
    """(N,) values in [0, 1] to (N, 3) uint8 RGB colours of OpenCV's viridis map."""
    import cv2

    levels = np.clip(np.round(np.asarray(fraction) * 255), 0, 255).astype(np.uint8)
    lut_bgr = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(-1, 1), cv2.COLORMAP_VIRIDIS)
    return lut_bgr[levels, 0, ::-1]


def _fixed_point(px: np.ndarray, shift: int) -> np.ndarray:
    return np.round(px * (1 << shift)).astype(np.int32)


_SHIFT = 4
"""Sub-pixel bits of OpenCV drawing coordinates."""


def draw_overlay(
    image_rgb: np.ndarray, view: TopDownView, overlay: Overlay, style: OverlayStyle, title: str = ""
) -> np.ndarray:
    """The image with the path, goals, detections, sources, robot, scale bar and legend drawn.

    Args:
        image_rgb: (H, W, 3) uint8 RGB, the scene (left unchanged).
        view: what the image shows.
        overlay: what to draw.
        style: how it looks.
        title: first line of the legend (e.g. the time of a movie frame).

    Returns:
        A new (H, W, 3) uint8 RGB image.
    """
    import cv2

    out = np.ascontiguousarray(image_rgb).copy()
    scale = min(view.width_px, view.height_px) / _REFERENCE_SIZE_PX

    def size(px: float) -> int:
        return max(1, round(px * scale))

    def fixed_radius(px: float) -> int:
        return max(1 << _SHIFT, round(px * scale * (1 << _SHIFT)))

    path_px = view.world_to_px(overlay.pose_xy_m)
    if overlay.team:  # each robot's path in its own colour
        paths = [(overlay.pose_xy_m, overlay.pose_yaw_rad), *overlay.team]
        for k, (xy_m, _) in enumerate(paths):
            if len(xy_m) >= 2:
                points = _fixed_point(view.world_to_px(xy_m), _SHIFT)
                width = size(style.path_width_px)
                rgb = TEAM_RGB[k % len(TEAM_RGB)]
                cv2.polylines(out, [points], False, rgb, width, cv2.LINE_AA, _SHIFT)
    elif len(path_px) >= 2 and style.path_rgb is not None:
        cv2.polylines(
            out,
            [_fixed_point(path_px, _SHIFT)],
            False,
            style.path_rgb,
            size(style.path_width_px),
            cv2.LINE_AA,
            _SHIFT,
        )
    elif len(path_px) >= 2:
        t0, t1 = overlay.time_range_s
        fraction = (overlay.pose_t_s[:-1] - t0) / max(t1 - t0, 1e-9)
        bins = np.clip((fraction * _COLOUR_BINS).astype(np.int64), 0, _COLOUR_BINS - 1)
        colours = viridis_rgb((np.arange(_COLOUR_BINS) + 0.5) / _COLOUR_BINS).tolist()
        starts = np.flatnonzero(np.diff(bins, prepend=-1))
        ends = np.append(starts[1:], len(bins))
        points = _fixed_point(path_px, _SHIFT)
        for start, end in zip(starts, ends, strict=True):
            cv2.polylines(
                out,
                [points[start : end + 1]],
                False,
                colours[bins[start]],
                size(style.path_width_px),
                cv2.LINE_AA,
                _SHIFT,
            )
    for goal in _fixed_point(view.world_to_px(overlay.goal_xy_m), 0):
        _diamond(out, goal, size(style.goal_size_px), style.goal_rgb, style.outline_rgb)
    ring_px = fixed_radius(style.detection_radius_px)
    for event in _fixed_point(view.world_to_px(overlay.detection_xy_m), _SHIFT):
        cv2.circle(out, event, ring_px, style.detection_rgb, size(3), cv2.LINE_AA, _SHIFT)
    dot_px = fixed_radius(style.source_radius_px)
    for source in _fixed_point(view.world_to_px(overlay.source_xy_m), _SHIFT):
        cv2.circle(out, source, dot_px, style.source_rgb, -1, cv2.LINE_AA, _SHIFT)
        cv2.circle(out, source, dot_px, style.outline_rgb, size(1.5), cv2.LINE_AA, _SHIFT)
    if len(path_px):
        yaw_rad = float(overlay.pose_yaw_rad[-1])
        _robot(out, path_px[-1], yaw_rad, size(style.robot_radius_px), style)
    for k, (xy_m, yaw) in enumerate(overlay.team, start=1):
        if len(xy_m):
            rgb = TEAM_RGB[k % len(TEAM_RGB)]
            robot_px = view.world_to_px(xy_m[-1:])[0]
            _robot(out, robot_px, float(yaw[-1]), size(style.robot_radius_px), style, rgb)
    _scale_bar(out, view, style, scale)
    _legend(out, overlay, style, scale, title)
    return out


def _diamond(
    image: np.ndarray, centre: np.ndarray, size_px: int, rgb: RGB, outline_rgb: RGB
) -> None:
    import cv2

    cx, cy = int(centre[0]), int(centre[1])
    half = max(1, size_px // 2)
    corners = np.array([[cx, cy - half], [cx + half, cy], [cx, cy + half], [cx - half, cy]])
    cv2.fillPoly(image, [corners.astype(np.int32)], rgb, cv2.LINE_AA)
    cv2.polylines(image, [corners.astype(np.int32)], True, outline_rgb, 1, cv2.LINE_AA)


def _robot(
    image: np.ndarray,
    centre_px: np.ndarray,
    yaw_rad: float,
    radius_px: int,
    style: OverlayStyle,
    rgb: RGB | None = None,
) -> None:
    import cv2

    centre = _fixed_point(centre_px, _SHIFT)
    tip = _fixed_point(
        centre_px + 1.6 * radius_px * np.array([math.cos(yaw_rad), -math.sin(yaw_rad)]), _SHIFT
    )
    radius = radius_px << _SHIFT
    cv2.circle(image, centre, radius, rgb or style.robot_rgb, -1, cv2.LINE_AA, _SHIFT)
    cv2.circle(image, centre, radius, style.outline_rgb, 1, cv2.LINE_AA, _SHIFT)
    cv2.line(image, centre, tip, style.outline_rgb, max(1, radius_px // 4), cv2.LINE_AA, _SHIFT)


def nice_length_m(max_m: float) -> float:
    """The longest 1, 2 or 5 x 10^k not above ``max_m`` (> 0)."""
    if not max_m > 0:
        raise RenderError(f"a scale bar needs a positive length, got {max_m}")
    base = 10.0 ** math.floor(math.log10(max_m))
    return next((m * base for m in (5.0, 2.0) if m * base <= max_m * (1 + 1e-9)), base)


def _text_size(text: str, font_scale: float, thickness: int) -> tuple[int, int]:
    import cv2

    (width, height), baseline = cv2.getTextSize(
        text, cv2.FONT_HERSHEY_SIMPLEX, font_scale, thickness
    )
    return width, height + baseline


def _scale_bar(image: np.ndarray, view: TopDownView, style: OverlayStyle, scale: float) -> None:
    import cv2

    length_m = nice_length_m(style.scale_bar_fraction * view.width_px * view.metres_per_px)
    length_px = round(length_m / view.metres_per_px)
    font_scale, thickness = style.font_scale * max(scale, 0.5), max(1, round(scale))
    label = f"{length_m:g} m"
    text_w, text_h = _text_size(label, font_scale, thickness)
    pad = max(4, round(8 * scale))
    bar_h = max(3, round(6 * scale))
    x0, y1 = pad * 2, view.height_px - pad * 2
    panel_w = max(length_px, text_w) + 2 * pad
    panel_h = text_h + bar_h + 3 * pad
    cv2.rectangle(image, (x0 - pad, y1 - panel_h), (x0 - pad + panel_w, y1), style.panel_rgb, -1)
    cv2.rectangle(image, (x0, y1 - pad - bar_h), (x0 + length_px, y1 - pad), style.text_rgb, -1)
    cv2.putText(
        image,
        label,
        (x0, y1 - 2 * pad - bar_h),
        cv2.FONT_HERSHEY_SIMPLEX,
        font_scale,
        style.text_rgb,
        thickness,
        cv2.LINE_AA,
    )


def _legend(
    image: np.ndarray, overlay: Overlay, style: OverlayStyle, scale: float, title: str
) -> None:
    import cv2

    font_scale, thickness = style.font_scale * max(scale, 0.5), max(1, round(scale))
    t0, t1 = overlay.time_range_s
    rows = [
        ("path", f"path, {t0:.0f} s to {t1:.0f} s"),
        *((f"team {k}", f"robot {k}'s path") for k in range(1, len(overlay.team) + 1)),
        ("source", "event source"),
        ("goal", "goal"),
        ("detection", "detection"),
        ("robot", "robot (last pose)"),
    ]
    if title:
        rows.insert(0, ("title", title))
    if overlay.team:  # robot 0's row names it as the others' do
        rows[rows.index(("path", f"path, {t0:.0f} s to {t1:.0f} s"))] = (
            "path",
            f"robot 0's path, {t0:.0f} s to {t1:.0f} s",
        )
    pad = max(4, round(8 * scale))
    swatch_w = max(12, round(40 * scale))
    text_sizes = [_text_size(text, font_scale, thickness) for _, text in rows]
    row_h = max(h for _, h in text_sizes) + pad
    panel_w = swatch_w + 3 * pad + max(w for w, _ in text_sizes)
    panel_h = row_h * len(rows) + pad
    x1 = image.shape[1] - 2 * pad
    x0, y0 = x1 - panel_w, 2 * pad
    cv2.rectangle(image, (x0, y0), (x1, y0 + panel_h), style.panel_rgb, -1)
    cv2.rectangle(image, (x0, y0), (x1, y0 + panel_h), style.outline_rgb, 1)
    for i, (kind, text) in enumerate(rows):
        mid_y = y0 + pad + i * row_h + row_h // 2
        sx0, sx1 = x0 + pad, x0 + pad + swatch_w
        centre = np.array([(sx0 + sx1) // 2, mid_y])
        if kind.startswith("team") or (kind == "path" and overlay.team):
            k = int(kind.split()[1]) if kind.startswith("team") else 0
            band = max(2, round(6 * scale))
            image[mid_y - band // 2 : mid_y - band // 2 + band, sx0:sx1] = TEAM_RGB[k % 8]
        elif kind == "path":
            if style.path_rgb is not None:
                gradient = np.tile(np.array(style.path_rgb, dtype=np.uint8), (swatch_w, 1))
            else:
                gradient = viridis_rgb(np.linspace(0, 1, swatch_w))
            band = max(2, round(6 * scale))
            image[mid_y - band // 2 : mid_y - band // 2 + band, sx0:sx1] = gradient[None, :, :]
        elif kind == "source":
            radius = max(2, round(style.source_radius_px * scale))
            cv2.circle(image, tuple(centre), radius, style.source_rgb, -1, cv2.LINE_AA)
            cv2.circle(image, tuple(centre), radius, style.outline_rgb, 1, cv2.LINE_AA)
        elif kind == "goal":
            size_px = max(3, round(style.goal_size_px * scale))
            _diamond(image, centre, size_px, style.goal_rgb, style.outline_rgb)
        elif kind == "detection":
            radius = max(3, round(0.6 * style.detection_radius_px * scale))
            cv2.circle(image, tuple(centre), radius, style.detection_rgb, max(1, round(2 * scale)))
        elif kind == "robot":
            _robot(
                image,
                centre.astype(np.float64),
                0.0,
                max(3, round(0.6 * style.robot_radius_px * scale)),
                style,
            )
        text_x = sx1 + pad if kind != "title" else sx0
        cv2.putText(
            image,
            text,
            (text_x, mid_y + text_sizes[i][1] // 3),
            cv2.FONT_HERSHEY_SIMPLEX,
            font_scale,
            style.text_rgb,
            thickness,
            cv2.LINE_AA,
        )


def compile_scene(recording: Recording) -> mujoco.MjModel:
    """The MuJoCo model of the scene attached to a recording.

    Raises:
        RenderError: the recording has no scene attachment, or it does not compile.
    """
    mj = _mujoco()
    if recording.scene_xml is None:
        raise RenderError(f"{recording.path} has no scene attachment ({SCENE_ATTACHMENT_NAME})")
    try:
        return mj.MjModel.from_xml_string(recording.scene_xml, dict(recording.scene_assets))
    except ValueError as err:
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else repr(err)
        raise RenderError(
            f"the scene attached to {recording.path} does not compile: {first_line}"
        ) from err


def place_robot(
    model: mujoco.MjModel, data: mujoco.MjData, body: str, x_m: float, y_m: float, yaw_rad: float
) -> bool:
    """Puts ``body``'s free joint at (x, y) with heading ``yaw_rad`` (height kept) and runs
    ``mj_forward``.

    Returns:
        Whether the model has such a body with a free joint (nothing is changed otherwise).
    """
    mj = _mujoco()
    body_id = mj.mj_name2id(model, mj.mjtObj.mjOBJ_BODY, body)
    if body_id < 0 or model.body_jntnum[body_id] < 1:
        return False
    joint = model.body_jntadr[body_id]
    if model.jnt_type[joint] != mj.mjtJoint.mjJNT_FREE:
        return False
    address = model.jnt_qposadr[joint]
    data.qpos[address : address + 2] = (x_m, y_m)
    data.qpos[address + 3 : address + 7] = (
        math.cos(0.5 * yaw_rad),
        0.0,
        0.0,
        math.sin(0.5 * yaw_rad),
    )
    mj.mj_forward(model, data)
    return True


def place_cubicle(model: mujoco.MjModel, data: mujoco.MjData, recording: Recording) -> bool:
    """Puts the mocap body ``cubicle`` at the recording's cubicle pose (its run metadata; the
    attached scene holds the file's pose) and runs ``mj_forward``.

    Returns:
        Whether there was a cubicle and a finite pose to put it at (nothing changed otherwise).
    """
    mj = _mujoco()
    body_id = mj.mj_name2id(model, mj.mjtObj.mjOBJ_BODY, "cubicle")
    text = recording.run_metadata.get("cubicle_pose", "")
    try:
        x_m, y_m, yaw_rad = (float(v) for v in text.split())
    except ValueError:
        return False
    mocap_id = model.body_mocapid[body_id] if body_id >= 0 else -1
    if mocap_id < 0 or not all(math.isfinite(v) for v in (x_m, y_m, yaw_rad)):
        return False
    data.mocap_pos[mocap_id, :2] = (x_m, y_m)
    data.mocap_quat[mocap_id] = (math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad))
    mj.mj_forward(model, data)
    return True


@dataclass
class _Stage:
    """A recording's scene, ready to render frames of."""

    model: mujoco.MjModel
    data: mujoco.MjData
    view: TopDownView
    z_range_m: tuple[float, float]
    robot_movable: bool


def _window(recording: Recording, from_s: float | None, to_s: float | None) -> Recording:
    window = recording.between(from_s, to_s)
    if len(window.pose_t_s) == 0:
        span = f"{recording.pose_t_s[0]:g} s to {recording.pose_t_s[-1]:g} s"
        raise RenderError(
            f"no robot poses between {from_s if from_s is not None else '-inf'} s and "
            f"{to_s if to_s is not None else 'inf'} s (the recording spans {span})"
        )
    return window


def _stage(recording: Recording, window: Recording, config: RenderConfig) -> _Stage:
    mj = _mujoco()
    model = compile_scene(recording)
    data = mj.MjData(model)
    mj.mj_forward(model, data)
    place_cubicle(model, data, recording)
    x_m, y_m = window.pose_xy_m[-1]
    robot_movable = place_robot(
        model, data, config.robot_body, float(x_m), float(y_m), float(window.pose_yaw_rad[-1])
    )
    for k, track in enumerate(window.team, start=1):  # a team's robots where they ended
        if len(track.pose_t_s):
            (x_m, y_m), yaw = track.pose_xy_m[-1], float(track.pose_yaw_rad[-1])
            place_robot(model, data, f"robot{k}/{config.robot_body}", float(x_m), float(y_m), yaw)
    bounds = scene_bounds_m(model, data)
    points = np.concatenate(
        [
            window.pose_xy_m,
            *(track.pose_xy_m for track in window.team),
            window.source_xy_m,
            bounds[[0, 1, 3, 4]].reshape(2, 2),
        ]
    )
    xy_bounds = (*points.min(axis=0), *points.max(axis=0))
    view = TopDownView.fit(xy_bounds, config.width_px, config.height_px, config.margin_m)
    return _Stage(model, data, view, (float(bounds[2]), float(bounds[5])), robot_movable)


def _renderer(stage: _Stage, config: RenderConfig) -> TopDownRenderer:
    return TopDownRenderer(
        stage.model, stage.view, stage.z_range_m, config.hidden_geom_groups, config.plane_grid_m
    )


def render_recording(
    recording: Recording,
    *,
    from_s: float | None = None,
    to_s: float | None = None,
    config: RenderConfig | None = None,
    title: str = "",
) -> np.ndarray:
    """A top-down picture of a run from its recording alone (the scene from its attachment).

    Args:
        recording: the run.
        from_s: start of the window drawn (simulated seconds), None for the start.
        to_s: end of the window drawn, None for the end.
        config: size and look; the defaults when None.
        title: first line of the legend.

    Returns:
        (H, W, 3) uint8 RGB.

    Raises:
        RenderError: no poses in the window, no scene, or no OpenGL.
    """
    config = config if config is not None else RenderConfig()
    window = _window(recording, from_s, to_s)
    stage = _stage(recording, window, config)
    with _renderer(stage, config) as renderer:
        scene_rgb = renderer.render(stage.data)
    overlay = Overlay.from_recording(window)
    return draw_overlay(scene_rgb, stage.view, overlay, config.style, title)


def write_png(path: str | Path, image_rgb: np.ndarray) -> Path:
    """Writes an (H, W, 3) uint8 RGB image as PNG, whole or not at all (``atomic_write``: a
    failed write leaves an earlier file as it was).

    Raises:
        RenderError: the image cannot be encoded.
        OSError: the file cannot be written (it names the file).
    """
    import cv2

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise RenderError(f"{path} must end in .png")
    encoded, png = cv2.imencode(".png", np.ascontiguousarray(image_rgb[:, :, ::-1]))
    if not encoded:
        raise RenderError(f"cannot encode the image for {path}")
    atomic_write(path, lambda handle: handle.write(png.tobytes()))
    return path


def _path_so_far(
    t_s: np.ndarray, xy_m: np.ndarray, yaw_rad: np.ndarray, frame_t: float
) -> tuple[np.ndarray, np.ndarray]:
    """A robot's recorded path up to ``frame_t``, ending where it was then (interpolated
    between poses): (K + 1, 2) positions and (K + 1,) headings (empty without poses)."""
    if len(t_s) == 0:
        return xy_m, yaw_rad
    last = int(np.searchsorted(t_s, frame_t, side="right"))
    x_m = float(np.interp(frame_t, t_s, xy_m[:, 0]))
    y_m = float(np.interp(frame_t, t_s, xy_m[:, 1]))
    yaw = float(yaw_rad[max(last - 1, 0)])
    return np.vstack([xy_m[:last], [[x_m, y_m]]]), np.append(yaw_rad[:last], yaw)


def write_video(
    recording: Recording,
    path: str | Path,
    *,
    from_s: float | None = None,
    to_s: float | None = None,
    config: RenderConfig | None = None,
    progress: Callable[[int], None] | None = None,
) -> int:
    """Writes an MP4 (mp4v) movie of the run from its recorded poses.

    The window is played in ``config.video_duration_s`` at ``config.video_fps``; each frame
    shows the path so far, the detections so far, the sources, and the robot where it was (a
    team's: every robot, its path in its own colour, and each one's latest goal). The
    movie is written beside ``path`` under a temporary name and renamed into place at the end.
    ``progress`` is called with the frames written so far.

    Returns:
        The number of frames written.

    Raises:
        RenderError: as ``render_recording``, or the movie cannot be written.
    """
    import cv2

    config = config if config is not None else RenderConfig()
    window = _window(recording, from_s, to_s)
    stage = _stage(recording, window, config)
    t = window.pose_t_s
    frame_count = max(1, round(config.video_duration_s * config.video_fps))
    frame_times = np.linspace(t[0], t[-1], frame_count)
    full = Overlay.from_recording(window)
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    writer = cv2.VideoWriter(
        str(tmp),
        cv2.VideoWriter_fourcc(*"mp4v"),
        config.video_fps,
        (config.width_px, config.height_px),
    )
    if not writer.isOpened():
        tmp.unlink(missing_ok=True)
        raise RenderError(f"cannot write the movie {path}")
    try:
        with _renderer(stage, config) as renderer:
            scene_rgb = None
            for done, frame_t in enumerate(frame_times, start=1):
                last = int(np.searchsorted(t, frame_t, side="right"))
                path_xy, path_yaw = _path_so_far(t, window.pose_xy_m, window.pose_yaw_rad, frame_t)
                team = [
                    _path_so_far(r.pose_t_s, r.pose_xy_m, r.pose_yaw_rad, frame_t)
                    for r in window.team
                ]
                if scene_rgb is None or stage.robot_movable:
                    bodies = [config.robot_body]
                    bodies += [f"robot{k}/{config.robot_body}" for k in range(1, len(team) + 1)]
                    tracks = [(path_xy, path_yaw), *team]
                    for body, (xy_m, yaw_rad) in zip(bodies, tracks, strict=True):
                        if len(xy_m):
                            x_m, y_m = (float(v) for v in xy_m[-1])
                            place_robot(stage.model, stage.data, body, x_m, y_m, float(yaw_rad[-1]))
                    scene_rgb = renderer.render(stage.data)
                seen = window.detection_detected_s <= frame_t
                goals = [window.goal_xy_m[window.goal_t_s <= frame_t][-1:]]
                goals += [r.goal_xy_m[r.goal_t_s <= frame_t][-1:] for r in window.team]
                overlay = Overlay(
                    pose_t_s=np.append(t[:last], frame_t),
                    pose_xy_m=path_xy,
                    pose_yaw_rad=path_yaw,
                    goal_xy_m=np.concatenate(goals),
                    source_xy_m=full.source_xy_m,
                    detection_xy_m=window.detection_xy_m[seen],
                    time_range_s=full.time_range_s,
                    team=tuple(team),
                )
                frame = draw_overlay(
                    scene_rgb, stage.view, overlay, config.style, title=f"t = {frame_t:.1f} s"
                )
                writer.write(np.ascontiguousarray(frame[:, :, ::-1]))
                if progress is not None:
                    progress(done)
        writer.release()
        os.replace(tmp, path)
    finally:
        writer.release()
        tmp.unlink(missing_ok=True)
    return frame_count
