"""The docs against the code: a module, command or field the docs name must exist, and every
command and every shard / solve / bundle / run field must be documented (README.md and
docs/architecture.md). Fails when either side moves without the other."""
from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import re

import pytest

from tests.conftest import ROOT

README = (ROOT / "README.md").read_text()
ARCH = (ROOT / "docs" / "architecture.md").read_text()
PACKAGES = ("gtl_pipeline", "orchestrator", "storage", "workers")
FOLDERS = (*PACKAGES, "tests", "benchmarks", "configs", "docs", "tools", ".ci")


def _resolves(dotted: str) -> bool:
    """`pkg.module[.attr...]`: the longest importable module prefix, then attributes."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        name = ".".join(parts[:i])
        try:
            if importlib.util.find_spec(name) is None:
                continue
        except ModuleNotFoundError:
            continue
        obj = importlib.import_module(name)
        for attr in parts[i:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


def _backticked(text: str) -> list[str]:
    return re.findall(r"`([^`\n]+)`", text)


def _entry_point_groups() -> set[str]:
    from gtl_pipeline.problems.registry import PROBLEMS
    from orchestrator.executors.base import BACKENDS
    from orchestrator.methods import METHODS

    return {r.group for r in (PROBLEMS, METHODS, BACKENDS)}


@pytest.mark.parametrize("doc", ["README.md", "docs/architecture.md"])
def test_every_module_and_file_the_docs_name_exists(doc):
    text = (ROOT / doc).read_text()
    groups = _entry_point_groups()  # "gtl_pipeline.methods" is an entry-point group, not a module
    missing = []
    for token in _backticked(text):
        for word in re.findall(r"[\w./-]+", token):
            word = word.rstrip(".,:;")
            if word.split(".")[0] in PACKAGES and "/" not in word and "." in word and not word.endswith(".py"):
                if word not in groups and not _resolves(word):
                    missing.append(word)
            elif word.split("/")[0] in FOLDERS and "/" in word and "*" not in word and "<" not in word:
                if not (ROOT / word).exists():
                    missing.append(word)
    assert not missing, f"{doc} names what does not exist: {sorted(set(missing))}"


def _what_is_where() -> list[str]:
    """The README's "What is where" block: the files of its first column, as paths."""
    block = README.split("## What is where", 1)[1].split("```", 2)[1]
    paths, base = [], {}
    for line in block.splitlines()[1:]:
        indent = len(line) - len(line.lstrip(" "))
        first = re.split(r"\s{2,}", line.strip(), maxsplit=1)[0] if line.strip() else ""
        if not first or indent > 4:
            continue
        parent = "" if indent == 0 else base.get(indent - 2, "")
        for name in (n.strip() for n in first.split(",")):
            path = f"{parent}{name}"
            paths.append(path)
            if name.endswith("/"):
                base[indent] = path
    return paths


def test_the_readme_layout_block_matches_the_tree():
    paths = _what_is_where()
    assert any(p.startswith("orchestrator/") for p in paths) and len(paths) > 10
    missing = [p for p in paths if not (ROOT / p).exists()]
    assert not missing, f"README 'What is where' names files that are not there: {missing}"


def _commands() -> set[str]:
    from orchestrator.cli import main

    out = set()
    for name, cmd in main.commands.items():
        subs = getattr(cmd, "commands", None)
        out |= {f"{name} {s}" for s in subs} if subs else {name}
    return out


def test_every_command_is_in_the_readme_table_and_every_row_is_a_command():
    table = README.split("## Commands", 1)[1].split("\n## ", 1)[0]
    rows = set(re.findall(r"^\| `gtl ([a-z-]+(?: [a-z-]+)?)", table, flags=re.M))
    documented = {r if r in _commands() else r.split()[0] for r in rows}
    assert documented - _commands() == set(), f"README documents commands that do not exist: {documented - _commands()}"
    assert _commands() - documented == set(), f"commands missing from the README table: {_commands() - documented}"


def _fields(cls) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def test_every_contract_field_is_in_the_architecture_page():
    from gtl_pipeline.problems.bundle import ProblemBundle
    from gtl_pipeline.problems.results import SolveResult
    from orchestrator.run import Run
    from orchestrator.tasks import TaskSet
    from storage import ShardMeta, TaskBatch, TrajectoryBatch

    names = set(re.findall(r"[A-Za-z_][\w]*", " ".join(_backticked(ARCH))))
    missing = {cls.__name__: [f for f in _fields(cls) if f not in names]
               for cls in (ShardMeta, TaskBatch, TrajectoryBatch, SolveResult, ProblemBundle, Run, TaskSet)}
    missing = {k: v for k, v in missing.items() if v}
    assert not missing, f"docs/architecture.md does not name these fields (in backticks): {missing}"


def test_the_architecture_page_names_every_orchestrator_module():
    mods = sorted(p.stem for p in (ROOT / "orchestrator").glob("*.py") if p.stem != "__init__")
    missing = [m for m in mods if f"orchestrator/{m}.py" not in ARCH and f"orchestrator.{m}" not in ARCH]
    assert not missing, f"docs/architecture.md does not name orchestrator modules {missing}"
