"""The wheel installs one top-level package, ``cbfrrt``: the repository's folders are its
subpackages, and a user's ``import control`` keeps meaning python-control."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("sim", "planning", "control", "experiments")
SOURCES = (*FOLDERS, "assets", "pyproject.toml", "README.md")


def _config() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["tool"]["setuptools"]


def test_every_package_folder_is_listed_under_cbfrrt():
    cfg = _config()
    found = {"cbfrrt." + ".".join(p.parent.relative_to(ROOT).parts)
             for top in FOLDERS for p in (ROOT / top).rglob("__init__.py")}
    assert found | {"cbfrrt.assets"} == set(cfg["packages"])
    assert cfg["package-dir"] == {f"cbfrrt.{t}": t for t in (*FOLDERS, "assets")}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """A wheel built from a copy of the sources (no build folder left in the checkout)."""
    src = tmp_path_factory.mktemp("src")
    for name in SOURCES:
        s = ROOT / name
        if s.is_dir():
            shutil.copytree(s, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(s, src / name)
    dist = tmp_path_factory.mktemp("dist")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                        "-q", "-w", str(dist), str(src)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    (whl,) = dist.glob("cbfrrt-*.whl")
    return whl


def test_the_wheel_installs_only_cbfrrt(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
    tops = {n.split("/", 1)[0] for n in names if ".dist-info/" not in n}
    assert tops == {"cbfrrt"}
    assert "cbfrrt/experiments/scenarios/single-robot.toml" in names
    assert "cbfrrt/assets/diffdrive/diffdrive.xml" in names
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    with zipfile.ZipFile(wheel) as z:
        assert "cbfrrt = cbfrrt.experiments.cli:main" in z.read(entry).decode()


def test_the_installed_wheel_imports_cbfrrt_planning_but_not_control(wheel, tmp_path):
    """With the repository off ``sys.path`` (``-P``, another working folder) the wheel's
    ``cbfrrt`` is importable with its data, and ``control`` is not ours."""
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as z:
        z.extractall(site)
    code = (
        "import importlib.util, sys\n"
        "import cbfrrt.planning, cbfrrt.sim.mobile.scene as sc\n"
        "from cbfrrt.experiments import scenario\n"
        "print(cbfrrt.planning.__file__)\n"
        "print(sc.ASSETS_DIR.is_dir() and 'single-robot' in scenario.available())\n"
        "spec = importlib.util.find_spec('control')\n"
        "print(spec.origin if spec else None)\n")
    env = {**os.environ, "PYTHONPATH": str(site)}
    r = subprocess.run([sys.executable, "-P", "-c", code], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    planning_file, data_ok, control_origin = r.stdout.split("\n")[:3]
    assert Path(planning_file).is_relative_to(site)
    assert data_ok == "True"
    assert control_origin == "None" or not Path(control_origin).is_relative_to(ROOT)
