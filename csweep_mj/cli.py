"""The ``csweep`` command.

Every failure the user can cause (a bad flag, a malformed file, an impossible request) ends in
one line on stderr and exit code 2; set ``CSWEEP_DEBUG=1`` to see the traceback instead.
"""

from __future__ import annotations

import argparse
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
BENCH_MODULES = ("grid", "planner", "physics")


class UsageError(ValueError):
    """A request that cannot be carried out as given."""


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr."""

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
        shown = f"{value:.6g}" if isinstance(value, float) else value
        print(f"{key:<{width}}  {shown}")


# -- grid -------------------------------------------------------------------------------------


def _add_grid_world_args(p: argparse.ArgumentParser) -> None:
    from csweep_mj.core.events import EventKind

    p.add_argument("--events", required=True, choices=[k.value for k in EventKind])
    p.add_argument("--bound", required=True, type=_bound, help="per-cell bound (1-6, or inf)")
    p.add_argument("--instance", required=True, type=_non_negative_int, help="instance seed")
    p.add_argument("--map", type=Path, default=None, help="map file (default: house20)")
    p.add_argument("--alpha", type=float, default=None, help="uncertainty rate alpha (1/s)")
    p.add_argument("--lifetime-s", type=float, default=None, help="events vanish after this")
    p.add_argument("--person-channel", action="store_true", help="observe the person's cell")


def _grid_world(args: argparse.Namespace) -> Any:
    from csweep_mj.core.gridworld import GridWorldConfig, make_gridworld

    alpha = args.alpha if args.alpha is not None else GridWorldConfig.alpha_per_s
    return make_gridworld(
        args.events,
        args.bound,
        args.instance,
        alpha_per_s=alpha,
        person_channel=args.person_channel,
        lifetime_s=args.lifetime_s,
        map_path=args.map,
    )


def _cmd_grid_eval(args: argparse.Namespace) -> int:
    from csweep_mj.agents import make_agent
    from csweep_mj.evaluation import evaluate

    world = _grid_world(args)
    agent = make_agent(args.agent, world, seed=args.seed, policy=args.policy)
    measure = evaluate(world, agent, seed=args.seed, steps_s=args.steps, warmup_s=args.warmup)
    result = {
        "agent": args.agent,
        "events": args.events,
        "bound": args.bound,
        "instance": args.instance,
        "seed": args.seed,
        "map": world.grid_map.name,
        **measure.as_dict(),
    }
    _print_result(result, args.json)
    return 0


# -- bench, demo ------------------------------------------------------------------------------


def _cmd_bench(args: argparse.Namespace) -> int:
    rows = []
    for name in BENCH_MODULES:
        if args.only and not any(name.startswith(o) or o.startswith(name) for o in args.only):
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
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    """The README's main job: baselines on the gridworld, paired on the same instances and seeds."""
    from csweep_mj.agents import AGENT_NAMES, make_agent
    from csweep_mj.core.gridworld import make_gridworld
    from csweep_mj.evaluation import evaluate

    print(f"{'events':<9}{'bound':>6}{'inst':>5}  {'agent':<11}{'DPS':>8}{'DPS max':>8}{'ADT s':>9}")
    for events in ("binomial", "periodic"):
        for instance in range(args.instances):
            for name in AGENT_NAMES:
                world = make_gridworld(events, 1, instance)
                agent = make_agent(name, world, seed=0)
                m = evaluate(world, agent, seed=0, steps_s=args.steps, warmup_s=args.warmup)
                adt = f"{m.adt:9.1f}" if m.adt is not None else f"{'-':>9}"
                print(
                    f"{events:<9}{1:>6}{instance:>5}  {name:<11}{m.dps:8.4f}"
                    f"{m.dps_upper_bound:8.4f}{adt}",
                    flush=True,
                )
    return 0


# -- parser -----------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """The ``csweep`` argument parser."""
    parser = _Parser(prog="csweep", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"csweep {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    grid = commands.add_parser("grid", help="the abstract gridworld")
    grid_commands = grid.add_subparsers(dest="grid_command", required=True, parser_class=_Parser)
    ev = grid_commands.add_parser("eval", help="evaluate an agent on a gridworld instance")
    ev.add_argument("--agent", required=True, help="adt-greedy, coverage, random, dps-max")
    _add_grid_world_args(ev)
    ev.add_argument("--seed", type=_int, default=0, help="run seed")
    ev.add_argument("--steps", type=_positive_int, required=True, help="simulated seconds")
    ev.add_argument("--warmup", type=_non_negative_int, default=0, help="seconds run first")
    ev.add_argument("--policy", type=Path, default=None, help="checkpoint (dps-max)")
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.set_defaults(func=_cmd_grid_eval)

    bench = commands.add_parser("bench", help="benchmarks (ratios against in-run references)")
    bench.add_argument("--json", action="store_true")
    bench.add_argument("--quick", action="store_true", help="fewer repeats")
    bench.add_argument("--only", nargs="*", default=[], help="row-name prefixes to run")
    bench.set_defaults(func=_cmd_bench)

    demo = commands.add_parser("demo", help="the main job: baselines on the gridworld")
    demo.add_argument("--instances", type=_positive_int, default=2)
    demo.add_argument("--steps", type=_positive_int, default=20_000)
    demo.add_argument("--warmup", type=_non_negative_int, default=2_000)
    demo.set_defaults(func=_cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``csweep``."""
    args = build_parser().parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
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
