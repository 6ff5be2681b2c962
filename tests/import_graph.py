"""Print the import graph between joint-calib's stage packages and check it flows one way.

    python tests/import_graph.py            # the graph, one edge per line, with where it comes from
    python tests/import_graph.py --check    # exit 1 if an edge goes backwards

Data flows collect → calibrate → train; viz reads all of them; ``joint_calib`` itself (the rig,
rotations, errors, files, sensors, field) is the floor every stage stands on, and its CLI modules
(``joint_calib.cli`` and the top-floor commands that wire stages together) may import any stage.
Every ``import`` statement counts, at module level or inside a function (a lazy import is still a
dependency); the edge list says which.
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STAGES = ("collect", "calibrate", "train", "viz")
# what each may import (besides itself and the shared floor)
ALLOWED = {
    "collect": set(),
    "calibrate": {"collect"},
    "train": {"calibrate"},  # and not collect: a model never reads a log itself
    "viz": {"collect", "calibrate", "train"},
    "floor": set(),
}
# modules of the joint_calib folder that sit on the top floor (wire stages together)
TOP_FLOOR = {"joint_calib.cli", "joint_calib.__main__", "joint_calib.live"}


def module_name(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    if parts[0] in STAGES:
        parts = ["joint_calib", *parts]
    return ".".join(parts)


def layer(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "joint_calib":
        return None
    if len(parts) > 1 and parts[1] in STAGES:
        return parts[1]
    if any(module == t or module.startswith(t + ".") for t in TOP_FLOOR):
        return "top"
    return "floor"


def imports_of(path: Path, module: str) -> list[tuple[str, int, bool]]:
    """(imported module, line, at module level) for every import statement in the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    top_level = {id(n) for n in tree.body}
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno, id(node) in top_level) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            found.append((target, node.lineno, id(node) in top_level))
    return found


def edges() -> list[tuple[str, str, str, int, bool]]:
    """(from layer, to layer, file, line, module level) for every import between layers."""
    out = []
    folders = [REPO / "joint_calib", *(REPO / s for s in STAGES)]
    for folder in folders:
        for path in sorted(folder.rglob("*.py")):
            module = module_name(path)
            src = layer(module)
            for target, line, top in imports_of(path, module):
                dst = layer(target)
                if dst is None or dst == src:
                    continue
                out.append((src, dst, str(path.relative_to(REPO)), line, top))
    return out


def violations(all_edges: list[tuple[str, str, str, int, bool]]) -> list[str]:
    bad = []
    for src, dst, file, line, _ in all_edges:
        if src == "top" or dst == "floor":
            continue
        if dst == "top" or dst not in ALLOWED[src]:
            bad.append(f"{file}:{line}: {src} imports {dst}")
    return bad


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 on a backward edge")
    args = parser.parse_args(argv)
    all_edges = edges()
    counts: dict[tuple[str, str], list[int]] = defaultdict(lambda: [0, 0])
    for src, dst, _, _, top in all_edges:
        counts[(src, dst)][0 if top else 1] += 1
    print("import graph between layers (module-level + lazy imports):")
    for (src, dst), (top, lazy) in sorted(counts.items()):
        print(f"  {src:>9} -> {dst:<9} {top:3d} module-level, {lazy:3d} inside functions")
    bad = violations(all_edges)
    for line in bad:
        print(f"BACKWARD: {line}")
    if not bad:
        print("every edge goes forward; train imports nothing from collect")
    return 1 if (bad and args.check) else 0


if __name__ == "__main__":
    sys.exit(main())
