"""Offscreen top-down rendering: camera geometry, overlays on the pixels, windows, movies."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from csweep_mj.record.reader import Recording, read_recording
from csweep_mj.record.render import (
    HEADLESS_BACKENDS,
    OverlayStyle,
    RenderConfig,
    RenderError,
    TopDownRenderer,
    TopDownView,
    choose_gl_backend,
    compile_scene,
    nice_length_m,
    place_robot,
    render_recording,
    resolve_gl_backend,
    scene_bounds_m,
    viridis_rgb,
    write_png,
    write_video,
)
from csweep_mj.record.writer import EventSource, RunMetadata, RunRecorder

ROOM_XML = """
<mujoco model="test_room">
  <visual><headlight ambient="0.4 0.4 0.4" diffuse="0.4 0.4 0.4" specular="0 0 0"/></visual>
  <worldbody>
    <geom name="floor" type="plane" size="6 6 0.1" rgba="0.7 0.7 0.7 1"/>
    <geom name="wall_s" type="box" pos="0 -5 0.5" size="5 0.1 0.5" rgba="0.2 0.2 0.2 1"/>
    <geom name="wall_n" type="box" pos="0 5 0.5" size="5 0.1 0.5" rgba="0.2 0.2 0.2 1"/>
    <geom name="wall_w" type="box" pos="-5 0 0.5" size="0.1 5 0.5" rgba="0.2 0.2 0.2 1"/>
    <geom name="wall_e" type="box" pos="5 0 0.5" size="0.1 5 0.5" rgba="0.2 0.2 0.2 1"/>
    <geom name="marker" type="box" pos="2 3 0.2" size="0.5 0.25 0.2" rgba="0 1 0 1"
          material="flat"/>
    <site name="event_source_a" pos="-3 -3 0.05" size="0.1"/>
    <body name="robot" pos="0 0 0.1">
      <freejoint/>
      <geom type="cylinder" size="0.25 0.1" rgba="0 0 1 1"/>
    </body>
  </worldbody>
  <asset><material name="flat" emission="1" specular="0" shininess="0"/></asset>
</mujoco>
"""
SOURCES_XY_M = {0: (-3.0, -3.0), 1: (3.0, -2.0)}
LAP_S = 60.0
RADIUS_M = 3.5


@pytest.fixture(scope="module", autouse=True)
def gl_backend() -> str:
    """mujoco renders headless only if its backend is chosen before it is imported."""
    backend = choose_gl_backend()
    if backend not in HEADLESS_BACKENDS:
        pytest.fail(
            f"mujoco was imported with MUJOCO_GL={backend!r} before these tests ran: "
            "set MUJOCO_GL=egl (tests/conftest.py) before anything imports mujoco"
        )
    return backend


def lap_xy(t_s: float) -> tuple[float, float]:
    angle = 2 * math.pi * t_s / LAP_S
    return RADIUS_M * math.cos(angle), RADIUS_M * math.sin(angle)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Recording:
    """One lap of the room, counter-clockwise from (3.5, 0), with goals and a detection."""
    path = tmp_path_factory.mktemp("render") / "lap.mcap"
    metadata = RunMetadata(
        scene_file="test_room.xml",
        scene_xml=ROOM_XML,
        cubicle_pose=(0.0, 0.0, 0.0),
        policy="lap",
        policy_card="",
        seed=0,
        command_line="test",
    )
    with RunRecorder(path, metadata) as recorder:
        recorder.log_scene(0.0, [], [EventSource(i, *xy) for i, xy in SOURCES_XY_M.items()])
        for step in range(round(LAP_S * 10) + 1):
            t_s = step / 10
            angle = 2 * math.pi * t_s / LAP_S
            recorder.log_pose(t_s, *lap_xy(t_s), angle + math.pi / 2)
            if step % 150 == 0:
                recorder.log_goal(t_s, step, lap_xy(t_s + 7.5), 1.0)
            if step == 300:
                recorder.log_detection(
                    t_s, event_id=0, source_id=0, occurred_s=10.0, xy_m=SOURCES_XY_M[0]
                )
    return read_recording(path)


@pytest.fixture(scope="module")
def picture(recording: Recording) -> tuple[np.ndarray, TopDownView]:
    config = RenderConfig(width_px=512, height_px=512)
    image = render_recording(recording, config=config)
    model = compile_scene(recording)
    import mujoco

    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    bounds = scene_bounds_m(model, data)
    view = TopDownView.fit(bounds[[0, 1, 3, 4]], 512, 512, config.margin_m)
    return image, view


def test_render_writes_a_png_of_the_room_path_and_sources(picture, tmp_path):
    image, _ = picture
    path = write_png(tmp_path / "lap.png", image)
    back = cv2.imread(str(path))[:, :, ::-1]
    np.testing.assert_array_equal(back, image)
    assert image.shape == (512, 512, 3) and image.dtype == np.uint8


def test_event_sources_are_orange_dots_at_their_positions(picture):
    image, view = picture
    orange = np.array(OverlayStyle().source_rgb)
    for xy in SOURCES_XY_M.values():
        col, row = np.round(view.world_to_px(np.array([xy]))[0]).astype(int)
        patch = image[row - 1 : row + 2, col - 1 : col + 2].reshape(-1, 3).astype(int)
        assert np.abs(patch - orange).max() <= 2, patch


def test_the_path_is_drawn_in_the_colour_of_its_time(picture):
    image, view = picture
    for t_s in (5.0, 20.0, 40.0, 55.0):  # away from goals (every 15 s) and sources
        col, row = np.round(view.world_to_px(np.array([lap_xy(t_s)]))[0]).astype(int)
        expected = viridis_rgb(np.array([t_s / LAP_S]))[0].astype(int)
        patch = image[row - 1 : row + 2, col - 1 : col + 2].reshape(-1, 3).astype(int)
        distance = np.abs(patch - expected).sum(axis=1)
        assert distance.min() <= 30, (t_s, patch, expected)
    start = viridis_rgb(np.array([0.0]))[0].astype(int)
    end = viridis_rgb(np.array([1.0]))[0].astype(int)
    assert np.abs(start - end).sum() > 200  # the colours tell start from end


def test_the_camera_maps_world_metres_onto_the_pixels_the_overlay_uses(recording):
    import mujoco

    model = compile_scene(recording)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    bounds = scene_bounds_m(model, data)
    view = TopDownView.fit(bounds[[0, 1, 3, 4]], 400, 300, 0.25)
    with TopDownRenderer(model, view, (bounds[2], bounds[5])) as renderer:
        image = renderer.render(data)
    green = (image[:, :, 0] < 30) & (image[:, :, 1] > 230) & (image[:, :, 2] < 30)
    rows, cols = np.nonzero(green)
    col, row = view.world_to_px(np.array([[2.0, 3.0]]))[0]  # the marker box's centre
    assert abs(cols.mean() - col) < 0.5 and abs(rows.mean() - row) < 0.5
    width_px, height_px = cols.max() - cols.min() + 1, rows.max() - rows.min() + 1
    assert abs(width_px - 1.0 / view.metres_per_px) <= 1.5
    assert abs(height_px - 0.5 / view.metres_per_px) <= 1.5
    brightness = image[round(view.world_to_px(np.array([[0.0, 1.0]]))[0, 1])].sum(axis=1)
    wall_cols = np.nonzero((brightness > 60) & (brightness < 250))[0]  # not black, not floor
    outside_to_outside_m = (wall_cols.max() - wall_cols.min() + 1) * view.metres_per_px
    assert abs(outside_to_outside_m - 10.2) < 1.5 * view.metres_per_px


def test_detections_are_ringed_and_the_robot_drawn_at_its_last_pose(picture):
    image, view = picture
    style = OverlayStyle()
    scale = 512 / 1024
    col, row = view.world_to_px(np.array([SOURCES_XY_M[0]]))[0]
    ring_col = round(col + style.detection_radius_px * scale)
    patch = image[round(row) - 1 : round(row) + 2, ring_col - 1 : ring_col + 2].reshape(-1, 3)
    assert np.abs(patch.astype(int) - style.detection_rgb).sum(axis=1).min() <= 60
    col, row = np.round(view.world_to_px(np.array([lap_xy(LAP_S)]))[0] + [-4, 0]).astype(int)
    assert np.abs(image[row, col].astype(int) - style.robot_rgb).sum() <= 30


def test_a_window_draws_only_its_part_of_the_path(recording):
    config = RenderConfig(width_px=256, height_px=256)
    half = render_recording(recording, from_s=0.0, to_s=LAP_S / 2, config=config)
    full = render_recording(recording, config=config)
    assert not np.array_equal(half, full)
    with pytest.raises(RenderError, match=r"no robot poses between 100\.0 s and 200\.0 s"):
        render_recording(recording, from_s=100.0, to_s=200.0, config=config)


def test_same_recording_renders_the_same_pixels(recording):
    config = RenderConfig(width_px=128, height_px=128)
    first = render_recording(recording, config=config)
    np.testing.assert_array_equal(first, render_recording(recording, config=config))


def test_a_movie_has_the_frames_asked_for(recording, tmp_path):
    config = RenderConfig(width_px=128, height_px=128, video_fps=10.0, video_duration_s=1.5)
    path = tmp_path / "lap.mp4"
    assert write_video(recording, path, config=config) == 15
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    assert len(frames) == 15 and frames[0].shape == (128, 128, 3)
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).sum() > 0


def test_place_robot_moves_the_free_body(recording):
    import mujoco

    model = compile_scene(recording)
    data = mujoco.MjData(model)
    assert place_robot(model, data, "robot", 1.0, -2.0, math.pi / 2)
    body = model.body("robot").id
    np.testing.assert_allclose(data.xpos[body][:2], [1.0, -2.0])
    np.testing.assert_allclose(data.xmat[body].reshape(3, 3)[:2, 0], [0.0, 1.0], atol=1e-12)
    assert not place_robot(model, data, "no_such_body", 0.0, 0.0, 0.0)


def test_a_scene_that_does_not_compile_is_a_render_error(recording):
    broken = Recording(**{**recording.__dict__, "scene_xml": "<mujoco><worldbody><geom/>"})
    with pytest.raises(RenderError, match="does not compile"):
        render_recording(broken)
    missing = Recording(**{**recording.__dict__, "scene_xml": None})
    with pytest.raises(RenderError, match="no scene attachment"):
        render_recording(missing)


def test_the_topdown_renderer_needs_a_solid_geom():
    import mujoco

    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="plane" size="1 1 1"/></worldbody></mujoco>'
    )
    with pytest.raises(RenderError, match="no geom other than planes"):
        scene_bounds_m(model, mujoco.MjData(model))
    view = TopDownView.fit((0, 0, 1, 1), 32, 32, 0.0)
    with TopDownRenderer(model, view, (0.0, 0.0)) as renderer:
        assert renderer.render(mujoco.MjData(model)).shape == (32, 32, 3)


def test_gl_backend_keeps_a_set_one_then_tries_egl_then_osmesa():
    tried: list[str] = []

    def probe(backend: str) -> str | None:
        tried.append(backend)
        return None if backend == "osmesa" else "no EGL display"

    assert resolve_gl_backend("egl", False, probe) == "egl" and tried == []
    assert resolve_gl_backend(None, True, probe) == "glfw" and tried == []
    assert resolve_gl_backend(None, False, probe) == "osmesa"
    assert tried == list(HEADLESS_BACKENDS)
    with pytest.raises(RenderError, match=r"egl: no EGL display; osmesa: broken\): install"):
        resolve_gl_backend(None, False, lambda b: "no EGL display" if b == "egl" else "broken")


@given(max_m=st.floats(1e-3, 1e4))
def test_scale_bar_length_is_the_longest_round_length_that_fits(max_m):
    length = nice_length_m(max_m)
    mantissa = length / 10 ** math.floor(math.log10(length) + 1e-12)
    assert any(math.isclose(mantissa, m, rel_tol=1e-9) for m in (1.0, 2.0, 5.0))
    assert length <= max_m * (1 + 1e-9) and length > max_m / 2.5


def test_view_fit_shows_the_bounds_with_square_pixels():
    view = TopDownView.fit((-2.0, -1.0, 2.0, 1.0), 400, 100, 0.0)
    corners = view.world_to_px(np.array([[-2.0, 1.0], [2.0, -1.0]]))
    assert corners[0, 0] >= -0.5 and corners[1, 0] <= 399.5
    assert corners[0, 1] >= -0.5 and corners[1, 1] <= 99.5
    np.testing.assert_allclose(view.metres_per_px, 0.02)


def test_a_bad_size_or_png_name_is_a_render_error(tmp_path: Path):
    with pytest.raises(RenderError, match="width_px must be in"):
        RenderConfig(width_px=4)
    with pytest.raises(RenderError, match=r"must end in \.png"):
        write_png(tmp_path / "x.jpg", np.zeros((4, 4, 3), np.uint8))
