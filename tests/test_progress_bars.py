"""Progress bars: on every long command when stderr is a terminal, and none when it is not."""

import fcntl
import os
import pty
import struct
import subprocess
import sys
import termios

import pytest

CLI = [sys.executable, "-m", "csweep_mj.cli"]


def _on_a_terminal(args) -> str:
    """What the command writes to stderr when stderr is a terminal (a pseudo-terminal)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # 100 columns
    proc = subprocess.Popen([*CLI, *args], stdout=subprocess.DEVNULL, stderr=slave)
    os.close(slave)
    chunks = []
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # the child closed the terminal (Linux: EIO)
            break
        if not chunk:
            break
        chunks.append(chunk)
    os.close(master)
    assert proc.wait(timeout=300) == 0
    return b"".join(chunks).decode(errors="replace")


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("bars") / "run.mcap"
    done = subprocess.run([*CLI, "house", "eval", "--agent", "coverage", "--duration-s", "30",
                           "--record", str(path)], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    return path


COMMANDS = {
    "house eval": (["house", "eval", "--agent", "random", "--duration-s", "30"], "sim s"),
    "grid compare": (["grid", "compare", "--agent", "coverage", "--events", "periodic",
                      "--bound", "1", "--instance", "0", "--seeds", "0", "--steps", "200",
                      "--workers", "1"], "runs"),
    "render --video": (["render", "{recording}", "--out", "{tmp}/p.png", "--video",
                        "{tmp}/v.mp4", "--size", "64"], "frames"),
}


@pytest.mark.parametrize(("args", "unit"), COMMANDS.values(), ids=COMMANDS.keys())
def test_a_long_command_draws_a_bar_on_a_terminal_only(args, unit, recording, tmp_path):
    def filled(out):
        return [a.format(recording=recording, tmp=out) for a in args]

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    plain = subprocess.run([*CLI, *filled(tmp_path / "a")], capture_output=True, text=True,
                           check=False)
    assert plain.returncode == 0, plain.stderr
    assert unit not in plain.stderr and "\r" not in plain.stderr
    shown = _on_a_terminal(filled(tmp_path / "b"))
    assert unit in shown and "100%" in shown
