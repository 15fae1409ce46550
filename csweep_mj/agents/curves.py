"""A training's evaluation curve, for people to look at: a CSV beside the policy, TensorBoard
event files when asked, and a picture of greedy DPS and rho against training steps.

Every training writes ``<policy>.csv`` (``curve_csv_path``) after each greedy evaluation, once
the resume state is written, so the file holds the whole curve so far (resumed trainings
included) and never runs ahead of what a resumed training restarts from. With a log folder
(``--log-dir``), it also writes TensorBoard event files there, one run per policy, through
torch's own writer (``torch.utils.tensorboard``, which needs the optional ``tensorboard``
package). ``plot_curve`` draws the picture a model card embeds (``csweep curve``).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from csweep_mj.agents.errors import RLearningError
from csweep_mj.core.files import atomic_write

CURVE_COLUMNS = ("step", "eval_dps", "rho")
"""The CSV's columns: the training step, the greedy evaluation's DPS there, and rho."""
Point = tuple[int, float, float]
"""One evaluation: (step, eval DPS, rho)."""


def curve_csv_path(policy_path: str | Path) -> Path:
    """Where a training writes the curve of ``policy_path``: beside it, ``.csv`` for ``.pt``."""
    return Path(policy_path).with_suffix(".csv")


def write_curve_csv(path: str | Path, points: Sequence[Point]) -> None:
    """Writes ``points`` under ``CURVE_COLUMNS`` (atomically: a reader never sees half)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CURVE_COLUMNS)
    writer.writerows((int(s), repr(float(d)), repr(float(r))) for s, d, r in points)
    atomic_write(path, lambda handle: handle.write(buffer.getvalue().encode()))


def read_curve_csv(path: str | Path) -> list[Point]:
    """The points of a curve file.

    Raises:
        RLearningError: the file cannot be read or is not a curve file.
    """
    try:
        rows = list(csv.reader(Path(path).read_text().splitlines()))
        if not rows or tuple(rows[0]) != CURVE_COLUMNS:
            raise ValueError(f"its header is not {','.join(CURVE_COLUMNS)}")
        return [(int(s), float(d), float(r)) for s, d, r in rows[1:]]
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise RLearningError(f"{path} is not a curve file ({exc})") from None


class TensorBoardLog:
    """TensorBoard event files of a training: ``eval/dps`` and ``eval/rho`` against steps, one
    run per policy (``<log_dir>/<policy stem>``).

    Args:
        log_dir: the folder (created when missing).

    Raises:
        RLearningError: the ``tensorboard`` package is not installed.
    """

    def __init__(self, log_dir: str | Path) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise RLearningError(
                "--log-dir needs the tensorboard package: pip install 'csweep_mj[tensorboard]'"
            ) from None
        self._writer_class = SummaryWriter
        self.log_dir = Path(log_dir)
        self._writers: dict[str, Any] = {}

    def add(self, policy_path: str | Path, point: Point) -> None:
        """Logs one evaluation of the policy at ``policy_path``."""
        name = Path(policy_path).stem
        if name not in self._writers:
            self._writers[name] = self._writer_class(log_dir=str(self.log_dir / name))
        step, dps, rho = point
        self._writers[name].add_scalar("eval/dps", dps, step)
        self._writers[name].add_scalar("eval/rho", rho, step)
        self._writers[name].flush()

    def close(self) -> None:
        """Closes every run's event file."""
        for writer in self._writers.values():
            writer.close()
        self._writers.clear()


class CurveLog:
    """What a trainer does after each evaluation: rewrites the policy's curve CSV with every
    point so far, and adds the new point to TensorBoard when ``log_dir`` is given.

    Args:
        log_dir: TensorBoard's folder (None: no event files).

    Raises:
        RLearningError: a ``log_dir`` without the ``tensorboard`` package.
    """

    def __init__(self, log_dir: str | Path | None = None) -> None:
        self._tensorboard = None if log_dir is None else TensorBoardLog(log_dir)

    def evaluated(self, policy_path: str | Path, points: Sequence[Point]) -> None:
        """Records that the policy at ``policy_path`` was evaluated; ``points`` is its whole
        curve, the new point last."""
        write_curve_csv(curve_csv_path(policy_path), points)
        if self._tensorboard is not None:
            self._tensorboard.add(policy_path, points[-1])

    def close(self) -> None:
        """Closes the TensorBoard files."""
        if self._tensorboard is not None:
            self._tensorboard.close()


def policy_curve(policy_path: str | Path) -> tuple[list[Point], int]:
    """A policy's evaluation curve and the step of its kept weights: from its metadata's
    history (written when its training finished), else from the CSV beside it (a training
    still running).

    Raises:
        RLearningError: the policy cannot be read, or it has neither.
        CheckpointError: the file is not a policy.
    """
    from csweep_mj.agents.checkpoint import load_policy

    meta = load_policy(policy_path).metadata
    if meta.history is not None:
        points = [(int(s), float(d), float(r)) for s, d, r in meta.history["evaluations"]]
    elif curve_csv_path(policy_path).is_file():
        points = read_curve_csv(curve_csv_path(policy_path))
    else:
        raise RLearningError(
            f"{policy_path} has no training history (trained before histories were kept) and "
            f"no {curve_csv_path(policy_path).name} beside it"
        )
    return points, meta.training_steps


def plot_curve(
    points: Sequence[Point], path: str | Path, title: str, kept_step: int | None
) -> None:
    """Draws greedy DPS (left axis) and rho (right axis) against training steps into the PNG
    ``path``, the kept weights' step marked.

    Raises:
        RLearningError: no point to draw.
    """
    if not points:
        raise RLearningError("the policy's history holds no evaluation to draw")
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    steps = [p[0] for p in points]
    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=110)
    ax.plot(steps, [p[1] for p in points], "o-", color="tab:blue", label="greedy DPS")
    ax.set_xlabel("training step")
    ax.set_ylabel("greedy evaluation DPS (detections/s)", color="tab:blue")
    if kept_step is not None:
        ax.axvline(kept_step, color="grey", linestyle="--", linewidth=1, label="kept weights")
    right = ax.twinx()
    rhos = [p[2] for p in points]
    right.plot(steps, rhos, "s-", color="tab:orange", markersize=3, label="rho")
    right.set_ylabel("rho", color="tab:orange")
    if all(math.isfinite(r) for r in rhos) and max(rhos) == min(rhos):
        right.set_ylim(rhos[0] - 1, rhos[0] + 1)
    lines = ax.get_legend_handles_labels()
    more = right.get_legend_handles_labels()
    ax.legend(lines[0] + more[0], lines[1] + more[1], loc="best", fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", metadata={"Software": None})
    plt.close(fig)
    atomic_write(path, lambda handle: handle.write(buffer.getvalue()))
