"""The package's import direction: every module imports alone, none imports a higher layer, and no
modules import each other in a circle. data <- models <- uncertainty (baselines beside it) <-
runs <- planning <- methods (the registry: each method's stages and policy loader) <-
evaluation <- pipeline <- cli, on a ground floor (version, files, config, the policy protocols
and the one rollout loop) and the engine, which imports no stage; the envs stand apart, and
nothing imports the package root.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import unrest

SRC = Path(unrest.__file__).resolve().parents[1]

# Module prefix -> layer: a module may import a lower layer, or its own group (the longest
# prefix that names it), and nothing else; two groups of one layer do not import each other.
LAYERS: dict[str, int] = {
    "unrest._version": 0,
    "unrest.files": 0,
    "unrest.config": 0,
    "unrest.rollout": 0,  # the Policy / BatchPolicy protocols and the one rollout loop
    "unrest.threads": 0,  # the thread policy: the standard library and torch only
    "unrest.engine": 1,  # training loop, checkpoints, inference guard: no stage
    "unrest.provenance": 1,  # what made a file: the commit, the lock, the versions
    "unrest.data": 2,
    "unrest.models": 3,
    "unrest.uncertainty": 4,
    "unrest.baselines": 4,  # beside uncertainty: neither imports the other
    "unrest.runs": 5,
    "unrest.planning": 6,
    "unrest.methods": 7,  # the registry: every method's stages, policy loader, config section
    "unrest.evaluation": 8,
    "unrest.pipeline": 9,
    "unrest.cli": 10,
}
ROOT_LAYER = 11  # the package root (``unrest.load_planner``): nothing imports it

# The envs stand apart: they import the ground floor only, and only the evaluation and the
# layers above it (which roll policies out in them) import the envs.
APART = "unrest.envs"
APART_IMPORTED_FROM = LAYERS["unrest.evaluation"]

# Optional extras: a module that needs one at import time is skipped where it is not
# installed; only the town (the ``town`` extra, SUMO) does (Ray, hnswlib and faiss load lazily).
OPTIONAL = {"libsumo", "sumo", "sumolib", "ray", "hnswlib", "faiss"}
OPTIONAL_ONLY_IN = "unrest.envs.town"

# (importer, imported) pairs allowed against the table, each with its reason. Keep it empty.
EXCEPTIONS: dict[tuple[str, str], str] = {}


def modules() -> dict[str, Path]:
    """Every module under src/unrest by dotted name (a package by its ``__init__``)."""
    out = {}
    for path in sorted((SRC / "unrest").rglob("*.py")):
        parts = path.relative_to(SRC).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def group(name: str) -> str:
    """The longest prefix of the table (or the envs, or the root) that names ``name``."""
    if name == APART or name.startswith(APART + "."):
        return APART
    best = max(
        (p for p in LAYERS if name == p or name.startswith(p + ".")), key=len, default="unrest"
    )
    return best


def layer(name: str) -> int:
    g = group(name)
    return ROOT_LAYER if g == "unrest" else -1 if g == APART else LAYERS[g]


def imported(name: str, path: Path, known: set[str]) -> set[str]:
    """The unrest modules ``path`` imports anywhere: at the top, in functions (lazy imports) and
    under ``if TYPE_CHECKING:``; for ``from a import b`` the module ``a.b`` when it is one,
    else ``a``."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{anchor}.{base}" if base else anchor
            for alias in node.names:
                full = f"{base}.{alias.name}"
                found.add(full if full in known else base)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text()))
    return {m for m in found if m == "unrest" or m.startswith("unrest.")}


def test_no_module_imports_a_higher_layer() -> None:
    mods = modules()
    known = set(mods)
    problems = []
    for name, path in mods.items():
        mine = group(name)
        for target in sorted(imported(name, path, known)):
            theirs = group(target)
            if theirs == mine or (name, target) in EXCEPTIONS:
                continue
            if mine == APART:
                ok = layer(target) == 0
            elif theirs == APART:
                ok = layer(name) >= APART_IMPORTED_FROM
            else:
                ok = layer(target) < layer(name)
            if not ok:
                problems.append(f"{name} ({mine}) imports {target} ({theirs})")
    assert not problems, "imports against the layer table:\n" + "\n".join(problems)


def test_every_module_is_in_the_table() -> None:
    unknown = [n for n in modules() if n != "unrest" and group(n) == "unrest"]
    assert not unknown, f"modules with no layer (add them to LAYERS): {unknown}"


def test_exceptions_are_still_needed() -> None:
    mods = modules()
    used = {(n, t) for n, p in mods.items() for t in imported(n, p, set(mods))}
    assert not set(EXCEPTIONS) - used, "an exception no module needs any more: remove it"


def test_imports_are_found_at_the_top_in_functions_and_for_type_checking(tmp_path: Path) -> None:
    (tmp_path / "m.py").write_text(
        "from typing import TYPE_CHECKING\n"
        "import unrest.files\n"
        "from unrest.data import episode\n"
        "from .windows import pack\n"
        "if TYPE_CHECKING:\n"
        "    from unrest.runs import RunDirError\n"
        "def f():\n"
        "    from unrest.config import ConfigError\n"
    )
    known = {"unrest.files", "unrest.data", "unrest.data.episode", "unrest.data.windows",
             "unrest.runs", "unrest.config"}  # fmt: skip
    assert imported("unrest.data.m", tmp_path / "m.py", known) == {
        "unrest.files",
        "unrest.data.episode",
        "unrest.data.windows",
        "unrest.runs",
        "unrest.config",
    }


def test_no_circle_of_imports() -> None:
    """No module reaches itself through the imports of others. Lazy imports count (a function
    that imports its caller's module is a circle in the design), and so do type-only ones (two
    modules that need each other's names belong together, or their shared names apart)."""
    mods = modules()
    known = set(mods)
    graph = {n: imported(n, p, known) & known for n, p in mods.items()}
    circles = []
    # Tarjan's strongly connected components; a component of two or more modules is a circle.
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    assert not circles, f"import circles: {circles}"


_IMPORT_EACH = r"""
import importlib, json, sys, traceback
optional = set(json.loads(sys.argv[2]))
result = {}
for name in json.loads(sys.argv[1]):
    for key in [k for k in sys.modules if k == "unrest" or k.startswith("unrest.")]:
        del sys.modules[key]
    try:
        importlib.import_module(name)
        result[name] = "ok"
    except ModuleNotFoundError as e:
        result[name] = "optional" if (e.name or "").split(".")[0] in optional else (
            traceback.format_exc(limit=-3))
    except Exception:
        result[name] = traceback.format_exc(limit=-3)
print(json.dumps(result))
"""


def test_every_module_imports_alone() -> None:
    """Each module imported first, with no unrest module loaded before it (one fresh
    interpreter; the third-party packages stay loaded between modules, unrest's do not)."""
    names = sorted(modules())
    done = subprocess.run(
        [sys.executable, "-c", _IMPORT_EACH, json.dumps(names), json.dumps(sorted(OPTIONAL))],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "PYTHONPATH": str(SRC), "MPLBACKEND": "Agg"},
        timeout=300,
    )
    result = json.loads(done.stdout.splitlines()[-1])
    failed = {n: r for n, r in result.items() if r not in ("ok", "optional")}
    assert not failed, "\n\n".join(f"{n}:\n{r}" for n, r in failed.items())
    skipped = [n for n, r in result.items() if r == "optional"]
    assert all(n.startswith(OPTIONAL_ONLY_IN) for n in skipped), skipped
