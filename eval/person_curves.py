"""The evaluation curves of the person policies, which were trained before policies kept one.

The eight ``policies/grid/person_*.pt`` were trained at commits whose trainer kept only the best
evaluation in the policy file. Training is deterministic on one machine, so each training is run
again at the commit that trained it, keeping every evaluation (step, greedy DPS, rho), and the
curve is shipped only when the rerun's weights are the shipped weights, bit for bit, and its kept
evaluation is the shipped one: then the curve is the shipped policy's own. It goes beside the
policy as ``<name>.csv`` (what every training writes today; ``csweep curve`` reads it) and
``<name>_curve.png``. The commits are in ``COMMITS``.

Two steps per policy, from the repository root::

    git worktree add ../old COMMIT   # then a virtual environment for it, e.g.
    python -m venv ../old/.venv && ../old/.venv/bin/pip install -e ../old
    ../old/.venv/bin/python eval/person_curves.py train MODULE -- <the card's command, with
        --out OUT.pt>                  # writes OUT.pt and OUT.pt.evaluations.json
    .venv/bin/python eval/person_curves.py ship policies/grid/NAME.pt OUT.pt

``MODULE`` is the old checkout's module that defines ``train_many`` (``COMMITS``). ``train``
runs with the old checkout's package (it imports nothing of this one); ``ship`` with this one.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

COMMITS = {
    "person_b1_i0": ("4ac1cd1", "csweep_mj.agents.r_learning"),
    "person_b1_i0_with_person": ("4ac1cd1", "csweep_mj.agents.r_learning"),
    "person_life10_b1_i0": ("26dbd02", "csweep_mj.agents.trainer"),
    "person_life10_b1_i0_smdp": ("26dbd02", "csweep_mj.agents.trainer"),
    "person_life10_b1_i0_with_person": ("26dbd02", "csweep_mj.agents.trainer"),
    "person_life10_b1_i0_with_person_smdp": ("26dbd02", "csweep_mj.agents.trainer"),
    "person_decision_life10_b1_i0": ("f1ddd26", "csweep_mj.agents.trainer"),
    "person_decision_life10_b1_i0_with_person": ("f1ddd26", "csweep_mj.agents.trainer"),
}
"""Each person policy: the commit whose code trained it, and that code's ``train_many`` module."""


def evaluations_path(policy: Path) -> Path:
    return policy.with_name(policy.name + ".evaluations.json")


def train(module_name: str, cli_args: list[str]) -> int:
    """Runs the old checkout's ``csweep`` with ``cli_args``, keeping every evaluation."""
    module = importlib.import_module(module_name)
    train_many = module.train_many

    def keeping(configs, policy_paths, **kwargs):
        results = train_many(configs, policy_paths, **kwargs)
        for result in results:
            points = [[e.step, e.dps, e.rho] for e in result.evaluations]
            evaluations_path(Path(result.policy_path)).write_text(json.dumps(points))
        return results

    module.train_many = keeping
    from csweep_mj.cli import main

    return int(main(cli_args))


def ship(shipped: Path, retrained: Path) -> int:
    """Writes ``shipped``'s curve from ``retrained``'s evaluations, if the weights are the same."""
    import torch

    from csweep_mj.agents.checkpoint import load_policy
    from csweep_mj.agents.curves import curve_csv_path, plot_curve, write_curve_csv

    ours, theirs = load_policy(shipped), load_policy(retrained)
    points = [(int(s), float(d), float(r)) for s, d, r in
              json.loads(evaluations_path(retrained).read_text())]
    meta = ours.metadata
    kept = [p for p in points if p[0] == meta.training_steps]
    if not torch.equal(ours.params, theirs.params):
        print(f"error: {retrained} has other weights than {shipped}", file=sys.stderr)
        return 1
    if kept != [(meta.training_steps, meta.eval_dps, meta.rho)]:
        print(f"error: {retrained}'s kept evaluation is not {shipped}'s", file=sys.stderr)
        return 1
    write_curve_csv(curve_csv_path(shipped), points)
    png = shipped.with_name(shipped.stem + "_curve.png")
    plot_curve(points, png, f"{shipped.name}: greedy evaluations", meta.training_steps)
    add_curve_section(shipped.with_suffix(".md"), shipped.stem)
    print(f"{shipped}: the same weights; {len(points)} evaluations to "
          f"{curve_csv_path(shipped)} and {png}")
    return 0


CARD_ANCHOR = "\n## Evaluation against"
"""The card's section the curve section goes before."""


def add_curve_section(card: Path, name: str) -> None:
    """Puts the curve section in the card of policy ``name``, before its evaluation (once)."""
    text = card.read_text()
    if f"]({name}_curve.png)" in text:
        return
    commit = COMMITS[name][0]
    section = "\n".join([
        "",
        "## Evaluation curve",
        "",
        f"![Greedy evaluation DPS and rho against training steps]({name}_curve.png)",
        "",
        f"(`csweep curve grid/{name} --out policies/grid/{name}_curve.png`; the points are "
        f"`{name}.csv` beside the policy.) The policy was trained before policies kept their "
        f"history. Its training was run again at commit `{commit}`, whose code trained it, "
        "keeping every evaluation: the rerun's weights are the shipped weights, bit for bit, "
        "and its kept evaluation is the shipped one, so this is the shipped policy's own curve "
        "(`eval/person_curves.py`).",
        "",
    ])
    from csweep_mj.core.files import atomic_write

    at = text.index(CARD_ANCHOR)
    data = (text[:at] + section + text[at:]).encode()
    atomic_write(card, lambda handle: handle.write(data))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("train", help="rerun a training at its commit (old checkout)")
    run.add_argument("module", help="the old checkout's module defining train_many")
    run.add_argument("cli_args", nargs=argparse.REMAINDER, help="-- then the card's arguments")
    keep = commands.add_parser("ship", help="write a shipped policy's curve from its rerun")
    keep.add_argument("shipped", type=Path, help="policies/grid/NAME.pt")
    keep.add_argument("retrained", type=Path, help="the rerun's policy (its evaluations beside)")
    args = parser.parse_args()
    if args.command == "train":
        return train(args.module, args.cli_args[1:] if args.cli_args[:1] == ["--"] else
                     args.cli_args)
    return ship(args.shipped, args.retrained)


if __name__ == "__main__":
    sys.exit(main())
