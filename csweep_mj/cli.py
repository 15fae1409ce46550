"""The ``csweep`` command.

Every failure the user can cause (a bad flag, a malformed file, an impossible request) ends in
one line on stderr and exit code 2; set ``CSWEEP_DEBUG=1`` to see the traceback instead.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from csweep_mj import __version__

EXIT_USAGE = 2
BENCH_MODULES = {
    "grid": ("grid",),
    "training": ("training", "qnet"),
    "planner": ("planner",),
    "physics": ("physics",),
    "house": ("house",),
    "house_training": ("house",),
    "costmap": ("costmap",),
    "record": ("record",),
    "sweep": ("sweep",),
}
"""The modules of ``csweep bench`` and the groups (first name parts) of their rows."""


class UsageError(ValueError):
    """A request that cannot be carried out as given."""


def _given_once(action_class: type[argparse.Action]) -> type[argparse.Action]:
    """``action_class``, refusing its option when the command line gives it a second time
    (argparse would keep the last value without a word)."""

    class Once(action_class):  # type: ignore[misc,valid-type]
        def __call__(
            self,
            parser: argparse.ArgumentParser,
            namespace: argparse.Namespace,
            values: Any,
            option_string: str | None = None,
        ) -> None:
            marker = f"_given_{self.dest}"
            if getattr(namespace, marker, False):
                parser.error(f"argument {'/'.join(self.option_strings)}: given twice")
            setattr(namespace, marker, True)
            super().__call__(parser, namespace, values, option_string)

    return Once


class _HelpFormatter(argparse.HelpFormatter):
    """argparse's help, with each option's default where it has one worth showing (not None,
    False or already named in its help)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if (
            action.option_strings
            and not any(default is hidden for hidden in (None, False, argparse.SUPPRESS))
            and "default" not in text
        ):
            shown = ",".join(map(str, default)) if isinstance(default, list) else default
            text += f" (default: {str(shown).replace('%', '%%')})"
        return text


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr, an option given twice is one, and the
    help shows the defaults."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)
        for name in (None, "store", "store_const", "store_true", "store_false"):
            self.register("action", name, _given_once(self._registry_get("action", name)))

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"csweep: error: {message}\n")
        raise SystemExit(EXIT_USAGE)


def _positive_int(text: str) -> int:
    value = _int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


def _non_negative_int(text: str) -> int:
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text!r}")
    return value


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None


def _bound(text: str) -> int | None:
    """A per-cell event bound: a positive integer, or ``inf`` / ``none`` for unbounded."""
    if text.lower() in {"inf", "none", "unbounded"}:
        return None
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1 (or 'inf'), got {text!r}")
    return value


def _json_value(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _print_result(result: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps({k: _json_value(v) for k, v in result.items()}, sort_keys=True))
        return
    width = max(len(k) for k in result)
    for key, value in result.items():
        if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            print(key)  # a list of records (the house's sources): a table under its name
            print(_records_table(value), end="")
            continue
        shown = f"{value:.6g}" if isinstance(value, float) else value
        print(f"{key:<{width}}  {shown}")


def _records_table(records: list[dict[str, Any]]) -> str:
    """``records`` as an aligned, indented text table (one column per key, in first-seen order;
    an empty cell where a record lacks the key)."""
    keys = list(dict.fromkeys(k for record in records for k in record))

    def cell(value: Any) -> str:
        return "" if value is None else f"{value:.6g}" if isinstance(value, float) else str(value)

    rows = [keys] + [[cell(record.get(k)) for k in keys] for record in records]
    widths = [max(len(row[i]) for row in rows) for i in range(len(keys))]
    return "".join(
        "  " + "  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip() + "\n"
        for row in rows
    )


# -- grid -------------------------------------------------------------------------------------


def _add_grid_world_args(
    p: argparse.ArgumentParser, instance: Callable[[str], Any], instance_help: str
) -> None:
    from csweep_mj.core.events import EventKind

    p.add_argument(
        "--events", required=True, choices=[k.value for k in EventKind], help="event model"
    )
    p.add_argument(
        "--bound",
        required=True,
        type=_bound,
        help="per-cell bound (the paper's 1-6, any n >= 1, or inf)",
    )
    p.add_argument("--instance", required=True, type=instance, help=instance_help)
    p.add_argument(
        "--map", type=_shipped("maps"), default=None, help="map file or name (default: house20)"
    )
    p.add_argument(
        "--alpha", type=_positive_float, default=None, help="uncertainty rate alpha (1/s)"
    )
    p.add_argument(
        "--lifetime-s", type=_positive_float, default=None, help="events vanish after this"
    )
    p.add_argument(
        "--adt-missed",
        choices=["now", "vanished"],
        default="now",
        help="ADT of an event that vanished undetected: up to now (the paper's definition) or "
        "up to its vanishing (beyond the paper)",
    )
    p.add_argument("--person-channel", action="store_true", help="observe the person's cell")
    _add_team_args(p, "csweep_mj/core/team_gridworld.py")
    p.add_argument(
        "--team-exclusion",
        action="store_true",
        help="a team's valid goals leave out the other robots' cells and goals (beyond the "
        "paper; the rule team ADT-greedy keeps for itself)",
    )
    p.add_argument(
        "--person-step",
        choices=["second", "decision"],
        default="second",
        help="the person steps every second, or once per robot decision (person events)",
    )
    p.add_argument(
        "--person-may-stay", action="store_true", help="the person may stand still (person events)"
    )


def _add_team_args(p: argparse.ArgumentParser, module: str) -> None:
    p.add_argument(
        "--robots",
        type=_positive_int,
        default=1,
        help=f"robots sweeping together (beyond the paper; {module})",
    )
    p.add_argument(
        "--team-channel",
        action="store_true",
        help="a team's observation channel of the other robots' cells and goals",
    )


def _add_team_transitions_arg(p: Any) -> None:
    """``--team-transitions`` on a parser or argument group."""
    p.add_argument(
        "--team-transitions",
        choices=["joint", "own"],
        default=None,
        help="a team's stored transitions: joint (the paper's, one team decision to the next) "
        "or own (beyond the paper: each robot's decision to its own next, with the detections "
        "credited to it; needs --reward smdp-rate and no branches)",
    )


def _grid_spec(args: argparse.Namespace, instance: int | None = None) -> Any:
    """The gridworld recipe (``GridWorldSpec``) the flags describe, for ``instance`` when given."""
    from csweep_mj.core.gridworld import GridWorldConfig, GridWorldSpec

    return GridWorldSpec(
        events=args.events,
        bound=args.bound,
        instance=args.instance if instance is None else instance,
        alpha_per_s=args.alpha if args.alpha is not None else GridWorldConfig.alpha_per_s,
        person_channel=args.person_channel,
        lifetime_s=args.lifetime_s,
        map_path=None if args.map is None else str(args.map),
        person_step=args.person_step,
        person_may_stay=args.person_may_stay,
        adt_missed=args.adt_missed,
        robots=args.robots,
        team_channel=args.team_channel,
        team_exclusion=args.team_exclusion,
    )


POLICY_HELP = "DPS-max checkpoint, or a shipped policy's name (csweep list policies)"

RHO_RULE_NAMES = ("auto", "td-error", "observed", "differential")
"""``agents.r_learning.RHO_RULES``, named here so that parsing a command imports no torch."""


TRAINING_FIELDS = ("events", "bound", "instance", "lifetime_s", "person_step", "person_may_stay")
"""The event settings a gridworld policy's metadata is compared with (it fits any of them)."""


def _warn_if_trained_elsewhere(policy: Path, spec: Any) -> None:
    """One warning line when ``policy`` was trained on other events than ``spec`` describes.

    Such a policy fits the world (same map and channels) and runs; the warning says that its
    figures are not those of a policy trained for these events.
    """
    from csweep_mj.agents.checkpoint import load_policy

    trained = load_policy(policy).metadata.world_details
    wanted = dataclasses.asdict(spec)
    differ = [
        f"{key} {wanted[key]} (trained: {trained[key]})"
        for key in TRAINING_FIELDS
        if key in trained and key in wanted and trained[key] != wanted[key]
    ]
    if differ:
        print(
            f"csweep: warning: {policy} was trained elsewhere: {'; '.join(differ)}", file=sys.stderr
        )


def _grid_world(args: argparse.Namespace) -> Any:
    return _grid_spec(args).make()


def _policy_path(pattern: object, args: argparse.Namespace, instance: int) -> Path:
    """``pattern`` (``--out``, ``--policy``) with ``{instance}``, ``{events}``, ``{bound}`` filled.

    Raises:
        UsageError: the pattern has another placeholder or a stray brace.
    """
    try:
        return Path(str(pattern).format(instance=instance, events=args.events, bound=args.bound))
    except (KeyError, IndexError, ValueError):
        raise UsageError(
            f"{pattern} may hold only the placeholders {{instance}}, {{events}} and {{bound}}"
        ) from None


def _add_threads_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=_positive_int, default=1, help="CPU threads for dps-max")


def _set_inference_threads(args: argparse.Namespace) -> None:
    """CPU threads for DPS-max's network (``--threads``), where a run uses it.

    A decision is one batch-1 forward pass: one task of the compiled pass, which more threads
    cannot share, and torch's operations (the conv backend) that a second thread only slows down
    (badly when another process holds the other core).
    """
    if getattr(args, "agent", "dps-max") == "dps-max":
        import torch

        torch.set_num_threads(args.threads)


def _write_trace(path: Path | None, trace: Any) -> None:
    """Writes an evaluation's trace as JSON lines, atomically (``--trace``)."""
    if path is None:
        return
    from csweep_mj.core.files import atomic_write

    text = "".join(f"{line}\n" for line in trace.jsonl_lines())
    atomic_write(path, lambda handle: handle.write(text.encode()))
    print(f"wrote {path}", file=sys.stderr)


def _cmd_grid_eval(args: argparse.Namespace) -> int:
    from csweep_mj.agents import make_agent
    from csweep_mj.core.evaluation import RunTrace, evaluate

    if args.trace is not None:
        _check_new_output(args.trace, ".jsonl", args.force)
    _set_inference_threads(args)
    if args.start_cells is not None and len(args.start_cells) != args.robots:
        given = len(args.start_cells)
        raise UsageError(f"--start-cells gives {given} cells for {args.robots} robots")
    world = _grid_world(args)
    agent = make_agent(args.agent, world, seed=args.seed, policy=args.policy)
    if args.policy is not None:
        _warn_if_trained_elsewhere(args.policy, _grid_spec(args))
    trace = RunTrace() if args.trace is not None else None
    options = None
    if args.start_cells is not None:
        key = "start_cells" if args.robots > 1 else "start_cell"
        options = {key: args.start_cells if args.robots > 1 else args.start_cells[0]}
    measure = evaluate(
        world,
        agent,
        seed=args.seed,
        steps_s=args.steps,
        warmup_s=args.warmup,
        trace=trace,
        options=options,
    )
    _write_trace(args.trace, trace)
    result = {
        "agent": args.agent,
        "events": args.events,
        "bound": args.bound,
        "instance": args.instance,
        "seed": args.seed,
        "map": world.grid_map.name,
        **measure.as_dict(),
    }
    if args.robots > 1:  # the team's DPS and ADT above; each robot's share here
        result["robots"] = args.robots
        result["per_robot"] = world.per_robot()
    _print_result(result, args.json)
    return 0


def _cmd_grid_compare(args: argparse.Namespace) -> int:
    """An agent (DPS-max by default) against the baselines on the same instances and seeds (the
    paper's % differences; ``csweep_mj.experiments.grid_compare``)."""
    from csweep_mj.agents import LEARNED
    from csweep_mj.core.files import atomic_write
    from csweep_mj.experiments.grid_compare import Comparison, markdown_table, run_comparison
    from csweep_mj.paths import resolve_shipped

    learned = args.agent in LEARNED
    if learned and args.policy is None:
        raise UsageError(f"agent {args.agent} needs --policy")
    if not learned and args.policy is not None:
        raise UsageError(f"agent {args.agent} takes no --policy")
    if len(args.instance) > 1 and learned and "{instance}" not in str(args.policy):
        raise UsageError("several instances need a --policy containing {instance}")
    if args.markdown is not None:
        _check_new_output(args.markdown, ".md", args.force)
    policies = tuple(
        None
        if args.policy is None
        else str(_policy_path(args.policy, args, instance))  # as written: a shipped name stays one
        for instance in args.instance
    )
    comparison = Comparison(
        world=_grid_spec(args, args.instance[0]),
        agent=args.agent,
        policies=policies,
        baselines=tuple(args.baselines),
        instances=tuple(args.instance),
        seeds=tuple(args.seeds),
        steps_s=args.steps,
        warmup_s=args.warmup,
    )
    for path, instance in zip(policies, args.instance, strict=True):  # before any run
        if path is None:
            continue
        resolved = resolve_shipped("policies", path)
        if not resolved.is_file():
            raise UsageError(f"{path}: no such policy file")
        _warn_if_trained_elsewhere(resolved, _grid_spec(args, instance))
    _set_inference_threads(args)
    runs = len(comparison.runs())
    with _progress_bar(runs, "runs", "grid compare") as advance:
        document = run_comparison(comparison, args.workers, lambda done, _total: advance(done))
    table = markdown_table(document)
    if args.markdown is not None:
        atomic_write(args.markdown, lambda handle: handle.write(table.encode()))
        print(f"wrote {args.markdown}", file=sys.stderr)
    if args.json:
        print(json.dumps(document, sort_keys=True, default=_json_value))
    else:
        print(table, end="")
    return 0


def _path(text: str) -> Path:
    """A path argument; an empty one (which would name the current folder) is refused, and so is
    one that is not UTF-8 (MuJoCo and the recordings take names as UTF-8 text)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("an empty path")
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        shown = text.encode("utf-8", "backslashreplace").decode()
        raise argparse.ArgumentTypeError(f"{shown} is not a UTF-8 name") from None
    return Path(text)


SHIPPED_KIND_NAMES = {"scenes": "scene", "policies": "policy", "routes": "route", "maps": "map"}
"""The singular of each kind of shipped file (``paths.SHIPPED_KINDS``)."""


def _shipped(kind: str) -> Callable[[str], Path]:
    """A path argument that may also name a shipped file of ``kind`` (``csweep list KIND``): a
    path that exists is taken as it is, else a shipped name (``paths.resolve_shipped``)."""

    def parse(text: str) -> Path:
        from csweep_mj.paths import resolve_shipped

        return resolve_shipped(kind, str(_path(text)))

    parse.__name__ = f"{SHIPPED_KIND_NAMES[kind]} path"  # argparse names the type in errors
    return parse


def _distinct(values: list[Any], text: str) -> list[Any]:
    """``values`` parsed from a list ``text``, refused when one repeats (a repeated seed or
    name would be counted, run or trained twice)."""
    if len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(f"values repeat: {text!r}")
    return values


def _agent_names(text: str) -> list[str]:
    """Agent names separated by commas."""
    names = [part.strip() for part in text.split(",") if part.strip()]
    if not names:
        raise argparse.ArgumentTypeError("needs at least one agent")
    return _distinct(names, text)


def _seeds(text: str) -> list[int]:
    """Run seeds separated by commas (each >= 0, none repeated)."""
    return _distinct([_non_negative_int(part) for part in text.split(",")], text)


def _start_cells(text: str) -> list[int]:
    """Distinct start cells ``C1,C2,...`` (flat indices)."""
    cells = [_non_negative_int(part) for part in text.split(",")]
    if len(set(cells)) != len(cells):
        raise argparse.ArgumentTypeError(f"a start cell is given twice: {text!r}")
    return cells


def _instances(text: str) -> list[int]:
    """One instance seed, or several separated by commas (trained together)."""
    return _distinct([_non_negative_int(part) for part in text.split(",")], text)


def _cmd_grid_train(args: argparse.Namespace) -> int:
    from csweep_mj.agents.progress import ConsoleProgress
    from csweep_mj.agents.trainer import RLearningConfig, train_many

    if len(args.instance) > 1 and "{instance}" not in args.out:
        raise UsageError("several instances need an --out containing {instance}")
    configs, outs = [], []
    for instance in args.instance:
        world = _grid_spec(args, instance)
        world.make()  # a bad map or event spec fails here, before any training
        overrides = {
            key: value
            for key, value in (
                ("max_steps", args.max_steps),
                ("eval_interval_steps", args.eval_interval),
                ("patience", args.patience),
                ("threads", args.threads),
                ("team_transitions", args.team_transitions),
            )
            if value is not None
        }
        configs.append(
            RLearningConfig(
                world=world,
                reward=args.reward,
                rho_rule=args.rho_rule,
                seed=args.seed,
                device=args.device,
                **overrides,
            )
        )
        outs.append(_policy_path(args.out, args, instance))
    for out in outs:
        _check_policy_path(out)
    resume = Path(f"{outs[0]}.resume")
    for out in outs if not resume.exists() else []:  # a group resumes from beside its first
        _check_policy_output(out, args.force)
    for out in outs if resume.exists() else []:
        if out.exists():
            _check_resumable(out, resume)
    progress = ConsoleProgress(total_steps=configs[0].max_steps)
    command = " ".join(["csweep", *sys.argv[1:]])
    try:
        results = train_many(configs, outs, command, progress, _log_dir(args))
    finally:
        progress.close()
    for result in results:
        history = ", ".join(f"{e.step // 1000}k {e.dps:.4f}" for e in result.evaluations)
        print(
            f"{result.policy_path}: best DPS {result.best_dps:.4f} at step {result.best_step} "
            f"of {result.steps}{' (stopped early)' if result.stopped_early else ''}; "
            f"evaluations (step DPS): {history}"
        )
    return 0


# -- house ------------------------------------------------------------------------------------


def _pose(text: str) -> tuple[float, float, float]:
    """``X,Y,YAW`` with X, Y in metres and YAW in degrees, to (x_m, y_m, yaw_rad)."""
    parts = text.split(",")
    try:
        x_m, y_m, yaw_deg = (float(p) for p in parts)
    except ValueError:
        message = f"expected X,Y,YAW (metres, degrees), got {text!r}"
        raise argparse.ArgumentTypeError(message) from None
    if not all(math.isfinite(v) for v in (x_m, y_m, yaw_deg)):
        raise argparse.ArgumentTypeError(f"pose must be finite, got {text!r}")
    return x_m, y_m, math.radians(yaw_deg)


def _xy(text: str) -> tuple[float, float]:
    """``X,Y`` in metres."""
    try:
        x_m, y_m = (float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in metres, got {text!r}") from None
    if not (math.isfinite(x_m) and math.isfinite(y_m)):
        raise argparse.ArgumentTypeError(f"X,Y must be finite, got {text!r}")
    return x_m, y_m


def _xy_list(text: str) -> list[tuple[float, float]]:
    """``X,Y;X,Y;...`` in metres."""
    return [_xy(part) for part in text.split(";") if part.strip()] or [_xy(text)]


MAX_IMAGE_PX = 4096
"""The largest offscreen image side rendered (a GL framebuffer holds 4096 px everywhere)."""


def _image_px(text: str) -> int:
    value = _positive_int(text)
    if value > MAX_IMAGE_PX:
        raise argparse.ArgumentTypeError(f"at most {MAX_IMAGE_PX} px, got {text!r}")
    return value


def _unit_fraction(text: str) -> float:
    """A finite number in [0, 1] (a probability, a relative standard deviation)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and 0 <= value <= 1):
        raise argparse.ArgumentTypeError(f"must be a number in [0, 1], got {text!r}")
    return value


def _add_house_config_args(p: argparse.ArgumentParser) -> None:
    """The house settings a user sets: cell size and actuator noise (``HouseConfig``)."""
    p.add_argument(
        "--resolution-m",
        type=_positive_float,
        default=None,
        help="costmap cell size in m (default 0.1, or the --policy's)",
    )
    p.add_argument(
        "--wheel-noise",
        type=_unit_fraction,
        default=0.0,
        metavar="FRAC",
        help="relative std of each wheel's speed about its command (0: exact)",
    )
    p.add_argument(
        "--stop-prob",
        type=_unit_fraction,
        default=0.0,
        metavar="P",
        help="chance per drive of stopping midway (0: never)",
    )
    p.add_argument(
        "--furniture-channel",
        action="store_true",
        help="beyond the paper: a 4th observation channel marking the cubicle's cells "
        "(default: on where the --policy has it)",
    )


def _house_config(args: argparse.Namespace) -> Any:
    """The ``HouseConfig`` of ``_add_house_config_args``'s flags; the cell size, the furniture
    channel and the wait action follow the policy's (``args.policy``, when the command has one)
    so that a policy fits its world."""
    from csweep_mj.sim.costmap import CostmapConfig
    from csweep_mj.sim.house_env import HouseConfig

    resolution_m = args.resolution_m
    furniture_channel = args.furniture_channel
    wait_action = True
    policy = getattr(args, "policy", None)
    if policy is not None:
        from csweep_mj.sim.house_agents import PolicyHouse

        trained = PolicyHouse.of(policy)
        resolution_m = resolution_m or trained.resolution_m
        furniture_channel = furniture_channel or trained.furniture_channel
        wait_action = trained.wait_action
    costmap = CostmapConfig(resolution_m=resolution_m or CostmapConfig().resolution_m)
    return HouseConfig(
        wheel_speed_noise=args.wheel_noise,
        stop_midway_prob=args.stop_prob,
        furniture_channel=furniture_channel,
        wait_action=wait_action,
        costmap=costmap,
    )


def _add_trace_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--trace",
        type=_path,
        default=None,
        help="write every event and decision as JSON lines (FILE.jsonl)",
    )


def _add_scene_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scene",
        type=_shipped("scenes"),
        default="house_default",  # a string default goes through the type: the shipped scene
        help="scene MJCF file, or a shipped scene's name (csweep list scenes)",
    )
    p.add_argument("--cubicle", type=_pose, default=None, help="X,Y,YAW (m, m, degrees)")


def _load_scene(args: argparse.Namespace) -> Any:
    from csweep_mj.sim.scene import load_scene

    return load_scene(args.scene, cubicle_pose=args.cubicle, robots=getattr(args, "robots", 1))


def _cmd_house_eval(args: argparse.Namespace) -> int:
    recording_flags = ("pose_rate_hz", "camera_hz", "camera_px")
    if args.record is None and any(getattr(args, f) is not None for f in recording_flags):
        given = [
            f"--{f.replace('_', '-')}" for f in recording_flags if getattr(args, f) is not None
        ]
        raise UsageError(f"{', '.join(given)} set what --record writes: add --record FILE.mcap")
    camera_hz = 0.0 if args.camera_hz is None else args.camera_hz
    camera_px = 320 if args.camera_px is None else args.camera_px
    if args.image is not None or camera_hz > 0:
        from csweep_mj.record.render import choose_gl_backend

        choose_gl_backend()  # before mujoco is imported
    from csweep_mj.core.evaluation import RunTrace, evaluate
    from csweep_mj.experiments.furniture import make_house_world
    from csweep_mj.record.house_recording import (
        POSE_RATE_HZ,
        open_house_recording,
        recording_path,
    )
    from csweep_mj.sim.house_agents import make_house_agent
    from csweep_mj.sim.house_measures import GoalTally, run_fields

    if args.start is not None and len(args.start) != args.robots:
        raise UsageError(f"--start gives {len(args.start)} starts for {args.robots} robots")
    if args.robots > 1 and args.world == "model" and (args.record or args.image or args.live):
        raise UsageError(
            "a team in the house model is not recorded or shown live (run it under physics)"
        )
    if args.trace is not None:
        _check_new_output(args.trace, ".jsonl", args.force)
    if args.record is not None:
        _check_new_output(args.record, ".mcap", args.force)
    if args.image is not None:
        _check_new_output(args.image, ".png", args.force)
    _set_inference_threads(args)
    scene = _load_scene(args)
    world = make_house_world(
        args.world, scene, _house_config(args), args.seed, args.robots, args.team_channel
    )
    inner = make_house_agent(args.agent, world, seed=args.seed, policy=args.policy)
    agent = GoalTally(inner, world)
    options = None
    if args.start is not None:
        options = {"start_xy_m": args.start if args.robots > 1 else args.start[0]}
    trace = RunTrace() if args.trace is not None else None
    pose_rate_hz = POSE_RATE_HZ if args.pose_rate_hz is None else args.pose_rate_hz
    with contextlib.ExitStack() as scratch:
        live = scratch.enter_context(_live_view(args, args.robots))
        needed = args.image is not None or live is not None
        record = recording_path(scratch, args.record, needed)
        with contextlib.ExitStack() as stack:
            if record is not None:
                world.observer = stack.enter_context(
                    open_house_recording(
                        record,
                        scene,
                        scene_file=args.scene,
                        agent=args.agent,
                        policy=args.policy,
                        seed=args.seed,
                        command=" ".join(["csweep", *sys.argv[1:]]),
                        pose_rate_hz=pose_rate_hz,
                        camera_hz=camera_hz,
                        camera_px=camera_px,
                        live=live,
                    )
                )
            total_s = args.warmup_s + args.duration_s
            advance = stack.enter_context(_progress_bar(total_s, "sim s", "house eval"))
            measure = evaluate(
                world,
                agent,
                seed=args.seed,
                steps_s=args.duration_s,
                warmup_s=args.warmup_s,
                options=options,
                trace=trace,
                progress=advance,
            )
        _write_trace(args.trace, trace)
        if args.record is not None:
            print(f"recorded {args.record}", file=sys.stderr)
        if args.image is not None:
            from csweep_mj.record.reader import read_recording
            from csweep_mj.record.render import render_recording, write_png

            write_png(args.image, render_recording(read_recording(record)))
            print(f"wrote {args.image}", file=sys.stderr)
    result = {
        "agent": args.agent,
        "world": args.world,
        "scene": args.scene.name,
        "cubicle": _scene_cubicle(world.scene),
        "seed": args.seed,
        **run_fields(world, agent, measure),
    }
    _print_result(result, args.json)
    return 0


def _scene_cubicle(scene: Any) -> list[float] | None:
    """The cubicle's pose ``[x_m, y_m, yaw_rad]`` where the scene has one (its own or moved by
    ``--cubicle``), else None."""
    from csweep_mj.sim.scene import cubicle_pose

    pose = cubicle_pose(scene)
    return None if pose is None else [round(v, 6) for v in pose]


def _cmd_costmap(args: argparse.Namespace) -> int:
    from csweep_mj.sim.costmap import CostmapConfig, CostmapRasterizer, write_costmap

    if args.out is None and args.ros_map is None:
        raise UsageError("costmap needs --out COSTMAP.npy, --ros-map MAP.yaml, or both")
    if args.out is not None:
        _check_new_output(args.out, ".npy", args.force)
    if args.png is not None:
        if args.out is None:
            raise UsageError("--png goes with --out")
        _check_new_output(args.png, ".png", args.force)
    if args.ros_map is not None:
        _check_new_output(args.ros_map, ".yaml", args.force)
        _check_new_output(args.ros_map.with_suffix(".pgm"), ".pgm", args.force)
    scene = _load_scene(args)
    config = CostmapConfig(resolution_m=args.resolution_m)
    costmap = CostmapRasterizer(scene.model, scene.data, config).rasterize(scene.data)
    if args.out is not None:
        write_costmap(costmap, args.out, args.png)
    if args.ros_map is not None:
        from csweep_mj.sim.ros_map import write_ros_map

        write_ros_map(args.ros_map, costmap.grid, costmap.resolution_m, costmap.origin_xy_m)
    height, width = costmap.shape
    blocked = int(costmap.grid.sum())
    print(
        f"{args.out or args.ros_map}: {height}x{width} cells of {costmap.resolution_m:g} m, "
        f"origin ({costmap.origin_xy_m[0]:g}, {costmap.origin_xy_m[1]:g}) m, {blocked} obstacle "
        "cells"
    )
    return 0


def _poses(text: str) -> list[tuple[float, float, float]]:
    """``X,Y,YAW;X,Y,YAW;...`` (metres, metres, degrees) as radians."""
    poses = [_pose(part) for part in text.split(";") if part.strip()]
    if not poses:
        raise argparse.ArgumentTypeError(f"expected X,Y,YAW;X,Y,YAW;..., got {text!r}")
    return poses


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def _positive_float(text: str) -> float:
    value = _non_negative_float(text)
    if value == 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text!r}")
    return value


MAX_SIM_S = 10_000_000
"""The longest simulated time one flag may ask for (about 116 days; the project's longest runs
are 20,000 s): a larger one is a typo that would run for days."""
MAX_TRAINING_STEPS = 100_000_000
"""The most training steps one flag may ask for (250 times the paper's 400,000)."""


def _at_most(parse: Callable[[str], Any], limit: int, unit: str) -> Callable[[str], Any]:
    """``parse``, refusing values above ``limit`` (``unit`` names them in the message)."""

    def parse_at_most(text: str) -> Any:
        value = parse(text)
        if value > limit:
            raise argparse.ArgumentTypeError(f"at most {limit:,} {unit}, got {text!r}")
        return value

    return parse_at_most


_sim_s = _at_most(_positive_int, MAX_SIM_S, "simulated seconds")
_sim_s_float = _at_most(_positive_float, MAX_SIM_S, "simulated seconds")
_warmup_s = _at_most(_non_negative_int, MAX_SIM_S, "simulated seconds")
_training_steps = _at_most(_positive_int, MAX_TRAINING_STEPS, "training steps")
_online_steps = _at_most(_non_negative_int, MAX_TRAINING_STEPS, "training steps")


def _check_new_output(path: Path, suffix: str, force: bool) -> None:
    """Refuses an output path before any work: a wrong suffix, a missing folder, a folder, or
    (without ``--force``) a file that exists: no command replaces a file unasked."""
    if path.suffix != suffix:
        raise UsageError(f"{path}: the output must end in {suffix}")
    if not path.parent.is_dir():
        raise UsageError(f"{path}: folder {path.parent} does not exist")
    if path.is_dir():
        raise UsageError(f"{path} is a folder")
    if path.exists() and not force:
        raise UsageError(f"{path} exists: pass --force to replace it")


def _check_output_dir(path: Path) -> None:
    """Refuses an output folder before any work: a file in its place, or a missing parent."""
    if path.exists() and not path.is_dir():
        raise UsageError(f"{path} is not a folder")
    if not path.parent.is_dir():
        raise UsageError(f"{path}: folder {path.parent} does not exist")


def _check_policy_path(out: Path) -> None:
    """A training's ``--out`` names a ``.pt`` file in a folder that exists.

    Raises:
        UsageError: it does not.
    """
    if out.suffix != ".pt" or not out.parent.is_dir():
        raise UsageError(f"{out}: the policy must be a .pt file in an existing folder")


def _check_resumable(out: Path, resume: Path) -> None:
    """A policy beside a resume state must be readable before the training resumes (a damaged
    one would fail at the first better evaluation, after the work).

    Raises:
        UsageError: it cannot be read.
    """
    from csweep_mj.agents.checkpoint import CheckpointError, load_policy

    try:
        load_policy(out)
    except CheckpointError as err:
        raise UsageError(
            f"{err}; the training state {resume} is kept: move {out} away to resume from it"
        ) from None


def _check_policy_output(out: Path, force: bool) -> None:
    """A training's ``--out``: a resume state beside it resumes the training; an unfinished
    policy with none (a training killed before its first resume state) trains again; a finished
    policy, or any other file, needs ``--force``.

    Raises:
        UsageError: ``out`` holds a finished policy or another file, and ``force`` is not set.
    """
    from csweep_mj.agents.checkpoint import CheckpointError, load_policy

    resume = Path(f"{out}.resume")
    if out.is_dir():
        raise UsageError(f"{out} is a folder")
    if not out.exists():
        return
    if resume.exists():
        _check_resumable(out, resume)
    try:
        finished = load_policy(out).metadata.finished
    except CheckpointError:
        finished = True  # not a policy that a training left: somebody's file
    if finished and not force:
        raise UsageError(
            f"{out} is a finished policy: pass --force to train it again, or choose another --out"
        )
    if finished:
        resume.unlink(missing_ok=True)  # the finished training's state: --force starts over
    elif not resume.exists():
        print(f"{out}: unfinished and no resume state beside it: training again", file=sys.stderr)


def _add_reward_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--reward",
        choices=["telescoping", "smdp-rate"],
        default="telescoping",
        help="reward: the paper's telescoping one, or detections less rho per second",
    )


def _add_rho_rule_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--rho-rule",
        choices=RHO_RULE_NAMES,
        default="auto",
        help="what moves rho: auto (the reward's own), td-error (the paper's), observed "
        "(beyond the paper; eval/rho_drift.md), differential (beyond the paper: every "
        "entry's TD error, Differential Q-learning's rule for off-policy data)",
    )


def _add_world_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--world",
        choices=["physics", "model"],
        default="physics",
        help="physics (MuJoCo, the default) or the fast house model (no physics; "
        "csweep_mj/sim/house_model.py)",
    )


def _add_log_dir_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--log-dir",
        type=_path,
        default=None,
        help="TensorBoard event files of the evaluations, a run per policy (needs the "
        "tensorboard extra); the curve CSV is written beside each policy either way",
    )


def _log_dir(args: argparse.Namespace) -> Path | None:
    """``--log-dir``, checked before any work."""
    if args.log_dir is not None:
        _check_output_dir(args.log_dir)
    return args.log_dir


def _add_force_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true", help="replace output files that exist")


def _cmd_house_collect(args: argparse.Namespace) -> int:
    from csweep_mj.sim.house_data import collect
    from csweep_mj.sim.routes import load_route

    _check_new_output(args.out, ".npz", args.force)
    if args.record is not None:
        _check_new_output(args.record, ".mcap", args.force)
    route = load_route(args.route)
    scene = _load_scene(args)
    command = " ".join(["csweep", *sys.argv[1:]])
    # the data goes beside --out until the recording too is complete: a failed run leaves no
    # new data file and the old one as it was
    data_tmp = args.out.with_name(f".{args.out.name}.{os.getpid()}.tmp")
    try:
        with contextlib.ExitStack() as stack:
            observer = None
            live = stack.enter_context(_live_view(args))
            from csweep_mj.record.house_recording import open_house_recording, recording_path

            record = recording_path(stack, args.record, needed=live is not None)
            if record is not None:
                observer = stack.enter_context(
                    open_house_recording(
                        record,
                        scene,
                        scene_file=args.scene,
                        agent=f"route:{args.route.name}",
                        policy=None,
                        seed=args.seed,
                        command=command,
                        live=live,
                    )
                )
            advance = stack.enter_context(_progress_bar(args.duration_s, "sim s", "collect"))
            summary = collect(
                scene,
                route,
                args.cubicle_poses,
                duration_s=args.duration_s,
                seed=args.seed,
                out=data_tmp,
                move_every_s=args.move_every_s,
                config=_house_config(args),
                command=command,
                progress=advance,
                observer=observer,
            )
        os.replace(data_tmp, args.out)  # the recording closed without an error
    finally:
        data_tmp.unlink(missing_ok=True)  # after a failure (else already renamed)
    if args.record is not None:
        print(f"recorded {args.record}", file=sys.stderr)
    print(f"wrote {args.out}", file=sys.stderr)
    _print_result({"data": str(args.out), **dataclasses.asdict(summary)}, args.json)
    return 0


def _live_address(text: str) -> tuple[str, int]:
    from csweep_mj.record.live import LiveError, parse_address

    try:
        return parse_address(text)
    except LiveError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _live_speed(text: str) -> float:
    """A positive factor, or ``max`` (``inf``: unpaced)."""
    return math.inf if text == "max" else _positive_float(text)


def _add_live_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--live",
        type=_live_address,
        default=None,
        help="[HOST:]PORT: serve the run to Foxglove over its WebSocket protocol (the live "
        "extra); the run starts when a client subscribes",
    )
    p.add_argument(
        "--live-speed",
        type=_live_speed,
        default=None,
        help="simulated seconds per real second of the live view, or max (default 1)",
    )


def _speed_text(speed: float) -> str:
    """``--live-speed`` as the command line gives it."""
    return "max" if math.isinf(speed) else repr(speed)


@contextlib.contextmanager
def _live_view(args: argparse.Namespace, robots: int = 1) -> Any:
    """The ``--live`` server for the command's runs of ``robots`` robots (None without
    ``--live``), waiting for a client before the first run; stopped at the end."""
    if args.live is None:
        if args.live_speed is not None:
            raise UsageError("--live-speed paces --live: add --live [HOST:]PORT")
        yield None
        return
    from csweep_mj.record.live import LiveView

    speed = 1.0 if args.live_speed is None else args.live_speed
    view = LiveView(*args.live, speed=None if math.isinf(speed) else speed, robots=robots)
    try:
        print(
            f"live: open Foxglove and connect to {view.url}; the run starts when it subscribes",
            file=sys.stderr,
            flush=True,
        )
        view.wait_for_client()
        yield view
    finally:
        view.close()


@contextlib.contextmanager
def _progress_bar(total: float, unit: str, what: str) -> Any:
    """A progress bar on stderr when it is a terminal (none otherwise); yields a function that
    moves it to the amount done so far."""
    from tqdm import tqdm

    bar = tqdm(total=total, unit=unit, desc=what, disable=not sys.stderr.isatty())
    try:
        yield lambda done: bar.update(done - bar.n)
    finally:
        bar.close()


_MODEL_ONLY_FLAGS = (
    "init_policy",
    "team_transitions",
    "resolution_m",
    "wheel_noise",
    "stop_prob",
    "furniture_channel",
    "no_wait",
    "network",
    "branches",
    "aux_weight",
    "eval_poses",
    "exclude_poses",
    "buffer_size",
    "epsilon_decay_steps",
    "branch_near_sources",
    "eval_same_starts",
    "physics_check_s",
)
_DATA_ONLY_FLAGS = ("data", "online_steps", "online_epsilon", "conservative_weight")


def _cmd_house_train(args: argparse.Namespace) -> int:
    _check_policy_path(args.out)
    if args.team_transitions == "own" and args.robots == 1:
        raise UsageError("--team-transitions own needs a team (--robots 2 or more)")
    if args.world == "model":
        given = [f for f in _DATA_ONLY_FLAGS if getattr(args, f) not in (None, 0, 0.0)]
        given += [f for f in ("relabel_every_s", "relabel_horizon_s") if getattr(args, f)]
        if given:
            flags = ", ".join("--" + f.replace("_", "-") for f in given)
            raise UsageError(f"{flags}: for --world data only")
        _check_policy_output(args.out, args.force)
        return _train_in_model(args)
    given = [f for f in _MODEL_ONLY_FLAGS if getattr(args, f) is not None]
    given += ["robots"] * (args.robots > 1) + ["team_channel"] * args.team_channel
    if given:
        flags = ", ".join("--" + f.replace("_", "-") for f in given)
        raise UsageError(f"{flags}: for --world model only")
    if args.data is None:
        raise UsageError("--world data needs --data (a file from house collect)")
    _check_policy_output(args.out, args.force)
    return _train_from_data(args)


def _train_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The ``RLearningConfig`` fields that ``house train``'s flags set."""
    return {
        key: value
        for key, value in (
            ("max_steps", args.max_steps),
            ("eval_interval_steps", args.eval_interval),
            ("eval_duration_s", args.eval_duration_s),
            ("patience", args.patience),
            ("threads", args.threads),
            ("learning_rate", args.learning_rate),
            ("target_sync_steps", args.target_sync_steps),
            ("rho_step", args.rho_step),
            ("epsilon_end", args.online_epsilon),
        )
        if value is not None
    }


def _house_train_config(args: argparse.Namespace, spec: Any, **extra: Any) -> Any:
    """The ``RLearningConfig`` of ``house train`` in the world ``spec``, with ``extra``'s
    fields too."""
    from csweep_mj.agents.trainer import RLearningConfig

    return RLearningConfig(
        world=spec,
        reward=args.reward,
        rho_rule=args.rho_rule,
        seed=args.seed,
        device=args.device,
        replay_dtype="float16",
        **_train_overrides(args),
        **extra,
    )


def _train_in_model(args: argparse.Namespace) -> int:
    """``house train --world model``: the trainer of every world, in the house model."""
    from csweep_mj.agents.progress import ConsoleProgress
    from csweep_mj.agents.trainer import train
    from csweep_mj.sim.costmap import CostmapConfig
    from csweep_mj.sim.house_env import HouseConfig
    from csweep_mj.sim.house_model import CubicleDraws, HouseModelSpec, ModelConfig
    from csweep_mj.sim.house_training import check_under_physics

    if args.scene is None:
        raise UsageError("--world model needs --scene")
    house = HouseConfig(
        wheel_speed_noise=args.wheel_noise or 0.0,
        stop_midway_prob=args.stop_prob or 0.0,
        furniture_channel=bool(args.furniture_channel),
        wait_action=not args.no_wait,
        costmap=CostmapConfig(resolution_m=args.resolution_m or MODEL_RESOLUTION_M),
    )
    draws = CubicleDraws(exclude_poses=tuple(args.exclude_poses or ()))
    spec = HouseModelSpec(
        scene=str(args.scene),
        house=house,
        model=ModelConfig(cubicle=draws),
        eval_poses=tuple(args.eval_poses or ()),
        robots=args.robots,
        team_channel=args.team_channel,
    )
    extra = {
        key: value
        for key, value in (
            ("network", args.network),
            ("branches", args.branches),
            ("branch_near_sources", args.branch_near_sources),
            ("aux_weight", args.aux_weight),
            ("buffer_size", args.buffer_size),
            ("epsilon_decay_steps", args.epsilon_decay_steps),
            ("eval_same_starts", args.eval_same_starts),
            ("init_policy", None if args.init_policy is None else str(args.init_policy)),
            ("team_transitions", args.team_transitions),
        )
        if value is not None
    }
    config = _house_train_config(args, spec, **extra)
    progress = ConsoleProgress()
    try:
        command = " ".join(["csweep", *sys.argv[1:]])
        result = train(config, args.out, command, progress, _log_dir(args))
    finally:
        progress.close()
    print(
        f"{result.policy_path}: best DPS {result.best_dps:.4f} in the model at step "
        f"{result.best_step}, {result.steps} steps, {len(result.evaluations)} evaluations"
        + (", stopped early" if result.stopped_early else ""),
        file=sys.stderr,
    )
    if spec.eval_poses:
        duration_s = args.physics_check_s or config.eval_duration_s
        for check in check_under_physics(result.policy_path, spec, duration_s, seed=args.seed):
            x_m, y_m, yaw = check.pose
            print(
                f"under physics, cubicle ({x_m:g}, {y_m:g}, {math.degrees(yaw):.0f} deg): DPS "
                f"{check.dps:.4f}, detections {check.detections}",
                file=sys.stderr,
            )
    return 0


MODEL_RESOLUTION_M = 0.4
"""The house model's default cell: the largest at which every room of the 30 m house stays
reachable (at 0.5 m the inflated costmap closes its doors); 75 x 75 cells."""


def _train_from_data(args: argparse.Namespace) -> int:
    """``house train --world data``: off-policy from route data (the paper's)."""
    from csweep_mj.agents.progress import ConsoleProgress
    from csweep_mj.sim.house_data import read_data
    from csweep_mj.sim.house_training import HouseWorldSpec, train_house

    data = read_data(args.data)
    scene = args.scene if args.scene is not None else Path(data.meta["scene"])
    spec = HouseWorldSpec(scene=str(scene), house=data.house_config)
    config = _house_train_config(args, spec)
    progress = ConsoleProgress()
    try:
        result = train_house(
            data,
            config,
            args.out,
            relabel_every_s=args.relabel_every_s,
            relabel_horizon_s=args.relabel_horizon_s,
            online_steps=args.online_steps,
            conservative_weight=args.conservative_weight,
            online_explore=args.online_explore,
            command=" ".join(["csweep", *sys.argv[1:]]),
            progress=progress,
            log_dir=_log_dir(args),
        )
    finally:
        progress.close()
    print(
        f"{result.policy_path}: best DPS {result.best_dps:.4f} at step {result.best_step}, "
        f"{result.steps} updates, {len(result.evaluations)} evaluations"
        + (", stopped early" if result.stopped_early else ""),
        file=sys.stderr,
    )
    return 0


def _cmd_house_furniture(args: argparse.Namespace) -> int:
    from csweep_mj.record.render import choose_gl_backend

    choose_gl_backend()  # before mujoco is imported: figure4.png is rendered offscreen
    from csweep_mj.experiments.furniture import FurnitureGrid, run_grid, write_outputs

    _check_output_dir(args.out_dir)
    if args.out_dir.is_dir() and any(args.out_dir.iterdir()) and not args.force:
        raise UsageError(f"{args.out_dir} holds earlier results: pass --force to replace them")
    agents = [a for a in args.agents.split(",") if a]
    grid = FurnitureGrid(
        scene=str(args.scene),
        poses=tuple(args.poses),
        agents=tuple(agents),
        seeds=tuple(args.seeds),
        duration_s=args.duration_s,
        out_dir=str(args.out_dir),
        warmup_s=args.warmup_s,
        policy=None if args.policy is None else str(args.policy),
        house=_house_config(args),
        record=args.record,
        command=" ".join(["csweep", *sys.argv[1:]]),
        world=args.world,
        robots=args.robots,
        team_channel=args.team_channel,
    )
    _check_agents(grid)
    if args.live is not None and args.workers not in (None, 1):
        raise UsageError("--live shows one run at a time: leave out --workers or give 1")
    with _live_view(args, grid.robots) as live:
        rows = run_grid(grid, args.workers or os.cpu_count() or 1, _runs_progress(), live)
    paths = write_outputs(grid, rows)
    print(paths["results.md"].read_text())
    for path in paths.values():
        print(f"wrote {path}", file=sys.stderr)
    return 0


def _check_agents(grid: Any) -> None:
    """Builds every agent once at the first pose, so that a bad name or policy fails before
    any run starts (in one line, not in a worker)."""
    from csweep_mj.experiments.furniture import make_house_world
    from csweep_mj.sim.house_agents import make_house_agent
    from csweep_mj.sim.scene import load_scene

    scene = load_scene(grid.scene, cubicle_pose=grid.poses[0], robots=grid.robots)
    kind = "physics" if grid.robots == 1 else grid.world
    world = make_house_world(kind, scene, grid.house, 0, grid.robots, grid.team_channel)
    for agent in grid.agents:
        policy = Path(grid.policy) if agent == "dps-max" else None
        make_house_agent(agent, world, seed=0, policy=policy)


def _runs_progress() -> Callable[[int, int], None]:
    """Prints "runs done / all" on stderr as runs finish."""

    def report(done: int, total: int) -> None:
        print(f"run {done}/{total} done", file=sys.stderr, flush=True)

    return report


def _cmd_import_map(args: argparse.Namespace) -> int:
    """A ROS map_server map (YAML + image) as a house scene (``sim/ros_map.py``)."""
    from csweep_mj.sim.ros_map import read_ros_map, scene_xml
    from csweep_mj.sim.scene import load_scene

    _check_new_output(args.out, ".xml", args.force)
    ros_map = read_ros_map(args.map)
    text = scene_xml(ros_map, args.out, args.wall_height_m, args.unknown_free, args.cubicle)
    trial = args.out.with_name(f".{args.out.stem}.{os.getpid()}.tmp.xml")  # beside it: the
    try:  # cubicle's relative path holds, and a scene that does not load is never written
        trial.write_text(text)
        try:
            load_scene(trial)
        except ValueError as exc:
            raise UsageError(str(exc).replace(trial.name, args.out.name)) from None
        os.replace(trial, args.out)
    finally:
        trial.unlink(missing_ok=True)
    height, width = ros_map.occupancy.shape
    print(
        f"{args.out}: {width} x {height} cells of {ros_map.resolution_m:g} m, "
        f"{text.count('<geom ')} geoms (the floor and the walls' boxes; the robot is added "
        f"at load); costmap: csweep costmap --scene {args.out} "
        f"--resolution-m {ros_map.resolution_m:g} --out costmap.npy"
    )
    return 0


# -- recordings -------------------------------------------------------------------------------


def _cmd_render(args: argparse.Namespace) -> int:
    from csweep_mj.record.reader import read_recording
    from csweep_mj.record.render import (
        RenderConfig,
        choose_gl_backend,
        render_recording,
        write_png,
        write_video,
    )

    _check_new_output(args.out, ".png", args.force)
    if args.video is not None:
        _check_new_output(args.video, ".mp4", args.force)
    choose_gl_backend()
    recording = read_recording(args.recording)
    config = RenderConfig(width_px=args.size_px, height_px=args.size_px)
    image = render_recording(recording, from_s=args.from_s, to_s=args.to_s, config=config)
    write_png(args.out, image)
    print(f"wrote {args.out}")
    if args.video is not None:
        frames = max(1, round(config.video_duration_s * config.video_fps))
        with _progress_bar(frames, "frames", "render") as advance:
            write_video(
                recording,
                args.video,
                from_s=args.from_s,
                to_s=args.to_s,
                config=config,
                progress=advance,
            )
        print(f"wrote {args.video}")
    return 0


def _cmd_recover(args: argparse.Namespace) -> int:
    from csweep_mj.record.recover import recover

    _check_new_output(args.output, ".mcap", args.force)
    summary = recover(args.input, args.output)
    print(json.dumps(dataclasses.asdict(summary), sort_keys=True, default=str))
    return 0


# -- sweep ------------------------------------------------------------------------------------


def _names(choices: Sequence[str]) -> Callable[[str], list[str]]:
    """A type for ``a,b,c`` lists of ``choices``."""

    def parse(text: str) -> list[str]:
        names = [part.strip() for part in text.split(",") if part.strip()]
        wrong = [n for n in names if n not in choices]
        if not names or wrong:
            raise argparse.ArgumentTypeError(
                f"expected some of {', '.join(choices)} separated by commas, got {text!r}"
            )
        return _distinct(names, text)

    return parse


def _int_list(text: str) -> list[int]:
    """``a,b,c`` or ``a-b`` (inclusive), each >= 0, none repeated."""
    values: list[int] = []
    for part in text.split(","):
        if part.strip().startswith("-"):
            raise argparse.ArgumentTypeError(f"must be non-negative integers, got {text!r}")
        low, dash, high = part.partition("-")
        if dash:
            first, last = _non_negative_int(low), _non_negative_int(high)
            if last < first:
                raise argparse.ArgumentTypeError(f"empty range {part!r}")
            values += range(first, last + 1)
        else:
            values.append(_non_negative_int(part))
    return _distinct(values, text)


def _cmd_sweep(args: argparse.Namespace) -> int:
    """Trains and compares every configuration of the paper's grid (``experiments.sweep``)."""
    from csweep_mj.experiments.sweep import (
        Sweep,
        SweepTask,
        check_ray_address,
        check_settings,
        grid_tasks,
        pending,
        run_sweep,
    )

    if args.dir is None:
        raise UsageError("sweep needs --dir SWEEP_DIR (or: csweep sweep report SWEEP_DIR)")
    _check_output_dir(args.dir)
    if any(b < 1 for b in args.bounds):
        raise UsageError("--bounds must be at least 1")
    template = SweepTask(
        events="",
        bound=0,
        reward="",
        instances=tuple(args.instances),
        max_steps=args.max_steps,
        eval_interval_steps=args.eval_interval,
        eval_duration_s=args.eval_duration_s,
        patience=args.patience,
        train_seed=args.seed,
        seeds=tuple(args.seeds),
        steps_s=args.steps,
        device=args.device,
    )
    tasks = grid_tasks(args.events, args.bounds, args.reward, template, args.rho_rule)
    sweep = Sweep(directory=str(args.dir), tasks=tasks)
    check_settings(sweep)
    if args.executor == "ray" and args.ray_address is not None:
        check_ray_address(args.ray_address)  # before any folder or line: Ray would retry forever
    todo = pending(sweep)
    print(
        f"sweep {args.dir}: {len(tasks)} tasks, {len(tasks) - len(todo)} done, {len(todo)} to "
        f"run ({args.executor} executor)",
        file=sys.stderr,
        flush=True,
    )

    def report(task: Any, done: int, total: int) -> None:
        result = json.loads(sweep.result_path(task).read_text())
        cell = result["comparison"]["overall"]["dps_diff_pct.adt-greedy"]
        shown = "-" if cell["mean"] is None else f"{cell['mean']:+.1f}%"
        print(
            f"task {task.name} done ({done}/{total} of this run): DPS {shown} vs adt-greedy",
            file=sys.stderr,
            flush=True,
        )

    args.dir.mkdir(exist_ok=True)
    run_sweep(sweep, args.executor, args.workers, args.ray_address, report, _log_dir(args))
    print(
        f"all {len(tasks)} tasks done; the report: csweep sweep report {args.dir} --out DIR",
        file=sys.stderr,
    )
    return 0


def _cmd_sweep_report(args: argparse.Namespace) -> int:
    from csweep_mj.experiments.sweep_report import write_report

    _check_output_dir(args.out)
    names = ("paper_grid.json", "paper_grid.md", "figure3_dps.png", "figure3_adt.png")
    existing = [n for n in names if (args.out / n).exists()]
    if existing and not args.force:
        raise UsageError(f"{args.out} holds {', '.join(existing)}: pass --force to replace them")
    args.out.mkdir(exist_ok=True)
    paths = write_report(args.sweep_dir, args.out)
    print(paths["paper_grid.md"].read_text(), end="")
    for path in paths.values():
        print(f"wrote {path}", file=sys.stderr)
    return 0


def _cmd_curve(args: argparse.Namespace) -> int:
    """A policy's evaluation curve (``agents.curves``)."""
    from csweep_mj.agents.curves import plot_curve, policy_curve

    _check_new_output(args.out, ".png", args.force)
    points, kept_step = policy_curve(args.policy)
    plot_curve(points, args.out, f"{args.policy.name}: greedy evaluations", kept_step)
    print(f"wrote {args.out} ({len(points)} evaluations)", file=sys.stderr)
    return 0


def _cmd_list(args: argparse.Namespace) -> int:
    """What ships, one line each (``csweep_mj.catalog``)."""
    from csweep_mj.catalog import catalog_lines

    print("\n".join(catalog_lines(args.kind)))
    return 0


# -- bench, demo ------------------------------------------------------------------------------


def _cmd_bench(args: argparse.Namespace) -> int:
    from csweep_mj.record.render import choose_gl_backend

    heads = {o.split(".")[0] for o in args.only}  # a row prefix names its group's rows
    groups = sorted({g for row_groups in BENCH_MODULES.values() for g in row_groups})
    unknown = [o for o in args.only if o.split(".")[0] not in groups]
    if unknown:
        raise UsageError(
            f"no benchmark rows start with {', '.join(unknown)}; the rows' groups are "
            f"{', '.join(groups)}"
        )
    choose_gl_backend()  # the record rows render offscreen: pick the backend before mujoco loads
    rows = []
    for name, row_groups in BENCH_MODULES.items():
        if args.only and not heads & set(row_groups):
            continue
        module = importlib.import_module(f"csweep_mj.benchmarks.{name}")
        for row in module.rows(quick=args.quick):
            if args.only and not any(row.name.startswith(o) for o in args.only):
                continue
            rows.append(row)
            if not args.json:
                ratio = f"  x{row.ratio:.3g} vs {row.reference_name}" if row.ratio else ""
                verdict = {None: "", True: "  [meets target]", False: "  [MISSES target]"}
                target = f"  target {row.target:g}" if row.target is not None else ""
                print(
                    f"{row.name:<44} {row.value:>12.4g} {row.unit:<14}{ratio}{target}"
                    f"{verdict[row.meets_target]}",
                    flush=True,
                )
    if args.json:
        print(json.dumps([row.as_dict() for row in rows], indent=1))
    missed = [o for o in args.only if not any(row.name.startswith(o) for row in rows)]
    if missed:
        raise UsageError(f"no benchmark rows start with {', '.join(missed)}")
    return 0


DEMO_POSES = "-7.5,7.5,0;-11,11,0;-11,4,-90"
"""The demo's cubicle poses: two in the range house_dependent.pt's training drew the cubicle
from, then one its draws left out (never seen)."""


def _cmd_demo(args: argparse.Namespace) -> int:
    """The README's main job: the shipped house policy against the baselines on moved furniture."""
    from csweep_mj.paths import POLICIES_DIR, RECORDINGS_DIR, SCENES_DIR

    out_dir = RECORDINGS_DIR / "demo"
    RECORDINGS_DIR.mkdir(parents=True, exist_ok=True)  # an installed package: under this folder
    furniture = build_parser().parse_args(
        [
            "house",
            "furniture",
            "--scene",
            str(SCENES_DIR / "house_default.xml"),
            "--policy",
            str(POLICIES_DIR / "house" / "house_dependent.pt"),
            f"--poses={DEMO_POSES}",
            "--agents",
            "dps-max,adt-greedy,coverage",
            "--seeds",
            "0",
            "--duration-s",
            str(args.house_s),
            "--wheel-noise",
            "0.1",
            "--stop-prob",
            "0.05",
            "--out-dir",
            str(out_dir),
            "--record",
            "--force",  # the demo's own folder: each demo replaces the last one's
        ]
        + ([] if args.workers is None else ["--workers", str(args.workers)])
        + ([] if args.live is None else [f"--live={args.live[0]}:{args.live[1]}"])
        + ([] if args.live_speed is None else [f"--live-speed={_speed_text(args.live_speed)}"])
    )
    print(
        f"house: DPS-max (policies/house/house_dependent.pt), ADT-greedy and coverage on "
        f"house_default.xml, {args.house_s} simulated seconds at each of three cubicle poses "
        "(two seen in training, one not)\n",
        flush=True,
    )
    _cmd_house_furniture(furniture)
    print(
        f"recordings (open in Foxglove): {out_dir / 'runs'}\n"
        f"Figure 4 (the DPS-max paths): {out_dir / 'figure4.png'}\n"
        f"table and every run: {out_dir / 'results.md'}, {out_dir / 'results.json'}"
    )
    return 0


# -- parser -----------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """The ``csweep`` argument parser."""
    parser = _Parser(
        prog="csweep",
        description="Continual area sweeping: DPS-max, ADT-greedy and coverage in a gridworld "
        "and a MuJoCo house.",
    )
    parser.add_argument("--version", action="version", version=f"csweep {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    grid = commands.add_parser("grid", help="the abstract gridworld")
    grid_commands = grid.add_subparsers(dest="grid_command", required=True, parser_class=_Parser)
    ev = grid_commands.add_parser("eval", help="evaluate an agent on a gridworld instance")
    ev.add_argument("--agent", required=True, help="adt-greedy, coverage, random, dps-max")
    _add_grid_world_args(ev, _non_negative_int, "instance seed")
    ev.add_argument("--seed", type=_non_negative_int, default=0, help="run seed")
    ev.add_argument("--steps", type=_sim_s, required=True, help="simulated seconds")
    ev.add_argument("--warmup", type=_warmup_s, default=0, help="seconds run first")
    ev.add_argument("--policy", type=_shipped("policies"), default=None, help=POLICY_HELP)
    ev.add_argument(
        "--start-cells",
        type=_start_cells,
        default=None,
        help="C1,C2,...: each robot's start cell, distinct (default: drawn from the seed)",
    )
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    _add_trace_arg(ev)
    _add_force_arg(ev)
    _add_threads_arg(ev)
    ev.set_defaults(func=_cmd_grid_eval)

    house = commands.add_parser("house", help="the MuJoCo house")
    house_commands = house.add_subparsers(dest="house_command", required=True, parser_class=_Parser)
    hev = house_commands.add_parser("eval", help="evaluate an agent in a house scene")
    hev.add_argument("--agent", required=True, help="adt-greedy, coverage, random, dps-max")
    _add_scene_args(hev)
    hev.add_argument("--duration-s", type=_sim_s, required=True, help="simulated seconds")
    hev.add_argument("--warmup-s", type=_warmup_s, default=0, help="seconds run first")
    hev.add_argument("--seed", type=_non_negative_int, default=0, help="run seed")
    hev.add_argument(
        "--start",
        type=_xy_list,
        default=None,
        help="robot start X,Y (m); a team's X,Y;X,Y;... (one per robot; default: from --seed)",
    )
    hev.add_argument("--policy", type=_shipped("policies"), default=None, help=POLICY_HELP)
    _add_world_arg(hev)
    _add_house_config_args(hev)
    _add_team_args(hev, "csweep_mj/sim/team_house.py")
    hev.add_argument("--json", action="store_true", help="print one JSON object")
    _add_trace_arg(hev)
    _add_force_arg(hev)
    _add_threads_arg(hev)
    hev.add_argument("--record", type=_path, default=None, help="write an MCAP recording")
    hev.add_argument("--image", type=_path, default=None, help="write a top-down path image")
    hev.add_argument(
        "--pose-rate-hz",
        type=_positive_float,
        default=None,
        help="recorded robot poses per second (5; with --record)",
    )
    hev.add_argument(
        "--camera-hz",
        type=_non_negative_float,
        default=None,
        help="/camera/top rate (0: off; with --record)",
    )
    hev.add_argument(
        "--camera-px", type=_image_px, default=None, help="/camera/top size (320; with --record)"
    )
    _add_live_args(hev)
    hev.set_defaults(func=_cmd_house_eval)

    cost = commands.add_parser("costmap", help="rasterise a scene to an occupancy grid")
    _add_scene_args(cost)
    cost.add_argument("--out", type=_path, default=None, help="output .npy (uint8, 1 = obstacle)")
    cost.add_argument(
        "--ros-map",
        type=_path,
        default=None,
        help="also (or only) a map_server map: this YAML and a PGM beside it, for Nav2",
    )
    cost.add_argument("--png", type=_path, default=None, help="also write a picture (north up)")
    cost.add_argument(
        "--resolution-m", type=_positive_float, default=0.1, help="cell size in m (0.1)"
    )
    _add_force_arg(cost)
    cost.set_defaults(func=_cmd_costmap)

    imp = commands.add_parser("import-map", help="a ROS map_server map as a house scene (MJCF)")
    imp.add_argument(
        "map", type=_shipped("maps"), help="the map's YAML file (its image beside it), or a name"
    )
    imp.add_argument("--out", type=_path, required=True, help="the scene to write (.xml)")
    imp.add_argument(
        "--wall-height-m", type=_positive_float, default=1.0, help="obstacle height (1 m)"
    )
    imp.add_argument("--cubicle", type=_pose, default=None, help="X,Y,YAW (m, m, degrees)")
    imp.add_argument(
        "--unknown-free", action="store_true", help="unknown cells are free (default: blocked)"
    )
    _add_force_arg(imp)
    imp.set_defaults(func=_cmd_import_map)

    render = commands.add_parser("render", help="draw a recording top-down (PNG, optional MP4)")
    render.add_argument("recording", type=_path, help="an MCAP recording")
    render.add_argument("--out", type=_path, required=True, help="output PNG")
    render.add_argument("--from-s", type=float, default=None, help="start of the window (s)")
    render.add_argument("--to-s", type=float, default=None, help="end of the window (s)")
    render.add_argument("--size", dest="size_px", type=_image_px, default=1024, help="pixels")
    render.add_argument("--video", type=_path, default=None, help="also write an MP4 of the run")
    _add_force_arg(render)
    render.set_defaults(func=_cmd_render)

    rec = commands.add_parser("recover", help="rewrite a killed run's recording, indexed")
    rec.add_argument("input", type=_path, help="the damaged or unfinished MCAP")
    rec.add_argument("output", type=_path, help="the new MCAP to write")
    _add_force_arg(rec)
    rec.set_defaults(func=_cmd_recover)

    cmp_ = grid_commands.add_parser(
        "compare", help="an agent against both readings of ADT-greedy, same seeds"
    )
    cmp_.add_argument("--agent", default="dps-max", help="the compared agent (dps-max)")
    cmp_.add_argument(
        "--policy",
        type=_shipped("policies"),
        default=None,
        help="DPS-max checkpoint or shipped name ({instance} for several)",
    )
    cmp_.add_argument(
        "--baselines",
        type=_agent_names,
        default=["adt-greedy", "adt-greedy-total"],
        help="agents compared with (adt-greedy,adt-greedy-total)",
    )
    _add_grid_world_args(cmp_, _instances, "instance seed, or seeds a,b,c compared one by one")
    cmp_.add_argument("--seeds", type=_seeds, default=[0, 1, 2, 3, 4], help="run seeds a,b,c")
    cmp_.add_argument("--steps", type=_sim_s, default=20_000, help="simulated seconds")
    cmp_.add_argument("--warmup", type=_warmup_s, default=0, help="seconds run first")
    cmp_.add_argument("--json", action="store_true", help="print one JSON object")
    cmp_.add_argument("--markdown", type=_path, default=None, help="write the table (FILE.md)")
    _add_force_arg(cmp_)
    cmp_.add_argument(
        "--workers", type=_positive_int, default=os.cpu_count() or 1, help="worker processes"
    )
    _add_threads_arg(cmp_)
    cmp_.set_defaults(func=_cmd_grid_compare)

    tr = grid_commands.add_parser("train", help="train DPS-max (Deep R-learning) on instances")
    _add_grid_world_args(tr, _instances, "instance seed, or seeds a,b,c trained together")
    tr.add_argument("--seed", type=_non_negative_int, default=0, help="training seed")
    tr.add_argument(
        "--out", required=True, help="policy file ({instance} for several); X.csv: its curve"
    )
    _add_log_dir_arg(tr)
    _add_reward_arg(tr)
    _add_rho_rule_arg(tr)
    tr.add_argument("--max-steps", type=_training_steps, default=None, help="training-step cap")
    tr.add_argument("--eval-interval", type=_training_steps, default=None, help="steps per eval")
    tr.add_argument("--patience", type=_positive_int, default=None, help="evals w/o progress")
    tr.add_argument(
        "--threads", type=_positive_int, default=None, help="CPU threads (default 2; same weights)"
    )
    tr.add_argument("--device", default="cpu", help="cpu or cuda")
    _add_team_transitions_arg(tr)
    _add_force_arg(tr)
    tr.set_defaults(func=_cmd_grid_train)

    col = house_commands.add_parser("collect", help="drive a route, log off-policy data")
    _add_scene_args(col)
    col.add_argument(
        "--route", type=_shipped("routes"), required=True, help="route file or shipped name"
    )
    col.add_argument(
        "--cubicle-poses", type=_poses, default=[], help="X,Y,YAW;X,Y,YAW;... visited in turn"
    )
    col.add_argument("--duration-s", type=_sim_s_float, required=True, help="simulated s")
    col.add_argument("--move-every-s", type=_sim_s_float, default=600.0, help="s per pose")
    col.add_argument("--seed", type=_non_negative_int, default=0, help="run seed")
    _add_house_config_args(col)
    col.add_argument("--out", type=_path, required=True, help="data file (.npz)")
    col.add_argument("--record", type=_path, default=None, help="also write the drive as MCAP")
    col.add_argument("--json", action="store_true", help="print one JSON object")
    _add_force_arg(col)
    _add_live_args(col)
    col.set_defaults(func=_cmd_house_collect)

    htr = house_commands.add_parser(
        "train", help="train DPS-max off-policy from route data, or online in the house model"
    )
    htr.add_argument(
        "--world",
        choices=["data", "model"],
        default="data",
        help="data: off-policy from --data (the paper's); model: online in the fast house model "
        "with the cubicle randomised (beyond the paper; needs --scene)",
    )
    htr.add_argument("--data", type=_path, default=None, help="data file from house collect")
    htr.add_argument(
        "--scene", type=_shipped("scenes"), default=None, help="scene (default: the data's)"
    )
    htr.add_argument("--out", type=_path, required=True, help="policy file (.pt); X.csv: its curve")
    _add_log_dir_arg(htr)
    _add_team_args(htr, "csweep_mj/sim/team_house_model.py; --world model")
    _add_reward_arg(htr)
    _add_rho_rule_arg(htr)
    htr.add_argument(
        "--relabel-every-s",
        type=_non_negative_float,
        default=0.0,
        help="also relabel a drive's sighting every this many s as an action (0: off)",
    )
    htr.add_argument(
        "--relabel-horizon-s",
        type=_non_negative_float,
        default=0.0,
        help="also relabel every state this many s after a decision as an action from it "
        "(beyond the paper; 0: off)",
    )
    htr.add_argument(
        "--online-steps",
        type=_online_steps,
        default=0,
        help="then drive epsilon-greedily under physics for this many steps (0: off)",
    )
    htr.add_argument(
        "--online-epsilon",
        type=_unit_fraction,
        default=None,
        help="exploration probability of the online steps (default 0.1, DQN's)",
    )
    htr.add_argument(
        "--online-explore",
        choices=["free", "data"],
        default="free",
        help="where the online steps' random goals and starts come from: any free cell (the "
        "paper's) or the cells the data chose (beyond the paper)",
    )
    htr.add_argument("--max-steps", type=_training_steps, default=None, help="update cap")
    htr.add_argument("--eval-interval", type=_training_steps, default=None, help="updates per eval")
    htr.add_argument("--eval-duration-s", type=_sim_s_float, default=None, help="s per eval")
    htr.add_argument("--patience", type=_positive_int, default=None, help="evals w/o progress")
    htr.add_argument("--learning-rate", type=_positive_float, default=None, help="Adam step")
    htr.add_argument(
        "--target-sync-steps", type=_positive_int, default=None, help="updates per target sync"
    )
    htr.add_argument(
        "--rho-step",
        type=_positive_float,
        default=None,
        help="rho's step size (default: the paper's 0.0001; beyond the paper when set)",
    )
    htr.add_argument(
        "--conservative-weight",
        type=_non_negative_float,
        default=0.0,
        help="weight of CQL's penalty on unchosen cells (beyond the paper; 0: off)",
    )
    htr.add_argument("--seed", type=_non_negative_int, default=0, help="training seed")
    htr.add_argument("--threads", type=_positive_int, default=None, help="CPU threads")
    htr.add_argument("--device", default="cpu", help="cpu or cuda")
    model = htr.add_argument_group("--world model (the house model; each beyond the paper)")
    model.add_argument(
        "--resolution-m", type=_positive_float, default=None, help="cell size in m (default 0.4)"
    )
    model.add_argument(
        "--wheel-noise",
        type=_unit_fraction,
        default=None,
        metavar="FRAC",
        help="relative std of each wheel's speed (default 0; the furniture tables use 0.1)",
    )
    model.add_argument(
        "--stop-prob",
        type=_unit_fraction,
        default=None,
        metavar="P",
        help="chance per drive of stopping midway (default 0; the furniture tables use 0.05)",
    )
    model.add_argument(
        "--no-wait",
        action="store_const",
        const=True,
        default=None,
        help="leave the robot's own cell (a one-second wait) out of the goals: every decision "
        "drives (policies trained so keep it off wherever they run)",
    )
    model.add_argument(
        "--furniture-channel",
        action="store_const",
        const=True,
        default=None,
        help="a 4th observation channel marking the cubicle's cells",
    )
    model.add_argument(
        "--network",
        choices=["auto", "paper", "grid20", "unet", "unet-aux"],
        default=None,
        help="Q-network: the paper's encoder-decoder (auto, paper, grid20) or the U-Net (unet, "
        "unet-aux with the auxiliary head; beyond the paper)",
    )
    model.add_argument(
        "--branches",
        type=_non_negative_int,
        default=None,
        help="other goals simulated from each decision's state, stored as transitions",
    )
    model.add_argument(
        "--branch-near-sources",
        type=_unit_fraction,
        default=None,
        metavar="FRAC",
        help="share of the branch goals drawn near the event sources (the simulator's "
        "knowledge, in training only)",
    )
    model.add_argument(
        "--aux-weight",
        type=_non_negative_float,
        default=None,
        help="weight of the auxiliary head's loss on the true event-rate map (unet-aux)",
    )
    model.add_argument(
        "--eval-poses",
        type=_poses,
        default=None,
        help="X,Y,YAW;... the greedy evaluations' cubicle poses (held out from the draws)",
    )
    model.add_argument(
        "--exclude-poses",
        type=_poses,
        default=None,
        help="X,Y,YAW;... poses never drawn nor evaluated (kept unseen for the furniture table)",
    )
    model.add_argument(
        "--buffer-size", type=_positive_int, default=None, help="replay transitions kept"
    )
    model.add_argument(
        "--epsilon-decay-steps",
        type=_non_negative_int,
        default=None,
        help="steps of epsilon's decay from 1 to its end (default 50,000)",
    )
    model.add_argument(
        "--init-policy",
        type=_shipped("policies"),
        default=None,
        help="beyond the paper: start from this policy's weights and rho (a channel it lacks, "
        "such as the team channel, at zero weight: a team from the single-robot policy)",
    )
    _add_team_transitions_arg(model)
    model.add_argument(
        "--eval-same-starts",
        action="store_const",
        const=True,
        default=None,
        help="every evaluation from the same seeds (starts and events), so that evaluations "
        "differ by the weights alone",
    )
    model.add_argument(
        "--physics-check-s",
        type=_sim_s_float,
        default=None,
        help="then run the kept weights under physics at each --eval-poses for this long "
        "(default: the evaluations' duration)",
    )
    _add_force_arg(htr)
    htr.set_defaults(func=_cmd_house_train)

    fur = house_commands.add_parser(
        "furniture", help="the furniture experiment: every pose x agent x seed, table, figure"
    )
    fur.add_argument(
        "--scene", type=_shipped("scenes"), required=True, help="scene MJCF file or shipped name"
    )
    fur.add_argument("--poses", type=_poses, required=True, help="X,Y,YAW;X,Y,YAW;... (degrees)")
    fur.add_argument("--agents", default="dps-max,adt-greedy,coverage", help="names a,b,c")
    fur.add_argument("--policy", type=_shipped("policies"), default=None, help=POLICY_HELP)
    _add_world_arg(fur)
    fur.add_argument("--seeds", type=_seeds, default=[0, 1, 2], help="run seeds a,b,c")
    fur.add_argument("--duration-s", type=_sim_s, required=True, help="simulated s")
    fur.add_argument("--warmup-s", type=_warmup_s, default=0, help="seconds run first")
    _add_house_config_args(fur)
    _add_team_args(fur, "csweep_mj/sim/team_house.py")
    fur.add_argument("--out-dir", type=_path, required=True, help="folder of the outputs")
    fur.add_argument("--record", action="store_true", help="record every run (MCAP)")
    _add_force_arg(fur)
    fur.add_argument(
        "--workers", type=_positive_int, default=None, help="worker processes (default: CPUs)"
    )
    _add_live_args(fur)
    fur.set_defaults(func=_cmd_house_furniture)

    sw = commands.add_parser(
        "sweep", help="the paper's grid: train and compare every events x bound x reward"
    )
    sw.add_argument(
        "--events",
        type=_names(("binomial", "periodic")),
        default=["binomial", "periodic"],
        help="event models a,b",
    )
    sw.add_argument("--bounds", type=_int_list, default=[1, 2, 3, 4, 5, 6], help="e.g. 1-6")
    sw.add_argument("--instances", type=_int_list, default=list(range(8)), help="e.g. 0-7")
    sw.add_argument(
        "--reward",
        type=_names(("telescoping", "smdp-rate")),
        default=["telescoping"],
        help="rewards a,b (telescoping, smdp-rate)",
    )
    sw.add_argument(
        "--rho-rule",
        type=_names(RHO_RULE_NAMES),
        default=["auto"],
        help="rho rules a,b (see train's --rho-rule); a rule other than auto names its task "
        "folder EVENTS_bB_REWARD_rho-RULE",
    )
    sw.add_argument("--dir", type=_path, default=None, help="the sweep's folder (SWEEP_DIR)")
    _add_log_dir_arg(sw)
    sw.add_argument(
        "--executor",
        choices=["local", "ray"],
        default="local",
        help="local worker processes, or Ray tasks",
    )
    sw.add_argument(
        "--ray-address", default=None, help="a running Ray cluster (default: start one)"
    )
    sw.add_argument(
        "--workers", type=_positive_int, default=os.cpu_count() or 1, help="local tasks at once"
    )
    sw.add_argument("--max-steps", type=_training_steps, default=200_000, help="training-step cap")
    sw.add_argument("--eval-interval", type=_training_steps, default=20_000, help="steps per eval")
    sw.add_argument(
        "--eval-duration-s", type=_sim_s_float, default=2_000.0, help="s per greedy eval"
    )
    sw.add_argument("--patience", type=_positive_int, default=10, help="evals w/o progress")
    sw.add_argument("--seed", type=_non_negative_int, default=0, help="training seed")
    sw.add_argument("--seeds", type=_seeds, default=[0, 1, 2, 3, 4], help="comparison seeds")
    sw.add_argument("--steps", type=_sim_s, default=20_000, help="s per comparison run")
    sw.add_argument("--device", default="cpu", help="cpu or cuda")
    sw.set_defaults(func=_cmd_sweep)
    sweep_commands = sw.add_subparsers(dest="sweep_command", parser_class=_Parser)
    srep = sweep_commands.add_parser("report", help="the sweep's table and Figure 3")
    srep.add_argument("sweep_dir", type=_path, help="the sweep's folder")
    srep.add_argument("--out", type=_path, required=True, help="folder of the report")
    _add_force_arg(srep)
    srep.set_defaults(func=_cmd_sweep_report)

    crv = commands.add_parser(
        "curve", help="a policy's training curve as a PNG: greedy DPS and rho against steps"
    )
    crv.add_argument("policy", type=_shipped("policies"), help="policy file or shipped name")
    crv.add_argument("--out", type=_path, required=True, help="the picture to write (.png)")
    _add_force_arg(crv)
    crv.set_defaults(func=_cmd_curve)

    lst = commands.add_parser(
        "list", help="the shipped scenes, policies, routes or maps, by the names commands take"
    )
    lst.add_argument("kind", choices=["scenes", "policies", "routes", "maps"], help="what to list")
    lst.set_defaults(func=_cmd_list)

    bench = commands.add_parser("bench", help="benchmarks (ratios against in-run references)")
    bench.add_argument("--json", action="store_true", help="print the rows as JSON")
    bench.add_argument("--quick", action="store_true", help="fewer repeats")
    bench.add_argument("--only", nargs="*", default=[], help="row-name prefixes to run")
    bench.set_defaults(func=_cmd_bench)

    demo = commands.add_parser("demo", help="the main job: the house policy on moved furniture")
    demo.add_argument("--house-s", type=_sim_s, default=600, help="run length (sim s)")
    demo.add_argument("--workers", type=_positive_int, default=None, help="worker processes")
    _add_live_args(demo)
    demo.set_defaults(func=_cmd_demo)
    return parser


def _check_team_flags(args: argparse.Namespace) -> None:
    """Refuses a team's flag (``_add_team_args``, ``--team-exclusion``) given without a team, on
    every command that has them."""
    for flag in ("team_channel", "team_exclusion"):
        if getattr(args, flag, False) and args.robots == 1:
            raise UsageError(f"--{flag.replace('_', '-')} needs a team (--robots 2 or more)")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``csweep``."""
    args = build_parser().parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        _check_team_flags(args)
        return func(args)
    except (ValueError, OSError) as exc:
        if os.environ.get("CSWEEP_DEBUG"):
            raise
        message = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
        sys.stderr.write(f"csweep: error: {message}\n")
        return EXIT_USAGE
    except KeyboardInterrupt:
        sys.stderr.write("csweep: interrupted\n")
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
