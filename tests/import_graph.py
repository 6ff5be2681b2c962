"""Print joint-calib's module import graph and check it: one way, no circle, no private import.

    python tests/import_graph.py            # the report: edges between layers, then every problem
    python tests/import_graph.py --check    # the same, and exit 1 if there is any problem

The graph has one node per product module (``joint_calib/*`` and the stage folders, which install
as ``joint_calib.<stage>``) and one edge per import statement, at module level or inside a function
or an ``if TYPE_CHECKING:`` block (a lazy or type-only import is still a dependency).
``from pkg import name`` is an edge to ``pkg.name`` when that is a module, else to ``pkg``; an
import of ``a.b.c`` is an edge to ``a.b.c`` only, not to the packages above it: Python runs their
``__init__`` first, but counting that would make every package that re-exports its submodules a
circle with each submodule that imports a sibling. A submodule importing a name from its own
package's ``__init__`` (which imports the submodule) is a circle, the classic one.

Layers, and what each may import besides itself:

    floor      joint_calib's shared modules (rig, errors, files, field, ...): nothing else
    collect    floor
    calibrate  floor, collect
    train      floor, calibrate (not collect: a model never reads a log itself)
    viz        floor, collect, calibrate, train
    live       joint_calib.live.*: floor, collect, calibrate, train, viz (its viewer)
    top        joint_calib.cli, joint_calib.__main__: anything; nothing imports top

Only top imports live. Problems it reports:

- BACKWARD: an edge a layer may not take;
- CIRCLE: each strongly connected component of the module graph, with the edges inside it;
- PRIVATE: ``from x import _y`` or ``x._y`` where ``x`` is another product module (a private
  module, ``pkg._threads``, may be imported from inside ``pkg``);
- CLI: a library module importing a CLI module (named ``cli`` or ``*_cli``, or inside a ``cli``
  package); only CLI modules and top may.

It reads the source with ``ast`` and imports nothing, so it takes well under a second.
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STAGES = ("collect", "calibrate", "train", "viz")
TOP = frozenset({"joint_calib.cli", "joint_calib.__main__"})
LIVE = "joint_calib.live"
# what each layer may import besides itself and the floor
ALLOWED: dict[str, frozenset[str]] = {
    "floor": frozenset(),
    "collect": frozenset(),
    "calibrate": frozenset({"collect"}),
    "train": frozenset({"calibrate"}),
    "viz": frozenset({"collect", "calibrate", "train"}),
    # the live session opens the viz stage's viewer (joint_calib/live/session.py)
    "live": frozenset({"collect", "calibrate", "train", "viz"}),
}


@dataclass(frozen=True)
class Edge:
    """One import statement's dependency of module ``src`` on module ``dst``."""

    src: str
    dst: str
    file: str  # relative to the repository root
    line: int
    module_level: bool

    @property
    def where(self) -> str:
        return f"{self.file}:{self.line}"


@dataclass(frozen=True)
class PrivateUse:
    """Module ``src`` reaching for ``module._name`` (``from module import _name`` or attribute)."""

    src: str
    module: str
    name: str
    file: str
    line: int


@dataclass
class Graph:
    modules: dict[str, Path]  # name -> file
    edges: list[Edge] = field(default_factory=list)
    private: list[PrivateUse] = field(default_factory=list)


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    if parts[0] in STAGES:
        parts = ["joint_calib", *parts]
    return ".".join(parts)


def product_files(root: Path) -> dict[str, Path]:
    """Every product module's name and file under ``root``."""
    out: dict[str, Path] = {}
    for folder in (root / "joint_calib", *(root / s for s in STAGES)):
        for path in sorted(folder.rglob("*.py")):
            out[module_name(root, path)] = path
    return out


def layer(module: str) -> str | None:
    """The layer of a product module, None outside the product (stdlib, numpy, ...)."""
    parts = module.split(".")
    if parts[0] != "joint_calib":
        return None
    if module in TOP:
        return "top"
    if module == LIVE or module.startswith(LIVE + "."):
        return "live"
    if len(parts) > 1 and parts[1] in STAGES:
        return parts[1]
    return "floor"


def is_cli(module: str) -> bool:
    parts = module.split(".")
    return parts[-1] == "cli" or parts[-1].endswith("_cli") or "cli" in parts[:-1]


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The deepest product module that ``name`` (a dotted module path) names or lies in."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in modules:
            return candidate
    return None


def _dotted(node: ast.expr) -> list[str] | None:
    """``a.b.c`` as ["a", "b", "c"]; None for anything that is not a chain of names."""
    out: list[str] = []
    while isinstance(node, ast.Attribute):
        out.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    return [node.id, *reversed(out)]


def _may_use_private_module(src: str, module: str) -> bool:
    # a private module (pkg._threads) is its package's own: modules inside pkg may import it
    package = module.rsplit(".", 1)[0]
    return src == package or src.startswith(package + ".")


def scan(root: Path, path: Path, src: str, modules: dict[str, Path]) -> Graph:
    """The edges and private uses of one file (``src`` is its module name)."""
    rel = str(path.relative_to(root))
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=rel)
    top_level = {id(n) for n in tree.body}
    package = src if path.name == "__init__.py" else src.rsplit(".", 1)[0]
    out = Graph(modules={})
    bound: dict[str, str] = {}  # local name -> the product module it is bound to
    # names bound per module at the top of the chain (``import a.b`` binds ``a``)
    dotted_roots: set[str] = set()

    seen: set[tuple[str, int]] = set()

    def add(dst: str, node: ast.stmt) -> None:
        # one edge per statement and module: ``from .x import a, b`` is one dependency on x
        if dst != src and (dst, node.lineno) not in seen:
            seen.add((dst, node.lineno))
            out.edges.append(Edge(src, dst, rel, node.lineno, id(node) in top_level))

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                dst = _resolve(alias.name, modules)
                if dst is None:
                    continue
                add(dst, node)
                if alias.asname:
                    bound[alias.asname] = dst
                else:
                    dotted_roots.add(alias.name.split(".")[0])
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            if _resolve(target, modules) is None:
                continue
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                if sub in modules:
                    add(sub, node)
                    bound[alias.asname or alias.name] = sub
                    if _private(alias.name) and not _may_use_private_module(src, sub):
                        out.private.append(PrivateUse(src, target, alias.name, rel, node.lineno))
                    continue
                dst = _resolve(target, modules)
                assert dst is not None
                add(dst, node)
                if _private(alias.name) and dst != src:
                    out.private.append(PrivateUse(src, dst, alias.name, rel, node.lineno))
    # attribute use on an imported module: ``align._euler_and_joint``, ``joint_calib.x._y``
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute) or not _private(node.attr):
            continue
        chain = _dotted(node.value)
        if chain is None:
            continue
        if chain[0] in bound:
            owner = ".".join([bound[chain[0]], *chain[1:]])
        elif chain[0] in dotted_roots:
            owner = ".".join(chain)
        else:
            continue
        if owner in modules and owner != src:
            out.private.append(PrivateUse(src, owner, node.attr, rel, node.lineno))
    return out


def build(root: Path) -> Graph:
    """The import graph of every product module under ``root``."""
    modules = product_files(root)
    graph = Graph(modules=modules)
    for name, path in modules.items():
        part = scan(root, path, name, modules)
        graph.edges += part.edges
        graph.private += part.private
    return graph


def backward(graph: Graph) -> list[str]:
    """Every edge a layer may not take, as "file:line: src (layer) imports dst (layer)"."""
    bad = []
    for e in graph.edges:
        src, dst = layer(e.src), layer(e.dst)
        assert src is not None and dst is not None
        if src == "top" or src == dst:
            continue
        if dst == "floor" and src != "floor":
            continue
        if dst == "top":
            why = "nothing imports top"
        elif dst == "live":
            why = "only top imports live"
        elif dst not in ALLOWED[src]:
            why = f"{src} may not import {dst}"
        else:
            continue
        bad.append(f"{e.where}: {e.src} imports {e.dst} ({why})")
    return bad


def circles(graph: Graph) -> list[list[str]]:
    """The strongly connected components of more than one module, each sorted, largest first."""
    succ: dict[str, set[str]] = defaultdict(set)
    for e in graph.edges:
        succ[e.src].add(e.dst)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    # Tarjan's algorithm, iterative (a deep package would overflow Python's recursion limit)
    for start in sorted(graph.modules):
        if start in index:
            continue
        work = [(start, iter(sorted(succ[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(succ[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return sorted(found, key=lambda c: (-len(c), c))


def cli_imports(graph: Graph) -> list[str]:
    """Every edge from a library module into a CLI module."""
    return [
        f"{e.where}: library module {e.src} imports CLI module {e.dst}"
        for e in graph.edges
        if is_cli(e.dst) and not is_cli(e.src) and layer(e.src) != "top"
    ]


def private_imports(graph: Graph) -> list[str]:
    return [f"{p.file}:{p.line}: {p.src} uses {p.module}.{p.name}" for p in graph.private]


def problems(root: Path) -> dict[str, list[str]]:
    """Every problem under ``root`` by kind (empty lists when the graph is clean)."""
    graph = build(root)
    return {
        "backward": backward(graph),
        "circle": [" <-> ".join(c) for c in circles(graph)],
        "private": private_imports(graph),
        "cli": cli_imports(graph),
    }


def report(root: Path) -> tuple[str, bool]:
    """The printed report and whether the graph is clean."""
    graph = build(root)
    lines = [f"{len(graph.modules)} modules, {len(graph.edges)} import edges"]
    counts: dict[tuple[str, str], list[int]] = defaultdict(lambda: [0, 0])
    for e in graph.edges:
        src, dst = layer(e.src), layer(e.dst)
        if src != dst:
            counts[(str(src), str(dst))][0 if e.module_level else 1] += 1
    lines.append("import graph between layers (module-level + lazy imports):")
    for (src, dst), (top, lazy) in sorted(counts.items()):
        lines.append(f"  {src:>9} -> {dst:<9} {top:3d} module-level, {lazy:3d} inside functions")
    comps = circles(graph)
    for comp in comps:
        members = set(comp)
        inside = [e for e in graph.edges if e.src in members and e.dst in members]
        lines.append(f"CIRCLE: {', '.join(comp)}")
        lines += [f"    {e.where}: {e.src} -> {e.dst}" for e in inside]
    if not comps:
        lines.append("no circle")
    private = private_imports(graph)
    lines += [f"PRIVATE: {p}" for p in private]
    if not private:
        lines.append("no private import across modules")
    bad = backward(graph)
    lines += [f"BACKWARD: {b}" for b in bad]
    if not bad:
        lines.append(
            "every edge forward (joint_calib.live included); train imports nothing from collect"
        )
    cli = cli_imports(graph)
    lines += [f"CLI: {c}" for c in cli]
    if not cli:
        lines.append("no library module imports a CLI module")
    return "\n".join(lines), not (comps or private or bad or cli)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 on any problem")
    parser.add_argument("--root", type=Path, default=REPO, help="repository root (default: this)")
    args = parser.parse_args(argv)
    text, clean = report(args.root)
    print(text)
    return 1 if (args.check and not clean) else 0


if __name__ == "__main__":
    sys.exit(main())
