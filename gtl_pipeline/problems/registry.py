"""Problem name -> bundle. A new problem is one module with a `ProblemBundle` and one registration.

Built-in problems are listed below (gtl_pipeline/registry.py: the helper problems, methods and
executor backends share). Other problems register from their own module with `register(bundle)`;
so that worker processes (a spawned pool, Dask workers, Slurm jobs) find them too, the registering
module is added to the `GTL_PROBLEM_PLUGINS` environment variable (comma-separated modules,
imported on a lookup miss), which child processes inherit. Installed packages can also declare
bundles under the entry-point group `gtl_pipeline.problems`.
"""
from __future__ import annotations

import importlib
import os

from gtl_pipeline.checks import ConfigError, check_mapping
from gtl_pipeline.registry import Registry

from .bundle import ProblemBundle

BUILTIN = {
    "swingup": "gtl_pipeline.problems.swingup:BUNDLE",
    "talos_walk": "gtl_pipeline.problems.talos_walk:BUNDLE",
}
DEFAULT_PROBLEM = "swingup"  # what `configs/<name>.yaml` a bare `gtl` command uses
PLUGIN_ENV = "GTL_PROBLEM_PLUGINS"
ENTRY_POINT_GROUP = "gtl_pipeline.problems"


def _import_plugin_modules() -> None:
    for module in [m.strip() for m in os.environ.get(PLUGIN_ENV, "").split(",") if m.strip()]:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise ConfigError(f"problem.name: {PLUGIN_ENV} names {module!r}, which cannot be imported ({exc})") from None


PROBLEMS = Registry("problem", "problem.name", BUILTIN, ENTRY_POINT_GROUP, on_miss=_import_plugin_modules)


def register(bundle: ProblemBundle, module: str | None = None) -> ProblemBundle:
    """Register a bundle (idempotent). `module` (default: the module of the bundle's problem class,
    when it is given as a "module:Class" string) is exported to child processes via GTL_PROBLEM_PLUGINS."""
    old = PROBLEMS.loaded(bundle.name)
    if old is not None and old is not bundle and old.problem != bundle.problem:
        raise ValueError(f"problem {bundle.name!r} is already registered with another bundle")
    PROBLEMS.register(bundle.name, bundle)
    module = module or (bundle.problem.partition(":")[0] if isinstance(bundle.problem, str) else None)
    if module and bundle.name not in BUILTIN:
        mods = [m for m in os.environ.get(PLUGIN_ENV, "").split(",") if m]
        if module not in mods:
            os.environ[PLUGIN_ENV] = ",".join([*mods, module])
    return bundle


def names() -> list[str]:
    """Every problem that can be named in a config."""
    return PROBLEMS.names()


def get_bundle(name: str) -> ProblemBundle:
    return PROBLEMS.get(name)


def problem_class(name: str):
    return get_bundle(name).problem_class()


def make_problem(section: dict):
    """Build a problem from the `problem:` section of a config (validated by the problem itself)."""
    section = check_mapping("problem", section, allow_none=False)
    if not isinstance(section.get("name"), str):
        raise ConfigError(f"problem.name: required, a problem name (known: {', '.join(names())})")
    return get_bundle(section["name"]).make_problem(section)
