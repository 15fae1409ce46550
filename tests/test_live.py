"""The live view: a run served over Foxglove's WebSocket protocol, decoded as a client would."""

import asyncio
import base64
import json
import re
import struct
import subprocess
import sys

import pytest

pytest.importorskip("foxglove", reason="the live view needs foxglove-sdk (the live extra)")
websockets = pytest.importorskip("websockets", reason="the test's client needs websockets")

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402

RUN = ["house", "eval", "--agent", "coverage", "--scene", "empty_room_cubicle", "--seed", "0",
       "--json"]
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def message_class(channel):
    """The protobuf class of an advertised channel, built from its schema alone."""
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def first_pose(url, topic="/robot/pose"):
    async with websockets.connect(url, subprotocols=SUBPROTOCOLS) as ws:
        channels = {}
        while topic not in channels:
            message = json.loads(await ws.recv())
            if message["op"] == "advertise":
                channels.update({c["topic"]: c for c in message["channels"]})
        pose = channels[topic]
        assert (pose["encoding"], pose["schemaEncoding"]) == ("protobuf", "protobuf")
        await ws.send(json.dumps({"op": "subscribe",
                                  "subscriptions": [{"id": 3, "channelId": pose["id"]}]}))
        while True:
            data = await ws.recv()
            if isinstance(data, bytes) and data[0] == 1:  # a message data frame
                subscription, log_time_ns = struct.unpack_from("<IQ", data, 1)
                assert subscription == 3
                return log_time_ns, message_class(pose).FromString(data[13:])


@pytest.mark.parametrize("team, topic", [([], "/robot/pose"),
                                         (["--robots", "2"], "/robot1/pose")],
                         ids=["one-robot", "team"])
def test_a_live_run_serves_poses_that_decode_with_the_advertised_schema_and_match_the_run(
    team, topic
):
    run = [*RUN, *team, "--duration-s", "120"]
    proc = subprocess.Popen([sys.executable, "-m", "csweep_mj.cli", *run,
                             "--live", "127.0.0.1:0", "--live-speed", "20"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()  # the server is up once it says where
        url = re.search(r"ws://\S+", line).group(0).rstrip(";")
        log_time_ns, pose = asyncio.run(asyncio.wait_for(first_pose(url, topic), timeout=120))
        out, err = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert pose.frame_id == "world" and abs(pose.pose.position.x) < 8 and log_time_ns >= 0
    plain = subprocess.run([sys.executable, "-m", "csweep_mj.cli", *run],
                           capture_output=True, text=True, check=True)
    assert json.loads(out) == json.loads(plain.stdout)  # the live view changes nothing


@pytest.mark.parametrize("args, fragment", [
    (["--live-speed", "2"], "--live-speed paces --live"),
    (["--live", "localhost:99999"], "port in 0-65535"),
    (["--live", "127.0.0.1:0", "--live-speed", "0"], "must be positive"),
])
def test_bad_live_flags_give_one_line_and_exit_2(args, fragment):
    done = subprocess.run([sys.executable, "-m", "csweep_mj.cli", *RUN, "--duration-s", "10",
                           *args], capture_output=True, text=True, check=False)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert fragment in done.stderr


def test_a_live_furniture_grid_refuses_parallel_workers():
    done = subprocess.run([sys.executable, "-m", "csweep_mj.cli", "house", "furniture",
                           "--scene", "empty_room_cubicle", "--poses=-3,3,0", "--agents",
                           "coverage", "--duration-s", "10", "--out-dir", "nowhere",
                           "--workers", "2", "--live", "127.0.0.1:0"],
                          capture_output=True, text=True, check=False)
    assert done.returncode == 2 and "one run at a time" in done.stderr
