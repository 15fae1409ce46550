"""Training curves: the CSV beside every policy, TensorBoard event files, and ``csweep curve``."""

import subprocess
import sys

import pytest

from csweep_mj.agents.checkpoint import load_policy
from csweep_mj.agents.curves import CURVE_COLUMNS, curve_csv_path, read_curve_csv
from csweep_mj.cli import main
from csweep_mj.paths import POLICIES_DIR

TRAIN = ["grid", "train", "--events", "periodic", "--bound", "1", "--instance", "0,1",
         "--max-steps", "300", "--eval-interval", "100", "--threads", "1"]


def run_cli(args):
    return subprocess.run([sys.executable, "-m", "csweep_mj.cli", *map(str, args)],
                          capture_output=True, text=True, check=False)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Two instances trained together, with TensorBoard files when the extra is installed."""
    folder = tmp_path_factory.mktemp("curves")
    logs = folder / "logs"
    with_tensorboard = _tensorboard_installed()
    done = run_cli([*TRAIN, "--out", folder / "p{instance}.pt",
                    *(["--log-dir", logs] if with_tensorboard else [])])
    assert done.returncode == 0, done.stderr
    return folder, logs if with_tensorboard else None


def _tensorboard_installed():
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return False
    return True


def test_every_policy_has_a_csv_of_its_evaluations_equal_to_its_history(trained):
    folder, _ = trained
    for instance in (0, 1):
        policy = folder / f"p{instance}.pt"
        csv_path = curve_csv_path(policy)
        assert csv_path == folder / f"p{instance}.csv"
        assert csv_path.read_text().splitlines()[0] == ",".join(CURVE_COLUMNS)
        history = load_policy(policy).metadata.history["evaluations"]
        assert [s for s, _, _ in read_curve_csv(csv_path)] == [100, 200, 300]
        assert read_curve_csv(csv_path) == [tuple(e) for e in history]


def test_tensorboard_gets_the_same_points_one_run_per_policy(trained):
    folder, logs = trained
    if logs is None:
        pytest.skip("tensorboard is not installed (pip install -e '.[tensorboard]')")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    assert sorted(p.name for p in logs.iterdir()) == ["p0", "p1"]
    for instance in (0, 1):
        events = EventAccumulator(str(logs / f"p{instance}"))
        events.Reload()
        dps = [(e.step, e.value) for e in events.Scalars("eval/dps")]
        expected = read_curve_csv(folder / f"p{instance}.csv")
        assert dps == [(s, pytest.approx(d, rel=1e-6)) for s, d, _ in expected]
        assert [e.step for e in events.Scalars("eval/rho")] == [100, 200, 300]


def test_curve_draws_a_png_of_a_trained_policy(trained, tmp_path):
    folder, _ = trained
    out = tmp_path / "curve.png"
    assert main(["curve", str(folder / "p0.pt"), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["curve", str(folder / "p0.pt"), "--out", str(out)]) == 2  # exists: --force


def test_a_policy_without_a_history_or_csv_is_one_line(capsys, tmp_path):
    bare = tmp_path / "bare.pt"  # trained before histories were kept, and no CSV beside it
    bare.write_bytes((POLICIES_DIR / "grid" / "person_b1_i0.pt").read_bytes())
    assert main(["curve", str(bare), "--out", str(tmp_path / "c.png")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no training history" in err
    assert not (tmp_path / "c.png").exists()
