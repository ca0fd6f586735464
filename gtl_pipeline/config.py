"""Typed, validated run configuration.

A config is a YAML file with sections `problem`, `gtl`, `network`, `training`, `execution` and
`evaluation`. Everything is checked before anything is written, and every error names the field
(``gtl.n_tasks: must be > 0``) so that a typo never silently falls back to a default.
"""
from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from gtl_pipeline.checks import ConfigError, check, check_choice, check_float, check_int, check_mapping, short_repr

__all__ = ["ConfigError", "check", "GTLConfig", "NetworkConfig", "TrainConfig", "ExecutionConfig",
           "EvaluationConfig", "RunConfig", "parse_config", "load_config", "config_to_yaml"]

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"

# Upper limits of the sizes a config may ask for (checked before anything is written): beyond them a
# run would exhaust memory or never end, and fail late with a traceback instead of one line.
MAX_TASKS = 10_000_000  # gtl.n_tasks, evaluation.n_tasks: tasks per iteration / per held-out set
MAX_STEPS = 1_000_000_000  # training.steps: gradient steps of one training
MAX_BOOT = 1_000_000  # evaluation.n_boot: bootstrap resamples
MAX_CONFIG_BYTES = 10 * 1024 * 1024  # a config file larger than this is not a config
MAX_CONFIG_NODES = 1_000_000  # YAML nodes after alias expansion (an alias bomb is refused)


def build_dataclass(cls, data: dict | None, section: str):
    """Instantiate a (frozen) dataclass from a dict, rejecting unknown keys with the field name.

    ValueErrors raised by the dataclass' own validation are re-raised as ConfigError prefixed with
    the section, so `network.n_up: ...` tells the user where to look.
    """
    data = check_mapping(section, data)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{section}.{unknown[0]}: unknown key (allowed: {', '.join(sorted(names))})")
    try:
        return cls(**data)
    except ConfigError as exc:
        raise ConfigError(f"{section}.{str(exc)[:1000]}") from None
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{section}: {str(exc)[:1000]}") from None


@dataclass(frozen=True)
class GTLConfig:
    """The outer loop: which method, how many tasks per iteration, how hard the guidance pulls.

    `method` names an entry of the orchestrator's method registry ('regression', 'gtl0', 'gtl'); the
    orchestrator checks the name before anything is written (config parsing stays import-free).
    `alpha`: full GTL's multiplier step, in [0, 1] (refused above 1 with the reason).
    """

    method: str = "gtl0"
    n_tasks: int = 1000
    shard_size: int = 100
    rho: float = 1.0
    gamma: float = 1.0
    alpha: float = 0.0
    seed: int = 0
    max_iterations: int = 100  # the method stops the run after this many iterations (or earlier, by its own rule)
    # Full GTL (method 'gtl'): stop when the mean change of the multipliers (norm-inf over the error
    # channels, in the metric's unit) falls below this, or (the paper's rule) when the mean squared
    # norm-inf primal residual stops decreasing.
    admm_tol: float = 1e-3
    warm_start_from_targets: bool = True
    # Full GTL: start each re-solve from the task's previous primal-dual iterate (kept beside the
    # shards, storage/iterates.py), falling back to the Z warm start; false: from Z, like GTL-0.
    warm_start_from_iterates: bool = True
    # How many of the latest iterations' solutions W^k is trained on: 1 = only iteration k (the
    # paper's GTL-0, warm-started from W^{k-1}); 0 = all iterations so far (nothing solved is wasted).
    train_window: int = 1
    # Start W^k from W^{k-1}'s weights (the paper). Measured on the swing-up, 3000 tasks: warm 0.143 rad
    # median held-out error vs 0.101 from scratch (early stopping keeps the warm start in its basin).
    warm_start_network: bool = True

    def __post_init__(self):
        check(isinstance(self.method, str) and bool(self.method), "method", f"must be a method name, got {self.method!r}")
        check_int("n_tasks", self.n_tasks, 1)
        check_int("shard_size", self.shard_size, 1)
        check_float("rho", self.rho, 0.0, 1e6)
        check_float("gamma", self.gamma, 0.0, 1e6, low_open=True)
        check_float("alpha", self.alpha, 0.0, 1e6)
        check(self.alpha <= 1.0, "alpha",
              f"must be at most 1, got {self.alpha!r}: the paper's multiplier step Lambda += alpha (X - Z) has "
              "alpha in [0, 1] (1: ADMM's scaled dual step for the penalty rho, 0: GTL-0); a larger step "
              "over-relaxes the multipliers past what the penalty rho enforces")
        check_int("seed", self.seed, 0, 2**63 - 1)
        check_int("max_iterations", self.max_iterations, 1, 10_000)
        check_float("admm_tol", self.admm_tol, 0.0)
        check_int("train_window", self.train_window, 0)
        for name in ("warm_start_from_targets", "warm_start_from_iterates", "warm_start_network"):
            check(isinstance(getattr(self, name), bool), name, f"must be true or false, got {getattr(self, name)!r}")


# Names of TrajectoryNet's activations (network.ACTIVATIONS maps them to torch modules).
ACTIVATION_NAMES = ("elu", "tanh", "relu", "gelu", "silu", "softsign")
UPSAMPLE_MODES = ("linear", "nearest")
NETWORK_HEADS = ("deconv", "spline")
LR_SCHEDULES = ("none", "plateau", "cosine")
TRAIN_LOSSES = ("problem", "standardised")
SELECT_BY = ("metric", "loss")
SELECT_STATISTICS = ("median", "mean")


@dataclass(frozen=True)
class NetworkConfig:
    """Hyper-parameters of `network.TrajectoryNet` (paper notation in brackets).

    n_hidden_layers [N_h], hidden_size [L_h], n_up [N_up], kernel_size [N_k] (odd, so that
    'same' padding is symmetric), activation, upsample_mode ('linear' or 'nearest').

    `head`: how the L_T samples are produced. 'deconv' (default): the paper's upsampling +
    convolution decoder, p free output channels. 'spline': per generalised position, the N + 3
    coefficients of a uniform cubic B-spline on `spline_intervals` (N) intervals over normalised
    time; positions and velocities are fixed linear maps of them (v = dq/dt / T exactly). It needs
    the state layout [positions..., velocities...] (p even); set `spline_intervals` to the problem's
    number of collocation intervals (walking: `problem.knots`) so the head spans the problem's own
    interpolant (gtl_pipeline/network.py explains). n_up, kernel_size, upsample_mode, padding_mode
    and crop only shape the 'deconv' head.
    """

    n_hidden_layers: int = 1
    hidden_size: int = 200
    n_up: int = 5
    kernel_size: int = 5
    activation: str = "elu"
    upsample_mode: str = "linear"
    padding_mode: str = "replicate"  # Conv1d padding at the sequence ends: 'zeros' or 'replicate'
    crop: str = "center"  # which L_T of the L0 * 2^N_up decoded samples are kept: 'center' or 'start'
    head: str = "deconv"  # 'deconv' (the paper's decoder) | 'spline' (cubic B-spline coefficients, v = dq/dt)
    spline_intervals: int = 20  # head 'spline': uniform intervals N of the B-spline (N + 3 coefficients)

    def __post_init__(self) -> None:
        check_int("n_hidden_layers", self.n_hidden_layers, 1, 16)
        check_int("hidden_size", self.hidden_size, 1, 65536)
        check_int("n_up", self.n_up, 1, 10)
        check_int("kernel_size", self.kernel_size, 1, 63)
        check(self.kernel_size % 2 == 1, "kernel_size", f"must be odd, got {self.kernel_size}")
        check_choice("activation", self.activation, ACTIVATION_NAMES)
        check_choice("crop", self.crop, ("center", "start"))
        check_choice("padding_mode", self.padding_mode, ("zeros", "replicate"))
        check_choice("upsample_mode", self.upsample_mode, UPSAMPLE_MODES)
        check_choice("head", self.head, NETWORK_HEADS)
        check_int("spline_intervals", self.spline_intervals, 1, 100_000)

    def to_dict(self) -> dict[str, Any]:
        return {k: (int(v) if isinstance(v, np.integer) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "NetworkConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"network.{sorted(unknown)[0]}: unknown NetworkConfig field")
        return cls(**dict(d))


@dataclass(frozen=True)
class TrainConfig:
    """Training hyper-parameters (gtl_pipeline/training.py documents the loss and the selection).

    Budget: `steps` gradient steps of `batch_size` trajectories; `steps: 0` (the default, for old
    configs) means `epochs * ceil(n_train / batch_size)` steps. `eval_every`: evaluate (loss and
    metric on the validation split and on a fixed subset of the training split) every this many
    steps; 0 = once per epoch's worth of steps.
    `lr_schedule`: 'cosine' (from `lr` down to `min_lr` over the budget, after the warmup),
    'plateau' (multiply by `lr_factor` after `lr_patience` evaluations without improvement of the
    selection quantity, not below `min_lr`) or 'none'. `warmup_steps`: linear ramp of the learning
    rate from 0 over the first steps (every schedule).
    `loss`: 'problem' (default): the guided penalty's norm, weights 1/s_c per state channel and
    1/s_T on T from the problem (`channel_scales`, `T_scale`; Problem.channel_weights), so the fit
    and ADMM's penalty rho/2 * D are the same function; 'standardised': the per-channel
    standardised MSE of the paper (an ablation).
    `select`: which evaluation's weights are returned: 'metric' (the `select_statistic` of the
    norm-inf error on the problem's error channels over the validation split, in the metric's
    unit; needs the error channels, otherwise the loss is used) or 'loss' (validation loss).
    `patience`: stop after this many evaluations without improvement (0: never; the budget ends
    training). `min_delta`: an evaluation counts as an improvement when the selection quantity is
    below `best - min_delta`. `num_threads`: torch CPU threads during training (restored
    afterwards); 0 leaves the setting alone.
    `device`: 'auto' (CUDA when available, else CPU), 'cpu', 'cuda' or 'cuda:N'.
    `velocity_weight`: multiplier on the velocity channels' weights (the second half of the state,
    [positions..., velocities...]) in the loss; 1.0 = the problem's weights unchanged. The guided
    penalty must use the same weights to stay the loss' norm: `effective_channel_weights`.
    `acceleration_weight`: 0.0 = off; > 0 adds that multiple of the weighted squared error of the
    velocity channels' time derivative (finite differences of consecutive samples over the sample
    spacing T / (L_T - 1)), an acceleration error of s_v / T_ref costing 1 (s_v: the problem's
    velocity scale, T_ref: the median duration of the training targets); training.py documents it.
    """

    epochs: int = 500
    steps: int = 0
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.0
    val_fraction: float = 0.1
    patience: int = 50
    min_delta: float = 0.0
    seed: int = 0
    gamma: float = 1.0
    device: str = "auto"
    lr_schedule: str = "plateau"
    lr_factor: float = 0.5
    lr_patience: int = 20
    min_lr: float = 1e-5
    warmup_steps: int = 0
    eval_every: int = 0
    loss: str = "problem"
    select: str = "metric"
    select_statistic: str = "median"
    num_threads: int = 1
    velocity_weight: float = 1.0
    acceleration_weight: float = 0.0

    def __post_init__(self) -> None:
        check_int("epochs", self.epochs, 0, 10_000_000)
        check_int("steps", self.steps, 0, 10_000_000_000)
        check_int("batch_size", self.batch_size, 1)
        check_float("lr", self.lr, 0.0, low_open=True)
        check_float("weight_decay", self.weight_decay, 0.0)
        check_float("val_fraction", self.val_fraction, 0.0, 1.0, high_open=True)
        check_int("patience", self.patience, 0)
        check_float("min_delta", self.min_delta, 0.0)
        check_int("seed", self.seed, 0, 2**63 - 1)
        check_float("gamma", self.gamma, 0.0)
        check(isinstance(self.device, str) and (self.device in ("auto", "cpu", "cuda") or (
            self.device.startswith("cuda:") and self.device[5:].isdigit())),
            "device", f"must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {self.device!r}")
        check_choice("lr_schedule", self.lr_schedule, LR_SCHEDULES)
        check_float("lr_factor", self.lr_factor, 0.0, 1.0, low_open=True, high_open=True)
        check_int("lr_patience", self.lr_patience, 0)
        check_float("min_lr", self.min_lr, 0.0)
        check_int("warmup_steps", self.warmup_steps, 0)
        check_int("eval_every", self.eval_every, 0)
        check_choice("loss", self.loss, TRAIN_LOSSES)
        check_choice("select", self.select, SELECT_BY)
        check_choice("select_statistic", self.select_statistic, SELECT_STATISTICS)
        check_int("num_threads", self.num_threads, 0, 1024)
        check_float("velocity_weight", self.velocity_weight, 0.0, 1e6)
        check_float("acceleration_weight", self.acceleration_weight, 0.0, 1e6)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def effective_channel_weights(self, w: Any, w_T: float) -> tuple[np.ndarray, float]:
        """The loss' channel weights from the problem's (w [p], w_T) = problem.channel_weights():
        the velocity half of w (state [positions..., velocities...]) times `velocity_weight`, w_T
        unchanged. numpy only (no torch), so the solver side can use it for the guided penalty."""
        w = np.array(w, dtype=float).reshape(-1)
        if self.velocity_weight != 1.0:
            check(w.size % 2 == 0, "velocity_weight",
                  f"needs the state [positions..., velocities...] (an even number of channels), got {w.size}")
            w[w.size // 2:] *= float(self.velocity_weight)
        return w, float(w_T)


@dataclass(frozen=True)
class ExecutionConfig:
    """Where workers run: a backend name of the orchestrator's executor registry, and its options.

    The orchestrator checks the name and the options before anything is written; `options` is passed
    through to the backend (e.g. a Dask scheduler address). Where and how a run is executed does not
    change what it computes: a resumed run may use another execution section (docs/cluster.md).
    """

    executor: str = "local"
    workers: int = 0  # 0 = one per core
    options: dict = field(default_factory=dict)
    # A shard still running after this many seconds is reported as timed out and its worker stopped
    # (the other shards are recorded; a re-run retries it). None or 0: no limit.
    shard_timeout_s: float | None = None
    # How often a shard that was running when its worker died (killed, out of memory, a lost node) is
    # resent before it is reported as failed. Shards that had not started are never counted as lost.
    max_resends: int = 2
    # Not a config key: option name -> JSON of the value, for the options that came from a run
    # directory's stored snapshot (parse_config of RunDir.config()). Options that run commands
    # (a backend's `trusted_only`, e.g. slurm's setup lines) are refused from there: they must come
    # from the user's own config or command line (orchestrator/executors/base.py).
    stored_options: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self):
        check(isinstance(self.executor, str) and bool(self.executor), "executor",
              f"must be a backend name, got {short_repr(self.executor)}")
        check_int("workers", self.workers, 0, 100_000)
        object.__setattr__(self, "options", check_mapping("options", self.options))
        if self.shard_timeout_s is not None:
            check_float("shard_timeout_s", self.shard_timeout_s, 0.0, 1e9)
        check_int("max_resends", self.max_resends, 0, 1000)
        check(isinstance(self.stored_options, dict), "stored_options", "is not a config key")

    @property
    def n_workers(self) -> int:
        return self.workers or (os.cpu_count() or 1)


@dataclass(frozen=True)
class EvaluationConfig:
    """Held-out evaluation. `seed` draws the test tasks (never used for a choice); `validation_seed`
    draws the validation tasks that `gtl evaluate --split validation` uses for choosing settings
    (rho, training budget, ...). `central_fraction` < 1 samples both from the central part of each
    task range (the paper's hardware protocol used the central 90%). `repair_iterations`: the budget
    of the repair of each prediction (that many iterations of the original NLP from it, then the
    validator on the result; 0: no repair solves)."""

    n_tasks: int = 200
    seed: int = 10_000
    validation_seed: int = 20_000
    central_fraction: float = 1.0
    thresholds: tuple[float, ...] = (0.01, 0.015, 0.05)
    n_boot: int = 2000
    repair_iterations: int = 5

    def __post_init__(self):
        check_int("validation_seed", self.validation_seed, 0, 2**63 - 1)
        check(self.validation_seed != self.seed, "validation_seed", "must differ from evaluation.seed (test tasks)")
        check_float("central_fraction", self.central_fraction, 0.0, 1.0, low_open=True)
        check(isinstance(self.thresholds, (list, tuple)) and len(self.thresholds) > 0, "thresholds",
              f"must be a list of positive numbers, got {short_repr(self.thresholds)}")
        object.__setattr__(self, "thresholds", tuple(
            check_float(f"thresholds[{i}]", t, 0.0, low_open=True) for i, t in enumerate(self.thresholds)))
        check_int("n_tasks", self.n_tasks, 1, MAX_TASKS)
        check_int("seed", self.seed, 0, 2**63 - 1)
        check_int("n_boot", self.n_boot, 100, MAX_BOOT)
        check_int("repair_iterations", self.repair_iterations, 0, 100_000)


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
    # The problem parse_config built to check the problem section (a Problem is a cheap, immutable
    # description): make_problem() hands it out instead of building it again.
    built_problem: Any = field(repr=False, compare=False, default=None)

    def make_problem(self):
        """The problem of the `problem:` section (its options checked by the problem itself), built once."""
        if self.built_problem is not None:
            return self.built_problem
        from gtl_pipeline.problems.registry import make_problem

        return make_problem(self.problem)

    @property
    def bundle(self):
        """Everything the pipeline knows of the configured problem (see problems/registry.py)."""
        from gtl_pipeline.problems.registry import get_bundle

        return get_bundle(self.problem["name"])


SECTIONS = ("problem", "gtl", "network", "training", "execution", "evaluation")


def parse_config(raw: dict, source: str = "<dict>") -> RunConfig:
    if not isinstance(raw, dict):
        raise ConfigError(f"<root>: expected a mapping at the top of {source}")
    unknown = sorted(set(raw) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown section (allowed: {', '.join(SECTIONS)})")
    check("problem" in raw, "problem", "section is required")
    check_mapping("problem", raw["problem"], allow_none=False)
    for name in SECTIONS[1:]:
        check_mapping(name, raw.get(name))
    check("stored_options" not in (raw.get("execution") or {}), "execution.stored_options",
          "unknown key (it is set only for a run directory's stored config)")
    execution = raw.get("execution")
    if getattr(raw, "from_run_dir", False):  # storage.RunDir.config(): a snapshot someone else may have written
        execution = _stored_execution(execution)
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
        execution=build_dataclass(ExecutionConfig, execution, "execution"),
        evaluation=build_dataclass(EvaluationConfig, raw.get("evaluation"), "evaluation"),
        raw=raw,
        source=source,
    )
    _check_limits(cfg)
    # validates the problem section (names the field on error); kept for make_problem()
    return dataclasses.replace(cfg, built_problem=cfg.make_problem())


def _check_limits(cfg: RunConfig) -> None:
    """Limits across sections, and the upper bounds the section classes leave open (checked once
    the sections are built: a run that cannot succeed is refused before anything is written)."""
    check_int("gtl.n_tasks", cfg.gtl.n_tasks, 2, MAX_TASKS)  # training needs 2 solves (train + validation)
    check_int("training.steps", cfg.training.steps, 0, MAX_STEPS)
    check_int("training.epochs", cfg.training.epochs, 0, 10_000_000)


def _stored_execution(section: Any) -> Any:
    """The execution section of a run directory's snapshot, its options marked as stored there."""
    if not isinstance(section, dict) or not isinstance(section.get("options"), dict):
        return section
    return {**section, "stored_options": {k: json.dumps(v, sort_keys=True, default=str)
                                          for k, v in section["options"].items()}}


def load_config(path: str | os.PathLike | None = None, overrides: dict | None = None) -> RunConfig:
    if not path:
        from gtl_pipeline.problems.registry import DEFAULT_PROBLEM

        path = CONFIG_DIR / f"{DEFAULT_PROBLEM}.yaml"
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"<file>: config file not found: {path}")
    if not path.is_file():
        raise ConfigError(f"<file>: {path} is not a file")
    if path.stat().st_size > MAX_CONFIG_BYTES:
        raise ConfigError(f"<file>: {path} is {path.stat().st_size} bytes, more than a config can be "
                          f"({MAX_CONFIG_BYTES} bytes)")
    try:
        raw = safe_load_unique(path.read_text(), str(path))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ConfigError(f"<file>: {path} is not a valid YAML config ({first[:200]})") from None
    raw = raw or {}
    if not isinstance(raw, dict):
        raise ConfigError(f"<root>: expected a mapping at the top of {path}, got {type(raw).__name__}")
    for dotted, value in (overrides or {}).items():
        section, _, key = dotted.partition(".")
        raw.setdefault(section, {})[key] = value
    return parse_config(raw, str(path))


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml.SafeLoader that refuses a key given twice in one mapping (the last one would win silently)
    and a document whose aliases expand to more than MAX_CONFIG_NODES nodes (an alias bomb)."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            self.flatten_mapping(node)
            seen: dict = {}
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=True)
                try:
                    hash(key)
                except TypeError:
                    continue  # the base class reports an unhashable key
                if key in seen:
                    mark = key_node.start_mark
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicated key {short_repr(key)} (line {mark.line + 1}; first given on "
                                    f"line {seen[key] + 1}): give each key once", mark)
                seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def _count_nodes(node, limit: int) -> int:
    """Nodes of a composed YAML document with aliases expanded (a shared node counts at every use),
    stopping once past `limit`; memoised per node, so an alias bomb costs its size, not its expansion."""
    memo: dict[int, int] = {}

    def count(n) -> int:
        key = id(n)
        if key in memo:
            return memo[key]
        memo[key] = limit + 1  # a recursive alias counts as too large
        if isinstance(n, yaml.MappingNode):
            total = 1 + sum(count(k) + count(v) for k, v in n.value)
        elif isinstance(n, yaml.SequenceNode):
            total = 1 + sum(count(v) for v in n.value)
        else:
            total = 1
        memo[key] = min(total, limit + 1)
        return memo[key]

    return count(node) if node is not None else 0


def safe_load_unique(text: str, source: str = "<string>") -> Any:
    """yaml.safe_load, refusing duplicated keys and alias bombs (ConfigError naming the source)."""
    loader = _UniqueKeyLoader(text)
    try:
        node = loader.get_single_node()
        if _count_nodes(node, MAX_CONFIG_NODES) > MAX_CONFIG_NODES:
            raise ConfigError(f"<file>: {source} expands to more than {MAX_CONFIG_NODES} YAML nodes "
                              "(aliases repeated too often): not a config")
        return loader.construct_document(node) if node is not None else None
    finally:
        loader.dispose()


def config_to_yaml(cfg: RunConfig) -> str:
    return yaml.safe_dump(cfg.raw, sort_keys=False)
