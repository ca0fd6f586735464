"""Learning methods: what each iteration solves and fits. One module per method, one line here.

A method decides which tasks iteration k solves (fresh or fixed), what targets and multipliers they
carry, what W^k is fitted on and from where, and when the run stops; the stages (orchestrator/
stages.py) carry that out. Adding full GTL is one new module implementing `Method`.
"""
from __future__ import annotations

import importlib

from gtl_pipeline.checks import ConfigError

from .base import Method

METHODS = {
    "regression": "orchestrator.methods.regression:Regression",
    "gtl0": "orchestrator.methods.gtl0:GTL0",
    "gtl": "orchestrator.methods.gtl:GTL",
}


def register(name: str, ref: str) -> None:
    METHODS[name] = ref


def method_class(name: str) -> type[Method]:
    if name not in METHODS:
        raise ConfigError(f"gtl.method: unknown method {name!r} (known: {', '.join(sorted(METHODS))})")
    module, _, attr = METHODS[name].partition(":")
    return getattr(importlib.import_module(module), attr)


def get_method(cfg) -> Method:
    """The configured method, its config checked (e.g. GTL-0 needs alpha = 0)."""
    method = method_class(cfg.gtl.method)(cfg)
    method.check_config()
    return method


__all__ = ["Method", "METHODS", "get_method", "method_class", "register"]
