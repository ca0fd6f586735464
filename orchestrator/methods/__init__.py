"""Learning methods: what each iteration solves and fits. One module per method, one line here.

A method decides which tasks iteration k solves (fresh or fixed), what targets and multipliers they
carry, what W^k is fitted on and from where, the guidance weight rho, and when the run stops; the
stages (orchestrator/tasks.py, solve.py, train.py) carry that out. Built in: `regression`, `gtl0`
(GTL-0), `gtl` (full GTL, ADMM). A plugin method is a `Method` subclass registered here with
`register(name, "module:Class")` or declared under the entry-point group `gtl_pipeline.methods`
(gtl_pipeline/registry.py).
"""
from __future__ import annotations

from gtl_pipeline.registry import Registry

from .base import Method

METHODS = Registry("method", "gtl.method", {
    "regression": "orchestrator.methods.regression:Regression",
    "gtl0": "orchestrator.methods.gtl0:GTL0",
    "gtl": "orchestrator.methods.gtl:GTL",
}, group="gtl_pipeline.methods")


def register(name: str, ref) -> None:
    METHODS.register(name, ref)


def method_class(name: str) -> type[Method]:
    return METHODS.get(name)


def get_method(cfg) -> Method:
    """The configured method, its config checked (e.g. GTL-0 needs alpha = 0)."""
    method = method_class(cfg.gtl.method)(cfg)
    method.check_config()
    return method


__all__ = ["Method", "METHODS", "get_method", "method_class", "register"]
