"""A wheel install (``pip install .``, not editable) runs from any folder with its shipped files."""

import json
import site
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def built_wheel(tmp_path_factory) -> Path:
    """The project's wheel, built once for the whole run: the workers of a parallel run
    (pytest-xdist) share the base temporary folder, and building twice at once in one checkout
    collides in its build folder, so the first builds under a lock and the others reuse it."""
    import fcntl
    import os

    base = tmp_path_factory.getbasetemp()  # a worker's is a folder of the run's
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    dist = shared / "csweep_wheel"
    with open(shared / "csweep_wheel.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not list(dist.glob("*.whl")):
            built = subprocess.run(
                [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                 "-w", str(dist), str(ROOT)], capture_output=True, text=True, check=False)
            assert built.returncode == 0, built.stderr[-2000:]
    (wheel,) = dist.glob("*.whl")
    return wheel


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A fresh virtual environment with the project's wheel; the dependencies are this
    environment's (a path file), so nothing is downloaded and only the wheel is new."""
    tmp = tmp_path_factory.mktemp("wheel")
    wheel = built_wheel(tmp_path_factory)
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    purelib = subprocess.run([str(python), "-c", "import sysconfig; "
                              "print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    deps = site.getsitepackages()[0] if site.getsitepackages() else sysconfig.get_paths()["purelib"]
    Path(purelib, "deps.pth").write_text(deps + "\n")
    done = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install",
                           "--no-deps", "-q", str(wheel)], capture_output=True, text=True,
                          check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    elsewhere = tmp / "elsewhere"
    elsewhere.mkdir()
    return venv, elsewhere


def test_the_installed_package_uses_its_own_copy_of_the_assets(installed):
    venv, elsewhere = installed
    done = subprocess.run([str(venv / "bin" / "python"), "-c",
                           "import csweep_mj.paths as p; print(p.ASSETS_DIR, p.IN_CHECKOUT)"],
                          capture_output=True, text=True, check=True, cwd=elsewhere)
    assets, in_checkout = done.stdout.split()
    assert in_checkout == "False" and str(venv) in assets and not assets.startswith(str(ROOT))


def test_grid_eval_house_eval_and_the_demo_run_from_any_folder(installed):
    venv, elsewhere = installed
    csweep = str(venv / "bin" / "csweep")
    grid = subprocess.run([csweep, "grid", "eval", "--agent", "adt-greedy", "--events",
                           "periodic", "--bound", "1", "--instance", "0", "--steps", "200",
                           "--json"], capture_output=True, text=True, check=False, cwd=elsewhere)
    assert grid.returncode == 0, grid.stderr
    assert json.loads(grid.stdout)["map"] == "house20.txt"
    house = subprocess.run([csweep, "house", "eval", "--agent", "coverage", "--duration-s", "30",
                            "--json"], capture_output=True, text=True, check=False, cwd=elsewhere)
    assert house.returncode == 0, house.stderr
    assert json.loads(house.stdout)["scene"] == "house_default.xml"
    demo = subprocess.run([csweep, "demo", "--house-s", "20", "--workers", "1"],
                          capture_output=True, text=True, check=False, cwd=elsewhere)
    assert demo.returncode == 0, demo.stderr
    out = elsewhere / "recordings" / "demo"
    assert (out / "results.md").exists() and (out / "figure4.png").exists()


def test_the_wheel_ships_the_sample_map_and_imports_it_from_any_folder(installed):
    venv, elsewhere = installed
    done = subprocess.run([str(venv / "bin" / "python"), "-c",
                           "import csweep_mj.paths as p; print(p.ASSETS_DIR / 'maps')"],
                          capture_output=True, text=True, check=True, cwd=elsewhere)
    maps = Path(done.stdout.strip())
    assert (maps / "office.yaml").is_file() and (maps / "office.pgm").is_file()
    scene = elsewhere / "office.xml"
    csweep = str(venv / "bin" / "csweep")
    imported = subprocess.run([csweep, "import-map", str(maps / "office.yaml"), "--out",
                               str(scene)], capture_output=True, text=True, check=False,
                              cwd=elsewhere)
    assert imported.returncode == 0, imported.stderr
    assert scene.is_file()


README_SHORTER = (  # (pattern, replacement): only run lengths change; names and flags stay
    (r"--steps 20000\b", "--steps 300"),
    (r"--duration-s (1800|600)\b", "--duration-s 20"),
    (r"--duration-s 7200 --move-every-s 600\b", "--duration-s 240 --move-every-s 80"),
    (r"--max-steps 25000\b", "--max-steps 50 --eval-interval 50 --eval-duration-s 20"),
    (r"--max-steps 2500 --eval-interval 1250\b",
     "--max-steps 50 --eval-interval 50 --eval-duration-s 20"),
    (r"--instances 0-7\b", "--instances 0 --max-steps 50 --eval-interval 50 --eval-duration-s "
                           "100 --steps 100 --workers 1"),
    (r"--bounds 1-6\b", "--bounds 1"),
    (r"--seeds 0,1,2\b", "--seeds 0"),
    (r"(grid train .*--out \S+)", r"\1 --max-steps 50 --eval-interval 50"),
    (r"(house train --data .*)", r"\1 --max-steps 50 --eval-interval 50 --eval-duration-s 20"),
)
README_SKIPPED = ("make ", "csweep bench", "--live")
"""Commands the test does not run: make (the checkout's), the benchmarks (minutes each), a live
run (it waits for a Foxglove client: tests/test_live.py connects one)."""


def readme_blocks():
    """Every ``sh`` block of the README, continuation lines joined, in order."""
    import re

    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"^ *```sh\n(.*?)^ *```", text, flags=re.DOTALL | re.MULTILINE)
    return [[line.strip() for line in block.replace("\\\n", " ").splitlines() if line.strip()]
            for block in blocks]


README_MADE = ("runs/periodic_b1_i0.pt", "runs/periodic_b1_i0.csv", "run.mcap", "run.png",
               "runs/furniture", "runs/empty_room_dependent.pt", "runs/house_model.pt",
               "runs/paper_grid_report/paper_grid.md", "recordings/sample_house.png",
               "team.mcap", "team.png", "runs/house_team.pt")
"""Files the README's commands make, each checked after the block that names it."""


def made_by(block):
    """The files of ``README_MADE`` that ``block`` makes: those whose name (a single file) or
    first two path parts, without a suffix, its commands name (as a whole name:
    ``runs/periodic_b1_i0`` is not named by ``runs/periodic_b1_i0_team2.pt``)."""
    import re

    text = " ".join(block)
    named = []
    for made in README_MADE:
        parts = Path(made).parts
        prefix = made if len(parts) == 1 else Path(*parts[:2]).with_suffix("").as_posix()
        if re.search(re.escape(prefix) + r"(?![\w-])", text):
            named.append(made)
    return named


def test_every_file_the_readme_test_expects_is_named_by_a_block():
    assert {m for block in readme_blocks() for m in made_by(block)} == set(README_MADE)
    assert sum(not any(s in c for s in README_SKIPPED) for b in readme_blocks() for c in b) >= 15
    assert len(runnable_blocks()) >= 10


def runnable_blocks():
    """The README's blocks with a command the test runs, each with its index as its id."""
    blocks = readme_blocks()
    return [pytest.param(b, id=f"block{i}") for i, b in enumerate(blocks)
            if any(not any(s in c for s in README_SKIPPED) for c in b)]


@pytest.mark.parametrize("block", runnable_blocks())
def test_every_readme_command_runs_as_written_from_an_empty_folder(installed, tmp_path, block):
    import re

    venv, _ = installed
    here = tmp_path / "empty"
    here.mkdir()
    for command in block:
        if any(skip in command for skip in README_SKIPPED):
            continue
        for pattern, replacement in README_SHORTER:
            command = re.sub(pattern, replacement, command)
        command = command.replace(".venv/bin/csweep", str(venv / "bin" / "csweep"))
        done = subprocess.run(["bash", "-euo", "pipefail", "-c", command], cwd=here,
                              capture_output=True, text=True, check=False)
        assert done.returncode == 0, f"{command}\n{done.stderr[-3000:]}"
    for made in made_by(block):
        assert (here / made).exists(), made


def test_list_and_gymnasium_ids_work_from_an_empty_folder(installed):
    venv, elsewhere = installed
    listed = subprocess.run([str(venv / "bin" / "csweep"), "list", "policies"], cwd=elsewhere,
                            capture_output=True, text=True, check=False)
    assert listed.returncode == 0 and "house/house_dependent" in listed.stdout, listed.stderr
    code = """
import gymnasium as gym, numpy as np
import csweep_mj
grid = gym.make("csweep/Grid-v0", events="periodic", bound=1, instance=0)
house = gym.make("csweep/House-v0", scene="house_default", time_limit_s=60)
for env in (grid, house):
    obs, info = env.reset(seed=0)
    env.step(env.action_space.sample(mask=info["action_mask"]))
for mode in ("sync", "async"):
    envs = gym.make_vec("csweep/Grid-v0", num_envs=2, vectorization_mode=mode, events="binomial")
    obs, info = envs.reset(seed=0)
    for _ in range(100):
        obs, *_, info = envs.step(np.array([envs.single_action_space.sample(mask=m)
                                            for m in info["action_mask"]]))
    envs.close()
print("ok")
"""
    done = subprocess.run([str(venv / "bin" / "python"), "-c", code], cwd=elsewhere,
                          capture_output=True, text=True, check=False)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-3000:]
