"""Can the house's Q-network place the cubicle's desk, and from which supervision?

A diagnosis for `policies/house/house_dependent.md` (why the house policy does not follow the
cubicle). It fits the paper's network (`qnet` preset `paper`, 120 x 120 cells) by supervised
regression, not Deep R-learning, to one fixed target: 1 at the cells within `--radius-m` of the
desk's event source, 0 elsewhere. The states are those of the route data (`house collect`),
one cubicle pose held out. Three kinds of supervision:

* `dense`: every free cell of each drawn state gets its target (what no TD target gives);
* `actions`: only the cell the data chose in each drawn transition, as line 10's loss sees it;
* `balanced`: the same, half of each batch drawn from the transitions whose cell is near the
  desk (about 4% of the data).

After training it prints, for every pose, how far from the desk's source the argmax of the
network's map lies: over all free cells, and over the cells the data ever chose. A network that
places the desk puts both within about `--radius-m` at every pose, the held-out one included.

Usage (from the project root; about 4 minutes a mode on one core):

    .venv/bin/python eval/house_supervision_probe.py --mode dense
    .venv/bin/python eval/house_supervision_probe.py --mode actions
    .venv/bin/python eval/house_supervision_probe.py --mode balanced

`--relabel-horizon-s H` draws the transitions of `house train --relabel-horizon-s H` (more
cells supervised per state) for the `actions` and `balanced` modes.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np
import torch

from csweep_mj.agents.qnet import QNet
from csweep_mj.sim.house_data import HouseDataError, load_transitions, read_data
from csweep_mj.sim.scene import event_sources, load_scene


def desk_xy_m(scene_path: str, pose: np.ndarray) -> tuple[float, float]:
    """World x, y of the cubicle's event source with the cubicle at ``pose`` (x_m, y_m, yaw_rad)."""
    scene = load_scene(scene_path, cubicle_pose=tuple(float(v) for v in pose[:3]))
    (source,) = (s for s in event_sources(scene) if s.on_cubicle)
    return source.position_m[0], source.position_m[1]


def main(argv: list[str] | None = None) -> int:
    """Runs the probe; returns the exit status."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default="policies/house/data/house_dependent.npz")
    p.add_argument("--mode", choices=("dense", "actions", "balanced"), required=True)
    p.add_argument("--steps", type=int, default=1000, help="Adam steps at batch 32")
    p.add_argument("--holdout", type=int, default=3, help="index of the pose left out")
    p.add_argument("--radius-m", type=float, default=2.0, help="target radius around the desk")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--relabel-horizon-s",
        type=float,
        default=0.0,
        help="the transitions of house train --relabel-horizon-s (0: off)",
    )
    args = p.parse_args(argv)
    if args.steps < 1 or not args.radius_m > 0:
        print("house_supervision_probe: --steps must be >= 1 and --radius-m > 0", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    try:
        data = read_data(args.data)
        t = load_transitions(data, 2.0, np.float32, args.relabel_horizon_s)
    except (OSError, HouseDataError) as err:
        print(f"house_supervision_probe: {err}", file=sys.stderr)
        return 2
    height, width = data.grid_shape
    res = data.meta["resolution_m"]
    ox, oy = data.meta["origin_xy_m"]
    xs = np.tile(ox + (np.arange(width) + 0.5) * res, height)
    ys = np.repeat(oy + (np.arange(height) + 0.5) * res, width)
    a = data.arrays
    grids = [int(g) for g in np.unique(t.state_obstacles)]
    if not 0 <= args.holdout < len(grids):
        print(f"house_supervision_probe: --holdout must be below {len(grids)}", file=sys.stderr)
        return 2
    pose = {g: a["segment_cubicle"][np.flatnonzero(a["segment_obstacles"] == g)[0]] for g in grids}
    desk = {g: desk_xy_m(data.meta["scene"], pose[g]) for g in grids}
    target = {
        g: ((xs - desk[g][0]) ** 2 + (ys - desk[g][1]) ** 2 < args.radius_m**2).astype(np.float32)
        for g in grids
    }
    held_out = grids[args.holdout]
    chosen = np.bincount(t.action, minlength=height * width) > 0
    train_states = np.flatnonzero(t.state_obstacles != held_out)
    train_edges = np.flatnonzero(t.state_obstacles[t.obs_id] != held_out)
    edge_target = np.array(
        [target[int(t.state_obstacles[s])][c] for s, c in zip(t.obs_id, t.action, strict=True)]
    )
    near_edges = train_edges[edge_target[train_edges] > 0]
    print(
        f"{args.mode}: {len(grids)} poses ({len(train_states)} states, {len(train_edges)} "
        f"transitions, {len(near_edges)} near the desk), pose {args.holdout} held out"
    )

    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    net = QNet((height, width), 3, "paper", seeds=(args.seed,), backend="conv")
    optimizer = torch.optim.Adam([net.params], lr=5e-4)

    def observations(states: np.ndarray) -> torch.Tensor:
        obs = np.stack([t.observation(int(s)) for s in states])  # (B, C, H*W)
        return torch.from_numpy(obs).reshape(1, len(states), t.channels, height, width)

    for _ in range(args.steps):
        if args.mode == "dense":
            states = rng.choice(train_states, 32)
            goal = torch.from_numpy(np.stack([target[int(t.state_obstacles[s])] for s in states]))
            free = torch.from_numpy(np.stack([t.masks[t.state_mask[s]] for s in states])).float()
            q = net(observations(states))[0]
            loss = ((q - goal) ** 2 * free).sum() / free.sum()
        else:
            edges = rng.choice(train_edges, 32)
            if args.mode == "balanced":
                edges[:16] = rng.choice(near_edges, 16)
            q = net(observations(t.obs_id[edges]))[0]
            taken = q.gather(1, torch.from_numpy(t.action[edges])[:, None])[:, 0]
            loss = ((taken - torch.from_numpy(edge_target[edges])) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    print("| pose | held out | argmax over free cells: m from the desk | over the data's cells |")
    print("|---|---|---|---|")
    for g in grids:
        states = np.flatnonzero(t.state_obstacles == g)
        states = states[np.linspace(0, len(states) - 1, 8).astype(int)]
        with torch.no_grad():
            q = net(observations(states))[0].numpy()
        free_d, chosen_d = [], []
        for s, row in zip(states, q, strict=True):
            free = t.masks[t.state_mask[s]]
            for cells, out in ((free, free_d), (free & chosen, chosen_d)):
                best = int(np.argmax(np.where(cells, row, -np.inf)))
                out.append(math.dist((xs[best], ys[best]), desk[g]))
        print(
            f"| ({pose[g][0]:g}, {pose[g][1]:g}, {math.degrees(pose[g][2]):.0f} deg) | "
            f"{'yes' if g == held_out else 'no'} | {np.median(free_d):.1f} | "
            f"{np.median(chosen_d):.1f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
