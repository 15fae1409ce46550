"""Recorded house runs: read back by the stock reader, killed mid-run and recovered, rendered."""

import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from child_process import default_signals, recorded_poses, wait_until
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from csweep_mj.core.evaluation import evaluate
from csweep_mj.record.house_recording import HouseRecorder
from csweep_mj.record.reader import RecordingError, read_recording
from csweep_mj.record.writer import RecorderConfig, RunMetadata, RunRecorder
from csweep_mj.sim.house_agents import make_house_agent
from csweep_mj.sim.house_env import HouseWorld
from csweep_mj.sim.scene import SCENES_DIR, load_scene

SCENE = SCENES_DIR / "house_default.xml"

JSON_TOPICS = {"/goal", "/detections", "/metrics"}


class PoseLog:
    """Wraps the recorder's observer to keep what the simulation said, for comparison."""

    def __init__(self, inner):
        self.inner = inner
        self.poses = []
        self.decisions = 0
        self.detections = 0

    def on_reset(self, world):
        self.inner.on_reset(world)

    def on_tick(self, t_s, pose):
        self.poses.append((t_s, *pose))
        self.inner.on_tick(t_s, pose)

    def on_decision(self, *args):
        self.decisions += 1
        self.inner.on_decision(*args)

    def on_detection(self, *args):
        self.detections += 1
        self.inner.on_detection(*args)

    def on_step(self, world, info):
        self.inner.on_step(world, info)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    scene = load_scene(SCENE)
    world = HouseWorld(scene)
    metadata = RunMetadata(SCENE.name, scene.mjcf_xml, (0.0, 0.0, 0.0), "adt-greedy", "", 0, "")
    with RunRecorder(path, metadata, RecorderConfig(pose_rate_hz=10.0)) as recorder:
        log = PoseLog(HouseRecorder(recorder))
        world.observer = log
        agent = make_house_agent("adt-greedy", world, seed=0)
        measure = evaluate(world, agent, seed=0, steps_s=400)
    return path, log, measure


def test_stock_reader_reads_every_channel_with_foxglove_or_documented_schemas(recorded):
    path, log, measure = recorded
    counts = {}
    with path.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for schema, channel, _message in reader.iter_messages():
            assert schema.name.startswith("foxglove.") or channel.topic in JSON_TOPICS
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        for _schema, channel, _message, decoded in reader.iter_decoded_messages(
            topics=["/robot/pose"]
        ):
            assert channel.topic == "/robot/pose" and decoded.frame_id
    # 10 Hz control and 10 Hz poses: one pose per tick, plus the one at reset.
    assert counts["/robot/pose"] == counts["/tf"] == len(log.poses) + 1
    assert counts["/goal"] == log.decisions == measure.decisions
    assert counts["/detections"] == log.detections == measure.detections
    assert counts["/metrics"] == measure.decisions and counts["/costmap"] == 1


def test_recorded_poses_are_the_simulations(recorded):
    path, log, _ = recorded
    recording = read_recording(path)
    sim = np.array(log.poses)
    assert np.allclose(recording.pose_t_s[1:], sim[:, 0])
    assert np.allclose(recording.pose_xy_m[1:], sim[:, 1:3])
    assert np.allclose(np.cos(recording.pose_yaw_rad[1:] - sim[:, 3]), 1.0)


def test_render_of_the_recording_shows_path_and_sources(recorded, tmp_path):
    path, _, _ = recorded
    out = tmp_path / "path.png"
    done = subprocess.run(
        [sys.executable, "-m", "csweep_mj.cli", "render", str(path), "--out", str(out),
         "--size", "512"], capture_output=True, text=True, check=False,
    )
    assert done.returncode == 0, done.stderr
    import cv2

    image = cv2.imread(str(out))
    assert image.shape == (512, 512, 3)
    bgr = image.reshape(-1, 3).astype(int)
    orange = (np.abs(bgr - [0, 140, 255]) < 40).all(axis=1)
    assert orange.sum() > 20  # the event sources


def test_killed_recording_run_is_readable_and_recovers(tmp_path):
    path = tmp_path / "killed.mcap"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "csweep_mj.cli", "house", "eval", "--agent", "coverage",
         "--scene", str(SCENE), "--duration-s", "100000", "--record", str(path)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
    )
    wait_until(lambda: recorded_poses(path) > 10, what="a recorded chunk")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    with pytest.raises(RecordingError, match="recover"):
        read_recording(path)
    partial = read_recording(path, allow_truncated=True)
    assert partial.truncated and partial.pose_t_s.size > 10
    fixed = tmp_path / "fixed.mcap"
    done = subprocess.run(
        [sys.executable, "-m", "csweep_mj.cli", "recover", str(path), str(fixed)],
        capture_output=True, text=True, check=False,
    )
    assert done.returncode == 0, done.stderr
    recovered = read_recording(fixed)
    assert not recovered.truncated
    assert np.array_equal(recovered.pose_t_s, partial.pose_t_s)


def test_interrupted_recording_run_closes_the_file(tmp_path):
    path = tmp_path / "stopped.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "csweep_mj.cli", "house", "eval", "--agent", "coverage",
         "--scene", str(SCENE), "--duration-s", "100000", "--record", str(path)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        preexec_fn=default_signals,
    )
    wait_until(lambda: recorded_poses(path) > 10, what="a recorded chunk")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0
    assert "Traceback" not in err
    recording = read_recording(path)  # a footer and an index: no recovery needed
    assert not recording.truncated and recording.pose_t_s.size > 10


def test_top_camera_images_are_recorded_at_the_chosen_rate(tmp_path):
    path = tmp_path / "camera.mcap"
    done = subprocess.run(
        [sys.executable, "-m", "csweep_mj.cli", "house", "eval", "--agent", "random",
         "--scene", str(SCENE), "--duration-s", "20", "--record", str(path),
         "--camera-hz", "1", "--camera-px", "128"],
        capture_output=True, text=True, check=False,
    )
    assert done.returncode == 0, done.stderr
    import cv2

    with path.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        images = [m for _, _, _, m in reader.iter_decoded_messages(topics=["/camera/top"])]
    assert 19 <= len(images) <= 21 and images[0].format == "png"
    frame = cv2.imdecode(np.frombuffer(images[-1].data, np.uint8), cv2.IMREAD_COLOR)
    assert frame.shape == (128, 128, 3) and frame.std() > 5  # a picture, not a blank
