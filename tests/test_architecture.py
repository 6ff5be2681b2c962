"""The import graph: one way (collect → calibrate → train; viz reads all; live and the CLI on top),
no circle between modules, no private name taken from another module, no library module on a CLI.

The first tests check the product; the rest check the checker on small trees written to a tmp dir,
so each rule is shown to fail when broken.
"""

from __future__ import annotations

import pkgutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import joint_calib.train
from tests.import_graph import REPO, build, main, problems

# --- the product ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def product() -> dict[str, list[str]]:
    return problems(REPO)


def test_no_module_imports_a_later_layer(product: dict[str, list[str]]) -> None:
    # every import statement, lazy ones inside functions included; joint_calib.live included
    assert product["backward"] == []


def test_no_import_circle_between_modules(product: dict[str, list[str]]) -> None:
    assert product["circle"] == []


def test_no_module_takes_a_private_name_of_another(product: dict[str, list[str]]) -> None:
    assert product["private"] == []


def test_no_library_module_imports_a_cli_module(product: dict[str, list[str]]) -> None:
    assert product["cli"] == []


def test_the_graph_covers_every_product_module() -> None:
    graph = build(REPO)
    assert "joint_calib.live.session" in graph.modules
    assert "joint_calib.viz.cli" in graph.modules
    assert any(e.src.startswith("joint_calib.live.") for e in graph.edges)
    files = {p for p in graph.modules.values()}
    on_disk = {
        p
        for d in ("joint_calib", "collect", "calibrate", "train", "viz")
        for p in (REPO / d).rglob("*.py")
    }
    assert files == on_disk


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


# --- the checker on synthetic trees --------------------------------------------------------------

# a clean tree: a package __init__ re-exporting its submodules while one imports a sibling (not a
# circle), a private module used inside its package, lazy imports going forward, CLI on CLI
CLEAN = {
    "joint_calib/__init__.py": "",
    "joint_calib/rig.py": "import numpy\n\ndef load():\n    return 1\n",
    "joint_calib/cli.py": (
        "from joint_calib.train.cli import train\nimport joint_calib.live.session\n"
    ),
    "joint_calib/__main__.py": "from .cli import main\n",
    "joint_calib/live/__init__.py": "",
    "joint_calib/live/session.py": (
        "from joint_calib.train import fit\n\ndef run():\n    from joint_calib.viz import view\n"
    ),
    "collect/__init__.py": "from .log import read\nfrom .sim import simulate\n",
    "collect/log.py": "from joint_calib.rig import load\n\ndef read():\n    return load()\n",
    "collect/sim.py": "from .log import read\nfrom ._noise import noise\n\ndef simulate(): ...\n",
    "collect/_noise.py": "def noise():\n    pass\n",
    "calibrate/__init__.py": "",
    "calibrate/align.py": "from joint_calib.collect import read\n\ndef align():\n    pass\n",
    "train/__init__.py": "from .fit import fit\n",
    "train/fit.py": "from joint_calib.calibrate.align import align\n\ndef fit():\n    pass\n",
    "train/cli.py": "from .fit import fit\n\ndef train():\n    from . import fit\n",
    "viz/__init__.py": "",
    "viz/view.py": "from joint_calib.train.fit import fit\nfrom joint_calib.collect import log\n",
}


def _tree(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text), encoding="utf-8")
    return root


def test_a_clean_tree_passes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = _tree(tmp_path, CLEAN)
    assert problems(root) == {"backward": [], "circle": [], "private": [], "cli": []}
    assert main(["--check", "--root", str(root)]) == 0
    out = capsys.readouterr().out
    assert "no circle" in out and "no private import across modules" in out
    assert "every edge forward" in out and "live -> viz" in out


def test_a_submodule_importing_its_own_package_init_is_a_circle(tmp_path: Path) -> None:
    root = _tree(tmp_path, {**CLEAN, "collect/sim.py": "from joint_calib.collect import read\n"})
    assert problems(root)["circle"] == ["joint_calib.collect <-> joint_calib.collect.sim"]
    assert main(["--check", "--root", str(root)]) == 1


def test_a_circle_through_lazy_and_type_only_imports_is_found(tmp_path: Path) -> None:
    files = {
        **CLEAN,
        "calibrate/clean.py": "from .health import score\n",
        "calibrate/health.py": "def score():\n    from . import report\n",
        "calibrate/report.py": (
            "from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n"
            "    from joint_calib.calibrate.clean import x\n"
        ),
    }
    found = problems(_tree(tmp_path, files))["circle"]
    assert found == [
        "joint_calib.calibrate.clean <-> joint_calib.calibrate.health"
        " <-> joint_calib.calibrate.report"
    ]


def test_private_names_taken_from_another_module_are_found(tmp_path: Path) -> None:
    files = {
        **CLEAN,
        "calibrate/align.py": "def _euler():\n    pass\n",
        "calibrate/cli.py": "from .align import _euler\n",
        "train/fit.py": (
            "import joint_calib.calibrate.align as align\nimport joint_calib.collect.log\n"
            "def fit():\n    align._euler()\n    joint_calib.collect.log._cache\n"
        ),
        # a private module is its package's own: from another stage it is a private import
        "viz/view.py": "from joint_calib.collect import _noise\n",
    }
    found = problems(_tree(tmp_path, files))["private"]
    assert sorted(found) == [
        "calibrate/cli.py:1: joint_calib.calibrate.cli uses joint_calib.calibrate.align._euler",
        "train/fit.py:4: joint_calib.train.fit uses joint_calib.calibrate.align._euler",
        "train/fit.py:5: joint_calib.train.fit uses joint_calib.collect.log._cache",
        "viz/view.py:1: joint_calib.viz.view uses joint_calib.collect._noise",
    ]


@pytest.mark.parametrize(
    ("file", "text", "why"),
    [
        ("collect/log.py", "def f():\n    from joint_calib.calibrate import align\n", "collect"),
        ("train/fit.py", "import joint_calib.collect.log\n", "train may not import collect"),
        ("joint_calib/rig.py", "from joint_calib.viz import view\n", "floor may not import viz"),
        ("viz/view.py", "from joint_calib.live import session\n", "only top imports live"),
        ("joint_calib/live/session.py", "from joint_calib import cli\n", "nothing imports top"),
    ],
)
def test_a_backward_edge_is_found(tmp_path: Path, file: str, text: str, why: str) -> None:
    found = problems(_tree(tmp_path, {**CLEAN, file: text}))["backward"]
    assert len(found) == 1 and found[0].startswith(file + ":") and why in found[0], found


def test_a_library_module_importing_a_cli_module_is_found(tmp_path: Path) -> None:
    files = {**CLEAN, "train/references.py": "def fmt():\n    from .cli import train\n"}
    found = problems(_tree(tmp_path, files))["cli"]
    assert found == [
        "train/references.py:2: library module joint_calib.train.references"
        " imports CLI module joint_calib.train.cli"
    ]
