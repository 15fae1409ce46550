"""A wheel install (``pip install .``, not editable) runs from any folder with its shipped files."""

import json
import site
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A fresh virtual environment with the project's wheel; the dependencies are this
    environment's (a path file), so nothing is downloaded and only the wheel is new."""
    tmp = tmp_path_factory.mktemp("wheel")
    built = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(tmp / "dist"), str(ROOT)], capture_output=True, text=True, check=False)
    assert built.returncode == 0, built.stderr[-2000:]
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    purelib = subprocess.run([str(python), "-c", "import sysconfig; "
                              "print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    deps = site.getsitepackages()[0] if site.getsitepackages() else sysconfig.get_paths()["purelib"]
    Path(purelib, "deps.pth").write_text(deps + "\n")
    (wheel,) = (tmp / "dist").glob("*.whl")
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
