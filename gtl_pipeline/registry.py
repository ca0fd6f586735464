"""One registry helper for every plug-in point: problems, methods, executor backends.

A registry maps a name to a "package.module:attribute" reference, imported on first use (naming a
backend in a config must not import its cluster library). Three sources, in this order: the
built-in table, `register(name, ref_or_object)` calls, and the entry points of an installed
package in the registry's group, so a plugin method or backend installs the way a plugin problem
does:

    [project.entry-points."gtl_pipeline.methods"]
    my_method = "my_package.method:MyMethod"

An unknown name is a ConfigError naming the config field and the known names.
"""
from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Any, Callable

from gtl_pipeline.checks import ConfigError


def resolve(ref: Any) -> Any:
    """A "package.module:attribute" reference, imported; anything else is returned as is."""
    if not isinstance(ref, str):
        return ref
    module, sep, attr = ref.partition(":")
    if not sep:
        raise ValueError(f"{ref!r}: expected 'package.module:attribute'")
    obj = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


class Registry:
    """name -> reference (or object), resolved once; see the module docstring."""

    def __init__(self, what: str, field: str, builtin: dict[str, Any], group: str,
                 on_miss: Callable[[], None] | None = None):
        self.what, self.field, self.group = what, field, group
        self.builtin = dict(builtin)
        self._refs: dict[str, Any] = dict(builtin)
        self._loaded: dict[str, Any] = {}
        self._on_miss = on_miss  # e.g. import the plugin modules named in an environment variable

    def register(self, name: str, ref: Any) -> None:
        """Add or replace `name` (a "module:attr" string or the object itself)."""
        self._refs[name] = ref
        self._loaded.pop(name, None)
        if not isinstance(ref, str):
            self._loaded[name] = ref

    def loaded(self, name: str) -> Any:
        """The object of `name` if it was registered or imported already, else None (imports nothing)."""
        return self._loaded.get(name)

    def _discover(self) -> None:
        if self._on_miss is not None:
            self._on_miss()
        for ep in entry_points(group=self.group):
            self._refs.setdefault(ep.name, ep.value)

    def names(self) -> list[str]:
        """Every name a config may give (entry points included)."""
        self._discover()
        return sorted(self._refs)

    def __contains__(self, name: str) -> bool:
        if name not in self._refs:
            self._discover()
        return name in self._refs

    def get(self, name: str) -> Any:
        """The object registered under `name`, imported on first use (ConfigError naming the field)."""
        if name in self._loaded:
            return self._loaded[name]
        if name not in self:
            raise ConfigError(f"{self.field}: unknown {self.what} {name!r} (known: {', '.join(self.names())})")
        obj = self._loaded[name] = resolve(self._refs[name])
        return obj
