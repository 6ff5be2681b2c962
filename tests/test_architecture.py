"""Data flows one way: collect → calibrate → train; viz reads all; train never touches collect."""

from __future__ import annotations

import pkgutil
import subprocess
import sys

import joint_calib.train
from tests.import_graph import edges, violations


def test_no_stage_imports_a_later_one() -> None:
    # every import statement, lazy ones inside functions included
    assert violations(edges()) == []


def test_importing_every_train_module_loads_nothing_of_collect() -> None:
    # transitively, in a fresh interpreter: a model never reads a log or talks to a device itself
    names = [
        m.name for m in pkgutil.walk_packages(joint_calib.train.__path__, "joint_calib.train.")
    ]
    code = (
        "import importlib, sys\n"
        f"for n in {names!r}: importlib.import_module(n)\n"
        "print(sorted(m for m in sys.modules if m.startswith('joint_calib.collect')))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300
    )
    assert out.stdout.strip() == "[]", out.stdout
