"""The layers point one way: core <- agents <- sim <- record <- experiments <- cli."""

import subprocess
import sys

import pytest

# What each layer's modules may not import, even indirectly.
FORBIDDEN = {
    "core": (
        "csweep_mj.agents",
        "csweep_mj.sim",
        "csweep_mj.record",
        "csweep_mj.experiments",
        "csweep_mj.cli",
        "torch",
        "mujoco",
    ),
    "agents": (
        "csweep_mj.sim", "csweep_mj.record", "csweep_mj.experiments", "csweep_mj.cli", "mujoco"
    ),
    "sim": ("csweep_mj.record", "csweep_mj.experiments", "csweep_mj.cli"),
    "record": ("csweep_mj.experiments", "csweep_mj.cli"),
    "experiments": ("csweep_mj.cli",),
}

PROBE = """
import importlib, pkgutil, sys
package = importlib.import_module("csweep_mj." + sys.argv[1])
for module in pkgutil.iter_modules(package.__path__, package.__name__ + "."):
    importlib.import_module(module.name)
print("\\n".join(sorted(sys.modules)))
"""


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_a_layer_imports_nothing_above_it(layer):
    loaded = subprocess.run(
        [sys.executable, "-c", PROBE, layer], capture_output=True, text=True, check=True
    ).stdout.split()
    above = [
        name
        for name in loaded
        if any(name == f or name.startswith(f + ".") for f in FORBIDDEN[layer])
    ]
    assert above == []
