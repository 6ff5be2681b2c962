"""Type-check the product code as it installs: one package, ``joint_calib``, stages under it.

    python tests/typecheck.py           # mypy over every product module; exit 1 on any error

The stage folders (``collect/``, ``calibrate/``, ``train/``, ``viz/``) install as
``joint_calib.<stage>`` through setuptools' ``package-dir`` mapping, which mypy cannot follow from
the repository's own tree. So this builds the installed layout as a tree of symbolic links under
``build/typecheck/`` (the mapping read from ``pyproject.toml``, so the two cannot drift) and runs
mypy on ``-p joint_calib`` there, with the configuration in ``pyproject.toml``. Errors are printed
with the repository's paths (``collect/recorder.py``, not ``joint_calib/collect/recorder.py``).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TREE = REPO / "build" / "typecheck"


def package_dirs() -> dict[str, str]:
    config = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    return config["tool"]["setuptools"]["package-dir"]


def build_tree() -> dict[str, str]:
    """Link the installed layout; return {installed path prefix: repository path prefix}."""
    if TREE.exists():
        shutil.rmtree(TREE)
    mapping = package_dirs()
    top = TREE / "joint_calib"
    top.mkdir(parents=True)
    for entry in sorted((REPO / mapping["joint_calib"]).iterdir()):
        if entry.name != "__pycache__":
            (top / entry.name).symlink_to(entry)
    prefixes = {}
    for package, folder in mapping.items():
        if package == "joint_calib":
            continue
        link = TREE / Path(*package.split("."))
        link.symlink_to(REPO / folder, target_is_directory=True)
        prefixes[package.replace(".", "/") + "/"] = folder + "/"
    prefixes["joint_calib/"] = mapping["joint_calib"] + "/"
    return prefixes


def main() -> int:
    prefixes = build_tree()
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "mypy",
            "--config-file",
            str(REPO / "pyproject.toml"),
            "-p",
            "joint_calib",
        ],
        cwd=TREE,
        capture_output=True,
        text=True,
    )
    for line in (run.stdout + run.stderr).splitlines():
        for installed, repo in prefixes.items():  # longest (stage) prefixes first
            if line.startswith(installed):
                line = repo + line[len(installed) :]
                break
        print(line)
    return run.returncode


if __name__ == "__main__":
    sys.exit(main())
