"""The rooms stand in one-way layers: checked on the source's import graph, not by convention.

Every import statement counts, wherever it is (module level, inside a function, lazy or not); only
imports under `if TYPE_CHECKING:` are left out (annotations: they never run). The source is parsed
in memory: nothing is written into the tree.
"""
from __future__ import annotations

import ast
import re
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

from tests.conftest import ROOT

PACKAGES = ("gtl_pipeline", "orchestrator", "storage", "workers")

# The floors, bottom (0) to top: a module may import its own floor and those below, never above.
# A new room of the science package gets a floor here (the test names it when it is missing).
FLOORS = {
    "storage": 0, "gtl_pipeline": 0, "gtl_pipeline.checks": 0,
    "gtl_pipeline.registry": 1, "gtl_pipeline.validation": 1, "gtl_pipeline.plotting": 1,
    "gtl_pipeline.robots": 1, "gtl_pipeline.metrics": 1,
    "gtl_pipeline.problems": 2, "gtl_pipeline.baselines": 2,
    "gtl_pipeline.config": 3,
    "gtl_pipeline.network": 4,
    "gtl_pipeline.training": 5,
    "gtl_pipeline.planner": 6,
    "gtl_pipeline.export": 7, "gtl_pipeline.export_c": 7, "gtl_pipeline.simulation": 7,
    "workers": 8,
    "orchestrator": 9,  # the top floor: the `gtl` command (orchestrator/cli.py) imports everything
}


@lru_cache(maxsize=1)
def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _import_nodes(tree: ast.AST):
    """Every Import / ImportFrom of the tree, function bodies included, but for TYPE_CHECKING blocks."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node):
            stack.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def _imports(mod: str, path: Path, known: set[str]) -> dict[str, int]:
    """Project modules `mod` imports -> the line of the first such import."""
    out: dict[str, int] = {}
    is_pkg = path.name == "__init__.py"
    for node in _import_nodes(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            base = node.module or ""
            if node.level:
                anchor = mod.split(".") if is_pkg else mod.split(".")[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        for n in names:
            while n and n not in known:
                n = n.rpartition(".")[0]
            if n and n != mod:
                out.setdefault(n, node.lineno)
    return out


@lru_cache(maxsize=1)
def _graph() -> dict[str, dict[str, int]]:
    mods = _modules()
    return {m: _imports(m, p, set(mods)) for m, p in mods.items()}


def _room(mod: str) -> str:
    parts = mod.split(".")
    return ".".join(parts[:2]) if parts[0] == "gtl_pipeline" and len(parts) > 1 else parts[0]


def _cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan). A package importing its own
    submodules is not an edge here: that is how a package exports its names, not a circle of rooms."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []
    counter = [0]

    def edges(m):
        return [n for n in graph.get(m, ()) if not n.startswith(m + ".")]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges(v):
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
                found.append(sorted(comp))

    for m in sorted(graph):
        if m not in index:
            visit(m)
    return found


def test_no_import_cycle_anywhere():
    """No circle, lazy or not: every import inside functions counts."""
    assert _cycles(_graph()) == []


def test_the_cycle_finder_finds_a_lazy_cycle():
    """The check above could fail: a lazy import back is a cycle to it."""
    g = {"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 7}, "pkg": {"pkg.sub": 1}, "pkg.sub": {}}
    assert _cycles(g) == [["a", "b", "c"]]
    src = "def f():\n    from gtl_pipeline import config\nif TYPE_CHECKING:\n    from storage import RunDir\n"
    tmp_mods = {"gtl_pipeline.config", "storage"}
    nodes = list(_import_nodes(ast.parse(src)))
    assert [n.lineno for n in nodes] == [2]  # the function-level one; not the TYPE_CHECKING one
    assert set(_imports_src("x", src, tmp_mods)) == {"gtl_pipeline.config"}


def _imports_src(mod: str, src: str, known: set[str]) -> dict[str, int]:
    out = {}
    for node in _import_nodes(ast.parse(src)):
        for n in ([a.name for a in node.names] if isinstance(node, ast.Import)
                  else [node.module] + [f"{node.module}.{a.name}" for a in node.names]):
            while n and n not in known:
                n = n.rpartition(".")[0]
            if n:
                out.setdefault(n, node.lineno)
    return out


def test_every_room_has_a_floor():
    missing = sorted({_room(m) for m in _modules()} - set(FLOORS))
    assert not missing, f"add these rooms to FLOORS in tests/test_layers.py: {missing}"


def test_no_arrow_runs_back_up():
    """Every import goes to the importer's floor or below (module or function level alike)."""
    up = []
    for m, deps in _graph().items():
        for n, line in deps.items():
            a, b = _room(m), _room(n)
            if a in FLOORS and b in FLOORS and FLOORS[b] > FLOORS[a]:
                up.append(f"{_modules()[m].relative_to(ROOT)}:{line} imports {n} ({b} is above {a})")
    assert not up, up


def _imports_of(prefix: str) -> set[str]:
    return {n for m, deps in _graph().items() if m == prefix or m.startswith(prefix + ".") for n in deps}


def test_rooms_import_what_their_contract_says():
    # storage is the bottom room: it imports no other package of the project
    assert not {n for n in _imports_of("storage") if not n.startswith("storage")}
    # the science never reaches up into the orchestrator or the workers
    assert not {n for n in _imports_of("gtl_pipeline") if n.split(".")[0] in ("orchestrator", "workers")}
    # plotting and validation take arrays: no storage, no problems
    for room in ("gtl_pipeline.plotting", "gtl_pipeline.validation"):
        bad = {n for n in _imports_of(room) if n.split(".")[0] == "storage" or n.startswith("gtl_pipeline.problems")}
        assert not bad, f"{room} imports {bad}"
    # the command line is on the top floor
    assert "orchestrator.cli" in _modules() and "gtl_pipeline.cli" not in _modules()
    # robot models are used by their public names only
    for m, path in _modules().items():
        assert not re.search(r"from gtl_pipeline\.robots[\w.]* import [^\n]*\b_\w", path.read_text()), m


# What builds a run-directory path: a layout name joined to a path, or an iteration folder's name.
_LAYOUT = re.compile(r"""/\s*["'](config\.yaml|manifest\.json|tasks|trajectories|targets|evaluation|report|slurm_logs)["']"""
                     r"""|["']iter_\d*["']|f["']iter_\{|glob\(\s*f?["'](iter_|shard_)""")


def test_only_storage_builds_run_directory_paths():
    hits = [f"{p.relative_to(ROOT)}:{i}: {line.strip()}" for m, p in _modules().items() if not m.startswith("storage")
            for i, line in enumerate(p.read_text().splitlines(), 1) if _LAYOUT.search(line)]
    assert not hits, hits
    assert _LAYOUT.search('out = rd.root / "trajectories" / name') and _LAYOUT.search("f'iter_{k:03d}'")
    assert not _LAYOUT.search('stats.get("iter_count", -1)')


def test_parsing_a_config_loads_neither_torch_nor_casadi():
    code = ("import sys, gtl_pipeline.config as c; "
            "[c.load_config(p).make_problem() for p in ('configs/swingup.yaml', 'configs/talos_walk.yaml')]; "
            "print(sorted(m for m in ('torch', 'casadi', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_no_problem_is_named_outside_problems():
    """Stages ask the bundle; only problems/ (and configs, tests, docs) name a problem."""
    from gtl_pipeline.problems.registry import BUILTIN

    pattern = re.compile("|".join(map(re.escape, BUILTIN)))
    hits = [f"{p.relative_to(ROOT)}:{i}" for m, p in _modules().items() if not m.startswith("gtl_pipeline.problems")
            for i, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert not hits, hits
