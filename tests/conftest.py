"""Test-session set-up: headless rendering must be chosen before anything imports mujoco."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "kernels: tests of the compiled Q-network kernels themselves (im2col)"
    )


def pytest_collection_modifyitems(config, items):
    """Without the compiled kernels (not built, or CSWEEP_NO_EXT=1), the tests of the kernels
    themselves (marked ``kernels``, or run on the ``im2col`` backend) are skipped, saying why;
    every other test runs on the pure paths."""
    import pytest

    from csweep_mj.agents import qnet

    if qnet._qnet_kernels is not None:
        return
    skip = pytest.mark.skip(reason="the compiled Q-network kernels are off (CSWEEP_NO_EXT=1) "
                                   "or not built: their own tests cannot run")
    for item in items:
        if "kernels" in item.keywords or "im2col" in item.name:
            item.add_marker(skip)
