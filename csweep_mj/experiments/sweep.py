"""The paper's gridworld grid (its Figure 3) as a sweep of tasks that resumes and scales out.

A task is one configuration: an event kind, a bound and a reward mode. It trains DPS-max on
every instance of the configuration in one batched network (``train_many``), then compares each
trained policy with the baselines on the same seeds (``grid_compare``), and writes one result
file. Its folder under the sweep's directory holds:

- ``task.json``: the task's settings, written when it first starts. A rerun with other settings
  for the same configuration is refused (delete the folder to start that task over).
- ``i<instance>.pt``: the policies, with the trainer's ``.resume`` file beside the first while
  it trains (a killed task resumes from it).
- ``result.json``: the result, written atomically and last. A task with a result is done: a
  rerun of the sweep skips it.

A result depends on the task's settings alone (every stream is seeded by them), and holds no
time, host or absolute path, so the same command gives the same bytes on any executor:

- ``local`` (the default): worker processes on this machine (``experiments.pool``);
- ``ray``: one Ray task each, on a running cluster (``address``) or a local one it starts. Ray
  is an optional extra (``pip install -e .[ray]``), imported only here, only when asked for. On a
  cluster of several machines the sweep's directory must be on storage they share.
"""

from __future__ import annotations

import json
import os
import socket
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from csweep_mj.agents.checkpoint import CheckpointError, load_policy
from csweep_mj.core.files import atomic_write, exclusive_lock
from csweep_mj.core.gridworld import GridWorldSpec

EXECUTORS = ("local", "ray")
BASELINES = ("adt-greedy", "adt-greedy-total", "coverage")
"""What every trained policy is compared with: both readings of ADT-greedy, and coverage."""
RESULT_FORMAT = "csweep_mj.sweep-task-result"
RESULT_VERSION = 1


class SweepError(ValueError):
    """A sweep that cannot run as asked (settings changed under a task, Ray missing, ...)."""


@dataclass(frozen=True)
class SweepTask:
    """One configuration of the grid: train every instance, then compare.

    Attributes:
        events: "binomial" or "periodic".
        bound: the per-cell bound.
        reward: "telescoping" or "smdp-rate".
        rho_rule: what moves rho (``r_learning.RHO_RULES``); "auto" is the reward's own rule.
        instances: the instance seeds, trained together.
        max_steps: the training-step cap (the report names it).
        eval_interval_steps: training steps between greedy evaluations.
        eval_duration_s: simulated seconds of each greedy evaluation.
        patience: evaluations without a new best before a training stops (the paper's rule).
        train_seed: the training seed.
        seeds: the comparison's run seeds, the same for every agent.
        steps_s: simulated seconds of each comparison run.
        baselines: the agents each policy is compared with.
        device: where the network trains ("cpu" or "cuda").
    """

    events: str
    bound: int
    reward: str
    instances: tuple[int, ...]
    max_steps: int
    eval_interval_steps: int
    eval_duration_s: float
    patience: int
    train_seed: int
    seeds: tuple[int, ...]
    steps_s: int
    baselines: tuple[str, ...] = BASELINES
    device: str = "cpu"
    rho_rule: str = "auto"

    @property
    def name(self) -> str:
        """The task's folder name, e.g. ``periodic_b1_telescoping`` (``..._rho-observed`` for
        another rho rule than the reward's own)."""
        rule = "" if self.rho_rule == "auto" else f"_rho-{self.rho_rule}"
        return f"{self.events}_b{self.bound}_{self.reward}{rule}"

    def settings(self) -> dict[str, Any]:
        """The settings as JSON values (``task.json`` and the result's ``task``)."""
        return json.loads(json.dumps(asdict(self)))

    def world(self, instance: int) -> GridWorldSpec:
        """The world of one instance."""
        return GridWorldSpec(events=self.events, bound=self.bound, instance=instance)


def task_settings(document: dict[str, Any]) -> dict[str, Any]:
    """A task's settings as read from ``task.json`` or a result, with the fields added since
    their format's first version at their defaults (a task written before ``rho_rule`` existed
    ran the reward's own rule)."""
    return {"rho_rule": "auto", **document}


@dataclass(frozen=True)
class Sweep:
    """A grid of tasks: events x bounds x rewards, with shared settings.

    Attributes:
        directory: where every task's folder goes.
        tasks: the tasks, in the order they are started.
    """

    directory: str
    tasks: tuple[SweepTask, ...] = field(default_factory=tuple)

    def task_dir(self, task: SweepTask) -> Path:
        """The folder of ``task``."""
        return Path(self.directory) / task.name

    def result_path(self, task: SweepTask) -> Path:
        """The result file of ``task`` (it exists once the task is done)."""
        return self.task_dir(task) / "result.json"


def grid_tasks(
    events: Sequence[str],
    bounds: Sequence[int],
    rewards: Sequence[str],
    template: SweepTask,
    rho_rules: Sequence[str] = ("auto",),
) -> tuple[SweepTask, ...]:
    """Every events x bound x reward x rho rule, each a copy of ``template`` with those set."""
    return tuple(
        replace(template, events=e, bound=b, reward=r, rho_rule=rule)
        for e in events
        for b in bounds
        for r in rewards
        for rule in rho_rules
    )


def _policy_paths(folder: Path, task: SweepTask) -> list[Path]:
    return [folder / f"i{instance}.pt" for instance in task.instances]


def _finished(path: Path) -> bool:
    try:
        return load_policy(path).metadata.finished
    except CheckpointError:
        return False


def _claim(folder: Path, task: SweepTask) -> None:
    """Writes ``task.json`` on the first start; refuses other settings on a later one."""
    path = folder / "task.json"
    settings = json.dumps(task.settings(), indent=1, sort_keys=True) + "\n"
    if path.exists():
        try:
            written = task_settings(json.loads(path.read_text()))
        except (OSError, ValueError, TypeError) as exc:
            raise SweepError(
                f"{path} cannot be read ({exc}): delete the folder to start the task over"
            ) from None
        if written != task.settings():
            raise SweepError(
                f"{folder} was started with other settings ({path}): rerun that sweep, or delete "
                "the folder to start the task over"
            )
        return
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda handle: handle.write(settings.encode()))


def run_task(task: SweepTask, directory: str, log_dir: str | None = None) -> dict[str, Any]:
    """Trains ``task``'s instances (resuming a killed training), compares each policy with the
    baselines, and writes the result file; a task with a result is only read back. The training
    writes a line to standard error at each evaluation (and every few minutes), prefixed with
    the task's name.

    Args:
        task: the configuration.
        directory: the sweep's directory.
        log_dir: TensorBoard's folder, the task's runs under ``<log_dir>/<task name>`` (None:
            none).

    Returns:
        The result (as written to ``result.json``).

    Raises:
        FileBusyError: another process is running the task (a lock on its ``task.json``).
    """
    sweep = Sweep(directory=directory)
    folder, result_path = sweep.task_dir(task), sweep.result_path(task)
    if result_path.exists():
        return json.loads(result_path.read_text())
    _claim(folder, task)
    with exclusive_lock(folder / "task.json", "run"):
        task_log = None if log_dir is None else Path(log_dir) / task.name
        return _train_and_compare(task, folder, result_path, task_log)


TASK_LINE_INTERVAL_S = 300.0
"""Least seconds between a task's progress lines that follow no evaluation."""


def _train_and_compare(
    task: SweepTask, folder: Path, result_path: Path, log_dir: Path | None
) -> dict[str, Any]:
    """``run_task``'s work, in the task's claimed and locked folder."""
    import torch

    from csweep_mj.agents.progress import ConsoleProgress
    from csweep_mj.agents.trainer import RLearningConfig, train_many
    from csweep_mj.experiments.grid_compare import Comparison, run_comparison

    torch.set_num_threads(1)  # one task a core: the executors run as many tasks as cores
    paths = _policy_paths(folder, task)
    resume = paths[0].with_name(paths[0].name + ".resume")
    if resume.exists() or not all(_finished(p) for p in paths):
        configs = [
            RLearningConfig(
                world=task.world(instance),
                reward=task.reward,
                seed=task.train_seed,
                device=task.device,
                max_steps=task.max_steps,
                eval_interval_steps=task.eval_interval_steps,
                eval_duration_s=task.eval_duration_s,
                patience=task.patience,
                rho_rule=task.rho_rule,
                threads=1,
            )
            for instance in task.instances
        ]
        progress = ConsoleProgress(
            line_interval_s=TASK_LINE_INTERVAL_S, prefix=f"{task.name}: ", total_steps=None
        )
        train_many(configs, paths, f"csweep sweep (task {task.name})", progress, log_dir)
    comparison = Comparison(
        world=task.world(task.instances[0]),
        agent="dps-max",
        policies=tuple(str(p) for p in paths),
        baselines=task.baselines,
        instances=task.instances,
        seeds=task.seeds,
        steps_s=task.steps_s,
    )
    document = run_comparison(comparison, workers=1)
    names = [p.name for p in paths]  # relative to the task's folder: no absolute path
    document["comparison"]["policies"] = names
    for one, name in zip(document["instances"], names, strict=True):
        one["policy"] = name
    training = []
    for instance, path in zip(task.instances, paths, strict=True):
        meta = load_policy(path).metadata
        training.append(
            {
                "instance": instance,
                "policy": path.name,
                "best_step": meta.training_steps,
                "eval_dps": meta.eval_dps,
                "rho": meta.rho,
                "history": meta.history,  # the evaluation curve with rho, steps, the stop
            }
        )
    result = {
        "format": RESULT_FORMAT,
        "format_version": RESULT_VERSION,
        "task": task.settings(),
        "training": training,
        "comparison": document,
    }
    text = json.dumps(result, indent=1, sort_keys=True) + "\n"
    atomic_write(result_path, lambda handle: handle.write(text.encode()))
    return result


def _run_task_item(item: tuple[SweepTask, str, str | None]) -> dict[str, Any]:
    return run_task(*item)


def check_settings(sweep: Sweep) -> None:
    """Refuses a sweep in which a task already started has other settings (before any runs).

    Raises:
        SweepError: a task's ``task.json`` differs from its settings now.
    """
    for task in sweep.tasks:
        if (sweep.task_dir(task) / "task.json").exists():
            _claim(sweep.task_dir(task), task)


def pending(sweep: Sweep) -> list[SweepTask]:
    """The tasks without a result yet, in the sweep's order."""
    return [task for task in sweep.tasks if not sweep.result_path(task).exists()]


def run_sweep(
    sweep: Sweep,
    executor: str = "local",
    workers: int = 1,
    ray_address: str | None = None,
    progress: Callable[[SweepTask, int, int], None] | None = None,
    log_dir: str | Path | None = None,
) -> list[dict[str, Any]]:
    """Runs every task of ``sweep`` that has no result yet; returns every task's result.

    Args:
        sweep: the grid and its directory.
        executor: "local" (worker processes) or "ray".
        workers: worker processes of the local executor (tasks run at once).
        ray_address: the Ray cluster to join (None: start a local one).
        progress: called with (task, tasks done, tasks to run) as each task ends.
        log_dir: TensorBoard's folder (``run_task``; None: none).

    Raises:
        SweepError: an unknown executor, Ray not installed, or a task's settings changed.
    """
    if executor not in EXECUTORS:
        raise SweepError(f"unknown executor {executor!r}: one of {', '.join(EXECUTORS)}")
    check_settings(sweep)
    todo = pending(sweep)
    directory = str(Path(sweep.directory).resolve())
    logs = None if log_dir is None else str(Path(log_dir).resolve())
    if todo and executor == "local":
        _run_local(todo, directory, logs, workers, progress)
    elif todo:
        _run_ray(todo, directory, logs, ray_address, progress)
    return [json.loads(sweep.result_path(task).read_text()) for task in sweep.tasks]


def _run_local(
    todo: Sequence[SweepTask],
    directory: str,
    log_dir: str | None,
    workers: int,
    progress: Callable[[SweepTask, int, int], None] | None,
) -> None:
    from csweep_mj.experiments.pool import map_in_workers

    finished = 0

    def report(k: int, _result: dict[str, Any]) -> None:
        nonlocal finished
        finished += 1
        if progress is not None:
            progress(todo[k], finished, len(todo))

    items = [(task, directory, log_dir) for task in todo]
    map_in_workers(_run_task_item, items, min(workers, len(items)), on_result=report)


RAY_CONNECT_TIMEOUT_S = 10.0
"""How long ``--ray-address`` may take to accept a connection (Ray itself retries for ever)."""


def check_ray_address(address: str) -> None:
    """Refuses a ``host:port`` (or ``ray://host:port``) Ray address that does not accept a TCP
    connection within ``RAY_CONNECT_TIMEOUT_S``; other forms ("auto") are left to Ray.

    Raises:
        SweepError: nothing listens there.
    """
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout=RAY_CONNECT_TIMEOUT_S).close()
    except OSError as err:
        reason = err.strerror or type(err).__name__
        raise SweepError(
            f"no Ray cluster answers at {address} ({reason} within {RAY_CONNECT_TIMEOUT_S:g} s): "
            "start one (ray start --head) or leave out --ray-address"
        ) from None


def _run_ray(
    todo: Sequence[SweepTask],
    directory: str,
    log_dir: str | None,
    address: str | None,
    progress: Callable[[SweepTask, int, int], None] | None,
) -> None:
    try:
        import ray
    except ImportError:
        raise SweepError("the ray executor needs Ray: pip install -e '.[ray]'") from None
    started = not ray.is_initialized()
    if started:
        # The tasks' progress lines reach the driver's standard error (Ray prefixes them).
        options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
        if address is None:
            options["num_cpus"] = os.cpu_count() or 1
        else:
            check_ray_address(address)
        ray.init(address=address, **options)
    try:
        remote = ray.remote(num_cpus=1)(run_task)
        refs = {remote.remote(task, directory, log_dir): task for task in todo}
        waiting = list(refs)
        done = 0
        while waiting:
            ready, waiting = ray.wait(waiting, num_returns=1)
            ray.get(ready[0])  # a task's error is raised here
            done += 1
            if progress is not None:
                progress(refs[ready[0]], done, len(todo))
    finally:
        if started:
            ray.shutdown()
