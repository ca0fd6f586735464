"""The rooms stand in one-way layers: checked on the source's import graph, not by convention."""
from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

from tests.conftest import ROOT

PACKAGES = ("gtl_pipeline", "orchestrator", "storage", "workers")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


def _imports(mod: str, path: Path, known: set[str]) -> set[str]:
    """Project modules `mod` imports (anywhere in the file, lazy imports included)."""
    out = set()
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = mod.split(".") if is_pkg else mod.split(".")[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for n in names:
            while n and n not in known:
                n = n.rpartition(".")[0]
            if n and n != mod:
                out.add(n)
    return out


def _graph():
    mods = _modules()
    return {m: _imports(m, p, set(mods)) for m, p in mods.items()}


def _top_level_graph():
    """Only module-level imports (what loading a module costs and where cycles bite)."""
    mods = _modules()
    graph = {}
    for m, p in mods.items():
        tree = ast.parse(p.read_text())
        body = ast.Module(body=[n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))], type_ignores=[])
        tmp = p.with_name(f".layers_{p.name}")
        try:
            tmp.write_text(ast.unparse(body))
            graph[m] = _imports(m, tmp, set(mods))
        finally:
            tmp.unlink()
    return graph


def test_no_import_cycle_at_module_level():
    graph = _top_level_graph()
    state: dict[str, int] = {}

    def visit(m, stack):
        state[m] = 1
        for n in graph.get(m, ()):
            # a package importing its own submodules is not a cycle of rooms
            if n.startswith(m + "."):
                continue
            if state.get(n) == 1:
                raise AssertionError(" -> ".join(stack + [m, n]))
            if state.get(n) is None:
                visit(n, stack + [m])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [])


def _imports_of(prefix: str, graph) -> set[str]:
    return {n for m, deps in graph.items() if m == prefix or m.startswith(prefix + ".") for n in deps}


def test_layers_import_one_way():
    g = _graph()
    # storage is the bottom room: it imports no other package of the project
    assert not {n for n in _imports_of("storage", g) if not n.startswith("storage")}
    # the science never reaches up into the orchestrator, workers or the CLI ...
    for low in ("gtl_pipeline.problems", "gtl_pipeline.robots", "gtl_pipeline.validation", "gtl_pipeline.plotting",
                "gtl_pipeline.network", "gtl_pipeline.training", "gtl_pipeline.metrics", "gtl_pipeline.config",
                "gtl_pipeline.checks"):
        bad = {n for n in _imports_of(low, g) if n.split(".")[0] in ("orchestrator", "workers") or n == "gtl_pipeline.cli"}
        assert not bad, f"{low} imports {bad}"
    # ... plotting and validation take arrays: no storage, no problems, no orchestrator
    for room in ("gtl_pipeline.plotting", "gtl_pipeline.validation"):
        bad = {n for n in _imports_of(room, g) if n.split(".")[0] in ("storage", "orchestrator", "workers")
               or n.startswith("gtl_pipeline.problems")}
        assert not bad, f"{room} imports {bad}"
    # workers sit below the orchestrator
    assert not {n for n in _imports_of("workers", g) if n.startswith("orchestrator")}
    # robot models are used by their public names only
    for m, deps in g.items():
        src = _modules()[m].read_text()
        assert not re.search(r"from gtl_pipeline\.robots[\w.]* import [^\n]*\b_\w", src), m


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
