"""The import direction of deepmp-edge's packages, read from every module's syntax tree.

Every ``import`` counts, module-level or inside a function (a lazy import is still a dependency).
Modules are found through ``pyproject.toml``'s package-dir mapping (``safety/`` is
``deepmp_edge.safety``, ``export/`` is ``deepmp_edge.export``, ``zoo/`` is ``deepmp_edge.zoo``).

The rule (each layer may import only itself and the layers listed for it)::

    core                      pure maths, no I/O                    -> (nothing of ours)
    io                        files, zoo sessions                   -> core
    safety                    the motion-safety stage               -> core, io
    sim                       the dataset simulator (an extra)      -> core, io
    export                    torch training, ONNX export (extra)   -> core, io
    zoo                       package data only                     -> (nothing)
    planning                  perception, planner, exam, plan files -> core, io, safety
    deepmp_edge (the facade)  the public names, lazily              -> core, io, safety, planning
    demo, bench, rehearsal    applications of the public API        -> all of the above (+ sim, export)
    cli                       the command line                      -> everything

``sim`` and ``export`` sit beside ``safety`` (they never import it nor each other): the
training code receives datasets from its caller (``cli``), so neither extra is needed to plan,
and nothing below ``cli`` imports ``cli``. Inside a layer, modules may import each other but form
no cycle (a package's ``__init__`` re-exporting its submodules counts like any other module).
Imports are absolute (``from deepmp_edge.core.robot import HOME``): no relative imports, and never
the old top-level names ``safety``, ``export`` or ``zoo`` (a user may have PyPI's ``safety``).

Two more rules of the layout: our own modules are imported at the top of a module, not inside a
function (a cycle is fixed, not hidden; the exceptions are :data:`LAZY_STACKS`, each with its
reason), and no module is over :data:`MAX_LINES` lines. Modules still breaking a rule are listed
with their owner (:data:`PENDING_LAZY`, :data:`PENDING_SPLIT`), and each entry must still be needed.
"""

from __future__ import annotations

import ast
import tomllib
from functools import lru_cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOP = "deepmp_edge"
OLD_TOP_LEVEL = {"safety", "export", "zoo"}

_BASE = {"core", "io", "safety", "planning", ""}
ALLOWED: dict[str, set[str]] = {
    "core": {"core"},
    "io": {"core", "io"},
    "safety": {"core", "io", "safety"},
    "sim": {"core", "io", "sim"},
    "export": {"core", "io", "export"},
    "zoo": set(),
    "planning": {"core", "io", "safety", "planning"},
    "": {"core", "io", "safety", "planning", ""},
    "demo": _BASE | {"sim", "demo"},
    "bench": _BASE | {"sim", "export", "bench"},
    "rehearsal": _BASE | {"sim", "rehearsal"},
    "cli": _BASE | {"sim", "export", "bench", "demo", "rehearsal", "cli"},
}

#: Known violations waiting on their owner's rewrite: {(importer, imported): why}. Each entry must
#: still be violated (a fixed one fails the test until it is removed here), and nothing else may be.
PENDING: dict[tuple[str, str], str] = {}

#: Known import cycles waiting on their owner: edges left out of the cycle check (remove when fixed).
PENDING_CYCLE_EDGES: dict[tuple[str, str], str] = {}


@lru_cache(maxsize=None)
def modules() -> dict[str, Path]:
    """Every module of the installed namespace: {dotted name: source file}."""
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    package_dir = conf.get("package-dir", {})
    found: dict[str, Path] = {}
    for package in conf["packages"]:
        folder = ROOT / package_dir.get(package, package.replace(".", "/"))
        for f in sorted(folder.glob("*.py")):
            name = package if f.stem == "__init__" else f"{package}.{f.stem}"
            found[name] = f
    return found


def layer(module: str) -> str:
    """``deepmp_edge.safety.scene`` -> ``safety``; the facade ``deepmp_edge`` -> ``""``."""
    parts = module.split(".")
    assert parts[0] == TOP, module
    return parts[1] if len(parts) > 1 else ""


def targets(tree: ast.AST, mods) -> list[tuple[str, int]]:
    """The project modules a syntax tree imports anywhere: [(target, line), ...].

    ``from deepmp_edge.core import promp`` targets the submodule ``deepmp_edge.core.promp``;
    ``from deepmp_edge.core.robot import HOME`` targets ``deepmp_edge.core.robot``.
    """
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names if a.name.split(".")[0] == TOP]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] != TOP:
                continue
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                out.append((sub if sub in mods else node.module, node.lineno))
    return out


@lru_cache(maxsize=None)
def imports(module: str) -> tuple[tuple[str, int], ...]:
    """:func:`targets` of one module's file; every target must be a module of the project."""
    mods = modules()
    out = targets(ast.parse(mods[module].read_text(), filename=str(mods[module])), mods)
    for target, line in out:
        assert target in mods, f"{mods[module]}:{line}: imports {target}, which is not a module of {TOP}"
    return tuple(out)


def graph() -> dict[str, set[str]]:
    return {m: {t for t, _ in imports(m) if t != m} for m in modules()}


def test_every_package_has_a_layer_and_modules_are_found():
    mods = modules()
    assert {"deepmp_edge.core.promp", "deepmp_edge.safety.pipeline", "deepmp_edge.export.train",
            "deepmp_edge.planning.planner", "deepmp_edge.cli", "deepmp_edge"} <= set(mods)
    unknown = sorted({layer(m) for m in mods} - set(ALLOWED))
    assert not unknown, f"new top-level packages need a layer in tests/test_layers.py: {unknown}"


def test_imports_are_absolute_and_never_use_the_old_top_level_names():
    bad = []
    for name, path in modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level:
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: relative import")
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else [])
            bad += [f"{path.relative_to(ROOT)}:{node.lineno}: imports top-level {n!r}"
                    for n in names if n.split(".")[0] in OLD_TOP_LEVEL]
    assert not bad, "\n".join(bad)


def test_layers_point_down_only():
    violations = {}
    for name in modules():
        for target, line in imports(name):
            if layer(target) not in ALLOWED[layer(name)]:
                violations.setdefault((name, target), f"{modules()[name].relative_to(ROOT)}:{line}")
    new = {k: v for k, v in violations.items() if k not in PENDING}
    assert not new, "imports against the layer rule (see this file's docstring):\n" + "\n".join(
        f"{where}: {a} -> {b}" for (a, b), where in sorted(new.items(), key=lambda kv: kv[1]))
    stale = sorted(set(PENDING) - set(violations))
    assert not stale, f"fixed, remove from PENDING in tests/test_layers.py: {stale}"


def _cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    comps: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(g.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return comps


def test_cycle_finder_finds_a_cycle():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(g) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles():
    g = graph()
    for a, b in PENDING_CYCLE_EDGES:  # may already be gone while their owner works on them
        g.get(a, set()).discard(b)
    assert not _cycles(g), f"import cycles: {_cycles(g)}"


def test_the_checker_sees_imports_inside_functions_and_resolves_submodules():
    """Guards against a silent pass: lazy, aliased and package-relative forms are all found."""
    src = (
        "import numpy\n"
        "from deepmp_edge.core import promp\n"
        "def f():\n"
        "    from deepmp_edge.planning.planner import Planner\n"
        "    import deepmp_edge.safety.scene as sc\n"
    )
    found = targets(ast.parse(src), modules())
    assert found == [("deepmp_edge.core.promp", 2), ("deepmp_edge.planning.planner", 4),
                     ("deepmp_edge.safety.scene", 5)]
    assert [layer(t) in ALLOWED["safety"] for t, _ in found] == [True, False, True]


#: Modules whose import means touching the file system or a runtime session.
IO_MODULES = {"os", "io", "pathlib", "shutil", "tempfile", "glob", "pickle", "onnxruntime", "importlib.metadata",
              "importlib.resources"}
#: core modules allowed some I/O, and why.
CORE_IO = {"deepmp_edge.core.robot": "load_panda reads the Panda URDF shipped by example-robot-data"}


def test_core_does_no_io():
    found = {}
    for name, path in modules().items():
        if layer(name) != "core":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module] if isinstance(node, ast.ImportFrom) and node.module else [])
            hits = [n for n in names if n in IO_MODULES or n.split(".")[0] in IO_MODULES - {"importlib"}]
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "open":
                hits.append("open()")
            for h in hits:
                found.setdefault(name, []).append(f"{path.relative_to(ROOT)}:{node.lineno}: {h}")
    bad = [w for m, where in found.items() if m not in CORE_IO for w in where]
    assert not bad, "core does no I/O (files belong in deepmp_edge.io):\n" + "\n".join(bad)
    assert set(CORE_IO) <= set(found), f"no longer doing I/O, remove from CORE_IO: {set(CORE_IO) - set(found)}"


# -- imports inside functions ----------------------------------------------------------------------
#: Where a function may import our own modules, by (importer layer): {target layers: why}. A lazy
#: import of a heavy *optional* third-party dependency (torch, onnx, mujoco, matplotlib, cv2,
#: pinocchio) is not listed: this rule is about imports of deepmp_edge's own modules.
LAZY_STACKS: dict[str, tuple[set[str], str]] = {
    "cli": ({"sim", "bench", "export", "rehearsal", "demo"},
            "a command imports its own stack: torch/onnx (export), and the simulator (~80 ms), benchmarks "
            "(~150 ms), rehearsal (~40 ms, -X importtime) stay off the cold start of `plan` and the rest"),
    "bench": ({"export"}, "bench latency's torch side (export/bench_torch.py), only when torch is asked for"),
}

#: Modules whose in-function imports of our modules wait on their owner (issue 15): {module: owner}.
#: Each must still have one (a cleaned-up module fails the test until it is removed here).
PENDING_LAZY: dict[str, str] = {}


def imports_in_functions(tree: ast.AST, mods) -> list[tuple[str, int]]:
    """:func:`targets` of the import statements inside a function (or lambda) body, nested or not."""
    out: list[tuple[str, int]] = []

    def visit(node: ast.AST, inside: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if inside and isinstance(child, (ast.Import, ast.ImportFrom)):
                out.extend(targets(ast.Module(body=[child], type_ignores=[]), mods))
            visit(child, inside or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    visit(tree, False)
    return out


def test_the_in_function_finder_sees_nested_imports_and_not_module_level_guards():
    src = (
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n"
        "    from deepmp_edge.core.promp import ProMPConfig\n"
        "try:\n"
        "    from deepmp_edge.core import robot\n"
        "except ImportError:\n"
        "    robot = None\n"
        "class A:\n"
        "    def m(self):\n"
        "        def inner():\n"
        "            import deepmp_edge.safety.scene as sc\n"
        "        import torch\n"
        "def f():\n"
        "    from deepmp_edge.core.camera import D435I\n"
    )
    assert imports_in_functions(ast.parse(src), modules()) == [("deepmp_edge.safety.scene", 11),
                                                               ("deepmp_edge.core.camera", 14)]


def test_our_modules_are_imported_at_module_top():
    """In-function imports of deepmp_edge modules only where :data:`LAZY_STACKS` says why, or pending."""
    mods = modules()
    found: dict[str, list[str]] = {}
    for name, path in mods.items():
        allowed, _ = LAZY_STACKS.get(layer(name), (set(), ""))
        for target, line in imports_in_functions(ast.parse(path.read_text()), mods):
            if layer(target) not in allowed:
                found.setdefault(name, []).append(f"{path.relative_to(ROOT)}:{line}: imports {target} in a function")
    bad = [w for m, where in sorted(found.items()) if m not in PENDING_LAZY for w in where]
    assert not bad, ("import our modules at the top (a cycle is fixed, not hidden; a heavy stack goes in "
                     "LAZY_STACKS with its reason):\n" + "\n".join(bad))
    stale = sorted(set(PENDING_LAZY) - set(found))
    assert not stale, f"no in-function imports left, remove from PENDING_LAZY in tests/test_layers.py: {stale}"


# -- module size -------------------------------------------------------------------------------------
MAX_LINES = 450
#: Modules over MAX_LINES waiting on their owner's split: {module: owner}. Each must still be over
#: (a split module fails the test until it is removed here).
PENDING_SPLIT: dict[str, str] = {
}


def test_no_module_is_over_the_size_limit():
    sizes = {name: len(path.read_text().splitlines()) for name, path in modules().items()}
    over = {name: n for name, n in sizes.items() if n > MAX_LINES}
    bad = [f"{modules()[m].relative_to(ROOT)}: {n} lines" for m, n in sorted(over.items()) if m not in PENDING_SPLIT]
    assert not bad, f"modules over {MAX_LINES} lines (split them by concept):\n" + "\n".join(bad)
    stale = sorted(set(PENDING_SPLIT) - set(over))
    assert not stale, f"split below {MAX_LINES} lines, remove from PENDING_SPLIT in tests/test_layers.py: {stale}"
