"""Nothing lost under faults: a second writer, a kill between two writes, a full disk.

Each test makes the fault happen for real (a second process, a process that dies at a chosen
point, a file-size limit that fails the write as a full disk does) and then checks that every file
written before it is intact and that the command said so in one line.
"""

import json
import os
import resource
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from child_process import default_signals, recorded_poses, wait_until
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from csweep_mj.agents.checkpoint import load_policy
from csweep_mj.paths import ASSETS_DIR, SCENES_DIR
from csweep_mj.record import writer as writer_module
from csweep_mj.record.reader import read_recording
from csweep_mj.record.writer import AppendOnlyFile, RecorderError

SCENE = SCENES_DIR / "house_default.xml"
ROUTE = ASSETS_DIR / "routes" / "house_open_room_lawnmower.json"
CLI = [sys.executable, "-m", "csweep_mj.cli"]
TRAIN = ["grid", "train", "--events", "periodic", "--bound", "1", "--instance", "0",
         "--max-steps", "300", "--eval-interval", "100", "--patience", "10", "--threads", "1"]

# A child that runs the CLI but dies (as a SIGKILL would: no cleanup) at a chosen point.
DIE_AFTER_POLICY = textwrap.dedent(
    """
    import os, sys
    from csweep_mj.agents import trainer
    trainer.GroupTrainer._save_resume_state = lambda self: os._exit(9)  # before the first state
    from csweep_mj.cli import main
    sys.exit(main(sys.argv[1:]))
    """
)
DIE_AFTER_RESUME = textwrap.dedent(
    """
    import os, sys
    from csweep_mj.agents import trainer
    save = trainer.GroupTrainer._save_resume_state
    def save_then_die(self):
        save(self)
        os._exit(9)
    trainer.GroupTrainer._save_resume_state = save_then_die
    from csweep_mj.cli import main
    sys.exit(main(sys.argv[1:]))
    """
)


def run(args, limit_bytes=None, script=None):
    """The CLI in a child, optionally under a file-size limit (writes past it fail, EFBIG)."""

    def limit():
        default_signals()
        if limit_bytes is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    head = [sys.executable, "-c", script] if script is not None else CLI
    return subprocess.run([*head, *map(str, args)], capture_output=True, text=True,
                          check=False, preexec_fn=limit)


def one_line_error(done, fragment):
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr, done.stderr
    assert fragment in done.stderr, done.stderr


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


# -- a second writer ----------------------------------------------------------------------------


def test_a_second_writer_on_a_recording_in_progress_is_refused_and_the_first_is_kept(tmp_path):
    path = tmp_path / "run.mcap"
    first = AppendOnlyFile(path)
    first.write(b"the first run's records")
    with pytest.raises(RecorderError, match="being recorded by another process"):
        AppendOnlyFile(path)
    first.close()
    assert path.read_bytes() == b"the first run's records"
    AppendOnlyFile(path).close()  # once the first writer is done, the path is free again


def test_a_replacing_writer_keeps_the_old_file_until_it_closes_and_locks_it_meanwhile(tmp_path):
    path = tmp_path / "run.mcap"
    path.write_bytes(b"an earlier run")
    failed = AppendOnlyFile(path)
    failed.write(b"half a run")
    assert failed.replaces and path.read_bytes() == b"an earlier run"
    with pytest.raises(RecorderError, match="being recorded by another process"):
        AppendOnlyFile(path, whole_only=True)  # recover's writer takes the same lock
    failed.discard()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]
    assert path.read_bytes() == b"an earlier run"
    done = AppendOnlyFile(path)
    done.write(b"a whole run")
    done.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]
    assert path.read_bytes() == b"a whole run"
    new = tmp_path / "new.mcap"
    whole = AppendOnlyFile(new, whole_only=True)
    whole.write(b"records")
    assert new.read_bytes() == b""  # an empty file holds the lock until the rename
    whole.discard()
    assert not new.exists()


def test_a_full_disk_while_replacing_a_recording_leaves_the_old_one_as_it_was(tmp_path):
    path = tmp_path / "run.mcap"
    eval_ = ["house", "eval", "--agent", "coverage", "--scene", SCENE, "--record", path]
    made = run([*eval_, "--duration-s", "600"])
    assert made.returncode == 0, made.stderr
    before = snapshot(tmp_path)
    full = run([*eval_, "--duration-s", "100000", "--force"], limit_bytes=path.stat().st_size)
    one_line_error(full, "too large")
    assert snapshot(tmp_path) == before  # the old recording whole, no temporary left behind


def test_two_house_runs_recording_to_one_path_leave_the_first_run_readable(tmp_path):
    path, other = tmp_path / "c.mcap", tmp_path / "other.mcap"
    eval_ = ["house", "eval", "--agent", "coverage", "--scene", SCENE, "--duration-s", "100000",
             "--record", path]
    made = run(["house", "eval", "--agent", "coverage", "--scene", SCENE, "--duration-s", "30",
                "--record", other])
    assert made.returncode == 0, made.stderr
    first = subprocess.Popen([*CLI, *map(str, eval_)], stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True, preexec_fn=default_signals)
    try:
        wait_until(lambda: recorded_poses(path) > 10, what="the first run's first chunk")
        one_line_error(run(eval_), "exists: pass --force")
        one_line_error(run([*eval_, "--force"]), "being recorded by another process")
        one_line_error(run(["recover", other, path, "--force"]), "being recorded by another")
    finally:
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=60)
    with path.open("rb") as stream:  # the stock reader: a footer, an index, one run
        summary = make_reader(stream).get_summary()
    assert summary is not None and summary.statistics.message_count > 10
    recording = read_recording(path)
    assert not recording.truncated and (recording.pose_t_s[1:] > recording.pose_t_s[:-1]).all()


def test_a_second_training_on_one_out_is_refused_while_the_first_runs(tmp_path):
    out = tmp_path / "p.pt"
    long = [*TRAIN[:TRAIN.index("--max-steps")], "--max-steps", "100000", "--eval-interval",
            "100", "--patience", "100000", "--out", out]  # a resume state at once, and no stop
    first = subprocess.Popen([*CLI, *map(str, long)], stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True, preexec_fn=default_signals)
    try:
        wait_until(Path(f"{out}.resume").exists, what="the first training's resume state")
        one_line_error(run([*TRAIN, "--out", out]), "is being trained by another process")
        one_line_error(run([*TRAIN, "--out", out, "--force"]), "being trained by another")
    finally:
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=60)
    assert first.returncode == 130 and Path(f"{out}.resume").exists()
    assert not Path(f"{out}.lock").exists()


def test_a_damaged_policy_beside_its_resume_state_is_refused_before_any_work(tmp_path):
    out = tmp_path / "p.pt"
    assert run([*TRAIN, "--out", out], script=DIE_AFTER_RESUME).returncode == 9
    out.write_bytes(out.read_bytes()[:100])
    before = snapshot(tmp_path)
    one_line_error(run([*TRAIN, "--out", out]), "move")
    assert snapshot(tmp_path) == before  # the resume state as it was
    out.unlink()  # as the line advises
    resumed = run([*TRAIN, "--out", out])
    assert resumed.returncode == 0, resumed.stderr


# -- a kill between two writes ------------------------------------------------------------------


def test_a_training_killed_before_its_first_resume_state_trains_again(tmp_path):
    out = tmp_path / "p.pt"
    killed = run([*TRAIN, "--out", out], script=DIE_AFTER_POLICY)
    assert killed.returncode == 9
    assert out.exists() and not Path(f"{out}.resume").exists()
    assert not load_policy(out).metadata.finished
    again = run([*TRAIN, "--out", out])
    assert again.returncode == 0, again.stderr
    assert "training again" in again.stderr
    assert load_policy(out).metadata.finished and not Path(f"{out}.resume").exists()
    one_line_error(run([*TRAIN, "--out", out]), "is a finished policy")


def test_a_training_whose_corrupt_resume_file_was_deleted_as_advised_trains_again(tmp_path):
    out = tmp_path / "p.pt"
    assert run([*TRAIN, "--out", out], script=DIE_AFTER_RESUME).returncode == 9
    resume = Path(f"{out}.resume")
    resume.write_bytes(resume.read_bytes()[:100])  # cut short
    broken = run([*TRAIN, "--out", out])
    one_line_error(broken, str(resume))
    resume.unlink()
    again = run([*TRAIN, "--out", out])
    assert again.returncode == 0, again.stderr
    assert load_policy(out).metadata.finished


def test_force_trains_a_finished_policy_again(tmp_path):
    out = tmp_path / "p.pt"
    assert run([*TRAIN, "--out", out]).returncode == 0
    before = load_policy(out).metadata
    assert before.finished
    forced = run([*TRAIN, "--out", out, "--force", "--seed", "1"])
    assert forced.returncode == 0, forced.stderr
    assert load_policy(out).metadata.command.endswith("--seed 1")


# -- a full disk --------------------------------------------------------------------------------


def test_a_full_disk_during_training_keeps_the_last_policy_and_resume_state(tmp_path):
    out = tmp_path / "p.pt"
    assert run([*TRAIN, "--out", out], script=DIE_AFTER_RESUME).returncode == 9
    lock = Path(f"{out}.lock")  # a killed training leaves its (empty, unlocked) lock file
    assert lock.read_bytes() == b""
    lock.unlink()
    before = snapshot(tmp_path)
    assert set(before) == {"p.pt", "p.pt.resume"}  # killed before its curve was written
    full = run([*TRAIN, "--out", out], limit_bytes=4096)
    one_line_error(full, "too large")
    assert snapshot(tmp_path) == before  # no half-written file, no temporary, no lock left
    resumed = run([*TRAIN, "--out", out])
    assert resumed.returncode == 0, resumed.stderr
    assert load_policy(out).metadata.finished and not lock.exists()


def test_a_full_disk_during_recording_keeps_what_was_recorded(tmp_path):
    path = tmp_path / "run.mcap"
    full = run(["house", "eval", "--agent", "coverage", "--scene", SCENE,
                "--duration-s", "100000", "--record", path], limit_bytes=400_000)
    one_line_error(full, "too large")
    partial = read_recording(path, allow_truncated=True)
    assert partial.truncated and partial.pose_t_s.size > 100
    fixed = tmp_path / "fixed.mcap"
    assert run(["recover", path, fixed]).returncode == 0
    assert read_recording(fixed).pose_t_s.size == partial.pose_t_s.size


def test_a_full_disk_during_recover_leaves_the_old_output_as_it_was(tmp_path):
    source = tmp_path / "run.mcap"
    made = run(["house", "eval", "--agent", "coverage", "--scene", SCENE, "--duration-s", "300",
                "--record", source])
    assert made.returncode == 0, made.stderr
    out = tmp_path / "out.mcap"
    out.write_bytes(b"an earlier recovery")
    before = snapshot(tmp_path)
    full = run(["recover", source, out, "--force"], limit_bytes=source.stat().st_size // 2)
    one_line_error(full, str(out))
    assert snapshot(tmp_path) == before
    done = run(["recover", source, out, "--force"])
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["had_footer"] is True


def test_a_full_disk_while_replacing_an_image_leaves_the_old_one_as_it_was(tmp_path):
    source, image = tmp_path / "run.mcap", tmp_path / "path.png"
    made = run(["house", "eval", "--agent", "coverage", "--scene", SCENE, "--duration-s", "60",
                "--record", source, "--image", image])
    assert made.returncode == 0, made.stderr
    before = snapshot(tmp_path)
    for command, fragment in (
        (["render", source, "--out", image, "--force"], f"cannot write {image}"),
        (["house", "eval", "--agent", "coverage", "--scene", SCENE, "--duration-s", "60",
          "--image", image, "--force"], "too large"),
    ):
        one_line_error(run(command, limit_bytes=1000), fragment)
        assert snapshot(tmp_path) == before


def test_a_full_disk_while_collecting_over_earlier_files_leaves_both_as_they_were(tmp_path):
    data, record = tmp_path / "d.npz", tmp_path / "d.mcap"
    data.write_bytes(b"earlier data")
    record.write_bytes(b"an earlier recording")
    before = snapshot(tmp_path)
    full = run(["house", "collect", "--scene", SCENE, "--route", ROUTE, "--duration-s", "3600",
                "--out", data, "--record", record, "--force"], limit_bytes=20_000)
    one_line_error(full, "too large")
    assert snapshot(tmp_path) == before


# -- outputs the command line does not name -----------------------------------------------------


def test_an_image_without_a_recording_writes_no_mcap(tmp_path):
    keep = tmp_path / "keep.mcap"
    keep.write_bytes(b"somebody's recording")
    done = run(["house", "eval", "--agent", "coverage", "--scene", SCENE, "--duration-s", "60",
                "--image", tmp_path / "keep.png"])
    assert done.returncode == 0, done.stderr
    assert keep.read_bytes() == b"somebody's recording"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.mcap", "keep.png"]


def test_an_image_path_that_is_not_png_is_refused_before_the_run(tmp_path):
    img = tmp_path / "img.mcap"
    img.write_bytes(b"somebody's recording")
    done = run(["house", "eval", "--agent", "coverage", "--scene", SCENE, "--duration-s", "60",
                "--image", img, "--force"])
    one_line_error(done, "must end in .png")
    assert img.read_bytes() == b"somebody's recording"


# -- a fault at any write -----------------------------------------------------------------------


class _InjectedError(OSError):
    """The injected fault (a full disk at the k-th system call)."""


def _failing_at(k: int, real):
    calls = iter(range(10**9))

    def call(*args, **kwargs):
        if next(calls) == k:
            raise _InjectedError(28, "No space left on device")
        return real(*args, **kwargs)

    return call


@settings(max_examples=60, deadline=None)
@given(
    chunks=st.lists(st.binary(min_size=1, max_size=64), min_size=1, max_size=6),
    fail_at=st.integers(0, 8),
    target=st.sampled_from(["write", "fsync", "replace"]),
    writer=st.sampled_from(["atomic_write", "recording"]),
)
def test_a_fault_at_any_write_leaves_the_previous_file_byte_identical(
    tmp_path_factory, chunks, fail_at, target, writer
):
    from unittest import mock

    from csweep_mj.core import files

    folder = tmp_path_factory.mktemp("force")
    path = folder / "out.bin"
    path.write_bytes(b"the previous file")
    module = files if writer == "atomic_write" else writer_module
    try:
        if writer == "atomic_write":
            def write(handle):
                for chunk in chunks:
                    handle.write(chunk)
                    handle.flush()  # a chunk reaches the OS (os.write) at once

            with mock.patch.object(files.os, target, _failing_at(fail_at, getattr(os, target))):
                files.atomic_write(path, write)
        else:
            with mock.patch.object(module.os, target, _failing_at(fail_at, getattr(os, target))):
                sink = AppendOnlyFile(path)
                try:
                    for chunk in chunks:
                        sink.write(chunk)
                    sink.close()
                finally:
                    sink.discard()  # what every owner does after a failure (RunRecorder.close)
    except _InjectedError:
        assert path.read_bytes() == b"the previous file"
    except OSError as err:  # atomic_write names the file in a plain OSError
        assert "cannot write" in str(err) and path.read_bytes() == b"the previous file"
    else:
        assert path.read_bytes() == b"".join(chunks)
    assert sorted(p.name for p in folder.iterdir()) == ["out.bin"]  # no temporary left
