"""The installed distribution: one import name, ``joint_calib``, and every stage mapped under it."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from tests.helpers import REPO
from tests.import_graph import STAGES


def _pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def test_every_package_folder_is_listed_and_mapped_under_joint_calib() -> None:
    tool = _pyproject()["tool"]["setuptools"]
    assert all(tool["package-dir"][f"joint_calib.{s}"] == s for s in STAGES)
    on_disk = set()
    for root in ["joint_calib", *STAGES]:
        for init in (REPO / root).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO).parts
            on_disk.add(".".join(rel if rel[0] == "joint_calib" else ("joint_calib", *rel)))
    # a sub-package missing from the list would be left out of the wheel
    assert set(tool["packages"]) == on_disk


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    # built from a copy, so setuptools' build/ and egg-info never land in the checkout
    src = tmp_path_factory.mktemp("src") / "joint-calib"
    skip = (".git", ".venv", "build", "*.egg-info", "recordings", "demo", ".hypothesis", "*.mcap")
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(*skip, "__pycache__"))
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(out), str(src)],
        check=True, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    (found,) = out.glob("joint_calib-*.whl")
    return found


def test_the_wheel_holds_one_top_level_name(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names}
    assert top == {"joint_calib", wheel.name.split("-py3")[0] + ".dist-info"}
    for stage in STAGES:  # the stage folders arrive under joint_calib
        assert f"joint_calib/{stage}/__init__.py" in names
    assert "joint_calib/rigs/sim-shoulder-left.toml" in names


def test_a_fresh_venv_gets_only_joint_calib_and_no_generic_names(
    wheel: Path, tmp_path: Path
) -> None:
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    site = Path(
        subprocess.check_output(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], text=True
        ).strip()
    )
    before = {p.name for p in site.iterdir()}
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q",
         str(wheel)],
        check=True, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    added = {p.name for p in site.iterdir()} - before
    assert {a for a in added if not a.endswith(".dist-info")} == {"joint_calib"}
    for generic in ("train", "collect", "calibrate", "viz"):
        res = subprocess.run(
            [str(python), "-I", "-c", f"import {generic}"],
            capture_output=True,
            text=True,
            cwd=tmp_path,
        )
        assert res.returncode != 0 and "ModuleNotFoundError" in res.stderr, generic
    where = "import importlib.util as u; print(u.find_spec('joint_calib.train.models').origin)"
    res = subprocess.run(
        [str(python), "-I", "-c", where], capture_output=True, text=True, cwd=tmp_path
    )
    assert res.returncode == 0 and str(site) in res.stdout
