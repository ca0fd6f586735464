"""Typed, validated run configuration.

A config is a YAML file with sections `problem`, `gtl`, `network`, `training`, `execution` and
`evaluation`. Everything is checked before anything is written, and every error names the field
(``gtl.n_tasks: must be > 0``) so that a typo never silently falls back to a default.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
DEFAULT_CONFIG = CONFIG_DIR / "swingup.yaml"


class ConfigError(ValueError):
    """A config value is missing, unknown or out of range; the message starts with the field."""


def check(cond: bool, field_name: str, msg: str) -> None:
    if not cond:
        raise ConfigError(f"{field_name}: {msg}")


def build_dataclass(cls, data: dict | None, section: str):
    """Instantiate a (frozen) dataclass from a dict, rejecting unknown keys with the field name.

    ValueErrors raised by the dataclass' own validation are re-raised as ConfigError prefixed with
    the section, so `network.n_up: ...` tells the user where to look.
    """
    data = dict(data or {})
    if not isinstance(data, dict):
        raise ConfigError(f"{section}: expected a mapping, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{section}.{unknown[0]}: unknown key (allowed: {', '.join(sorted(names))})")
    try:
        return cls(**data)
    except ConfigError as exc:
        raise ConfigError(f"{section}.{exc}") from None
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{section}: {exc}") from None


@dataclass(frozen=True)
class GTLConfig:
    """The outer loop: how many tasks per iteration, how hard the guidance pulls."""

    method: str = "gtl0"  # 'gtl0' (alpha = 0, resample tasks) or 'gtl' (multipliers, fixed tasks)
    n_tasks: int = 1000
    shard_size: int = 100
    rho: float = 1.0
    gamma: float = 1.0
    alpha: float = 0.0
    seed: int = 0
    warm_start_from_targets: bool = True
    # How many of the latest iterations' solutions W^k is trained on: 1 = only iteration k (the
    # paper's GTL-0, warm-started from W^{k-1}); 0 = all iterations so far (nothing solved is wasted).
    train_window: int = 1
    # Start W^k from W^{k-1}'s weights (the paper). Measured on the swing-up, 3000 tasks: warm 0.143 rad
    # median held-out error vs 0.101 from scratch (early stopping keeps the warm start in its basin).
    warm_start_network: bool = True

    def __post_init__(self):
        check(self.method in ("gtl0", "gtl"), "method", f"must be 'gtl0' or 'gtl', got {self.method!r}")
        check(self.method == "gtl0", "method", "'gtl' (ADMM multipliers, alpha > 0) is not implemented yet; use 'gtl0'")
        check(isinstance(self.n_tasks, int) and self.n_tasks > 0, "n_tasks", f"must be a positive integer, got {self.n_tasks!r}")
        check(isinstance(self.shard_size, int) and self.shard_size > 0, "shard_size", f"must be a positive integer, got {self.shard_size!r}")
        check(self.rho >= 0, "rho", f"must be >= 0, got {self.rho!r}")
        check(self.gamma > 0, "gamma", f"must be > 0, got {self.gamma!r}")
        check(0 <= self.alpha <= 10, "alpha", f"must be in [0, 10], got {self.alpha!r}")
        check(self.method != "gtl0" or self.alpha == 0, "alpha", "GTL-0 has alpha = 0 by definition")
        check(isinstance(self.train_window, int) and self.train_window >= 0, "train_window",
              f"must be an integer >= 0 (0 = all iterations), got {self.train_window!r}")


@dataclass(frozen=True)
class ExecutionConfig:
    """Where workers run. 'process' is a local pool; cluster backends plug in behind the same Executor API."""

    executor: str = "process"  # 'process' | 'serial'
    workers: int = 0  # 0 = one per core

    def __post_init__(self):
        check(self.executor in ("process", "serial"), "executor", f"must be 'process' or 'serial', got {self.executor!r}")
        check(isinstance(self.workers, int) and self.workers >= 0, "workers", f"must be >= 0, got {self.workers!r}")

    @property
    def n_workers(self) -> int:
        return self.workers or (os.cpu_count() or 1)


@dataclass(frozen=True)
class EvaluationConfig:
    n_tasks: int = 200
    seed: int = 10_000
    thresholds: tuple[float, ...] = (0.01, 0.05)
    n_boot: int = 2000

    def __post_init__(self):
        object.__setattr__(self, "thresholds", tuple(float(t) for t in self.thresholds))
        check(isinstance(self.n_tasks, int) and self.n_tasks > 0, "n_tasks", f"must be a positive integer, got {self.n_tasks!r}")
        check(all(t > 0 for t in self.thresholds), "thresholds", "must all be > 0")
        check(self.n_boot >= 100, "n_boot", "must be >= 100")


@dataclass(frozen=True)
class RunConfig:
    problem: dict
    gtl: GTLConfig
    network: Any  # gtl_pipeline.network.NetworkConfig
    training: Any  # gtl_pipeline.training.TrainConfig
    execution: ExecutionConfig
    evaluation: EvaluationConfig
    raw: dict = field(repr=False, compare=False, default_factory=dict)
    source: str = ""

    def make_problem(self):
        from gtl_pipeline.problems.registry import make_problem

        return make_problem(self.problem)


SECTIONS = ("problem", "gtl", "network", "training", "execution", "evaluation")


def parse_config(raw: dict, source: str = "<dict>") -> RunConfig:
    from gtl_pipeline.network import NetworkConfig
    from gtl_pipeline.training import TrainConfig

    if not isinstance(raw, dict):
        raise ConfigError(f"<root>: expected a mapping at the top of {source}")
    unknown = sorted(set(raw) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown section (allowed: {', '.join(SECTIONS)})")
    check("problem" in raw and isinstance(raw["problem"], dict), "problem", "section is required")
    # One gamma: the guided penalty (gtl.gamma) and the loss R_gamma (training.gamma) must agree.
    gamma = (raw.get("gtl") or {}).get("gamma", GTLConfig.gamma)
    train_section = dict(raw.get("training") or {})
    check(train_section.get("gamma", gamma) == gamma, "training.gamma",
          f"must equal gtl.gamma ({gamma}); leave it out to inherit it")
    train_section["gamma"] = gamma
    cfg = RunConfig(
        problem=dict(raw["problem"]),
        gtl=build_dataclass(GTLConfig, raw.get("gtl"), "gtl"),
        network=build_dataclass(NetworkConfig, raw.get("network"), "network"),
        training=build_dataclass(TrainConfig, train_section, "training"),
        execution=build_dataclass(ExecutionConfig, raw.get("execution"), "execution"),
        evaluation=build_dataclass(EvaluationConfig, raw.get("evaluation"), "evaluation"),
        raw=raw,
        source=source,
    )
    cfg.make_problem()  # validates the problem section (names the field on error)
    return cfg


def load_config(path: str | os.PathLike | None = None, overrides: dict | None = None) -> RunConfig:
    path = Path(path) if path else DEFAULT_CONFIG
    if not path.exists():
        raise ConfigError(f"<file>: config file not found: {path}")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"<file>: {path} is not valid YAML: {exc}") from None
    raw = raw or {}
    for dotted, value in (overrides or {}).items():
        section, _, key = dotted.partition(".")
        raw.setdefault(section, {})[key] = value
    return parse_config(raw, str(path))


def config_to_yaml(cfg: RunConfig) -> str:
    return yaml.safe_dump(cfg.raw, sort_keys=False)
