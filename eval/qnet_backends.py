"""Off-policy update rates of the Q-network's two CPU backends on route data (speed only).

Usage::

    .venv/bin/python eval/qnet_backends.py DATA.npz [DATA.npz ...]

For each data file (from ``csweep house collect``): the median updates per second of
``OfflineTrainer.update`` (batch 32, the target network's pass included) with the compiled
im2col backend and with torch's convolutions (conv), each at 1 and 2 threads, in one process,
and the best im2col rate against the best conv rate. ``qnet.IM2COL_MAX_CELLS``, the largest grid
a CPU gives the im2col backend, quotes these figures; run the script on an idle machine.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from tempfile import TemporaryDirectory

from csweep_mj.benchmarks.house_training import updates_per_s
from csweep_mj.sim.house_data import HouseDataError, read_data

BACKENDS = ("im2col", "conv")
THREADS = (1, 2)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", type=Path, nargs="+", help="route data files (.npz)")
    parser.add_argument("--updates", type=int, default=20, help="updates per timed repeat")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats (median)")
    args = parser.parse_args()
    for name in ("updates", "repeats"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be at least 1")
    for path in args.data:
        try:
            resolution_m = read_data(path).house_config.costmap.resolution_m
        except (OSError, HouseDataError) as exc:
            print(f"{path}: {exc}", file=sys.stderr)
            return 2
        with TemporaryDirectory() as tmp:
            rates = {
                (backend, threads): updates_per_s(
                    Path(tmp), path, threads, args.updates, args.repeats, backend
                )
                for backend in BACKENDS
                for threads in THREADS
            }
        cells = ", ".join(f"{b} {t} thr {rates[b, t]:.2f}/s" for b, t in rates)
        best = {b: max(rates[b, t] for t in THREADS) for b in BACKENDS}
        ratio = best["im2col"] / best["conv"]
        print(f"{path} ({resolution_m} m cells): {cells}; best im2col x{ratio:.2f} best conv")
    return 0


if __name__ == "__main__":
    sys.exit(main())
