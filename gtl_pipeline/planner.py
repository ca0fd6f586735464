"""Online planner: a trained network turned into an executable step, optionally repaired by the NLP.

    planner = Planner.load("runs/R")                   # a run: its latest recorded checkpoint
    planner = Planner.load("W.pt", problem_config=C)   # a lone checkpoint (+ the problem section to repair)
    step = planner.plan({"name": value, ...})          # the prediction (+ U, extras at it)
    step = planner.plan(tau, repair=True, repair_iterations=5)   # + a bounded solve of the original NLP

Loading
-------
A run directory gives its latest recorded checkpoint (the highest iteration whose checkpoint the
manifest records; ``iteration=`` picks another), verified against the manifest and against the
digest it carries (`storage.RunDir.checkpoint`); the problem is rebuilt from the run's config
snapshot (the manifest's, checksum-verified). A checkpoint file is checked against the manifest of
the run it lies in, if any (`storage.verify_in_run`), then against its own digest
(`storage.verify_checkpoint`), then loaded with `training.load_checkpoint` (``weights_only``). A
checkpoint inside a run uses that run's config; a lone one records its problem's name, parameter
and state names and task ranges, not the problem's options (intervals, L_T, robot options...), so
it predicts, but it has no problem to evaluate or repair with unless ``problem_config`` (a config
file or its ``problem:`` section) is given. The problem and the checkpoint must agree (problem
name, task parameter names, state names, L_T): a mismatch is refused when loading.

Task checks
-----------
tau is a mapping name -> value (or a sequence in ``param_names`` order). Missing or unknown names,
non-numbers, NaN and inf are refused with `PlanInputError`; a value outside the task ranges
(the problem's task space, intersected with the ranges the checkpoint was trained on when it
records them) with `TaskOutOfRangeError`, naming the parameter and the range, unless
``allow_extrapolation``. All are `PlannerError`, a `ValueError`.

Step
----
`plan` returns a frozen `Step` (numpy only, arrays read-only): ``X [L_T, p]`` and ``T`` (the
prediction, or the repaired trajectory), ``X_predicted`` / ``T_predicted``, ``U [L_T, q]`` and
``extras`` (name -> [L_T, k]: whatever the problem's transcription outputs beside X, e.g. a stance
wrench, a base pose and twist), ``repaired``, ``converged``, ``repair_iterations``, ``moved``
(norm-inf over the problem's metric channels of X - X_predicted, in the metric's unit),
``latency_s`` (wall time of the prediction alone), ``repair_cpu_s`` and ``status``.

Without repair, U and extras are the problem's outputs evaluated at the lifted guess
(``problem.guess_from_trajectory(tau, X, T)``: the same primal point a repair starts from), by a
CasADi Function of the transcription built (and evaluated once) at load (``outputs=True``). The
lift and that evaluation are cheap once built (``Step.outputs_s``: ~1 ms on the small test
problem, ~5 ms on the 8-knot 12-joint walking instance, of which ~2 ms the evaluation; this
project's 2-core machine under load) but building them transcribes the problem (0.3 s, resp. 5 s):
``outputs=False`` skips it, and without a problem (a lone checkpoint without ``problem_config``)
U and extras are None. They are the problem's outputs at the *prediction* (its inverse dynamics,
where the problem lifts one), which is not a solution: they say which torques and contact wrench
the predicted motion needs, not that it is feasible; only a converged repair is.

Repair
------
``repair=True`` solves the original NLP (task tau, no guidance) from the lifted prediction with a
budget of ``repair_iterations`` solver iterations, on the backend of the problem's config
(``problem.solver``): ``ProblemSolver.solve(tau, x0=guess, max_iter=K, start="repair")``. The
solver (the problem's nlpsol) is built on the first repair (or by `warm_up`); each distinct budget
K gets its own nlpsol, built on its first use. A solve whose budget runs out returns its last
iterate (outcome 'failed'): the Step then holds that iterate with ``converged=False``; a solve that
produced no iterate (an evaluation error) leaves X at the prediction with ``repaired=False`` and
the error in ``status``. ``repair_cpu_s`` is the process CPU time of the repair: lifting the guess
plus the solve (the solve's own ``solve_time_s``, the measure a shard records for a cold solve);
the one-time construction of a new budget's nlpsol (~0.1 s on the small test problem) is not in it.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

__all__ = ["Planner", "Step", "PlannerError", "PlanInputError", "TaskOutOfRangeError", "RepairUnavailableError",
           "load_verified_checkpoint"]


class PlannerError(ValueError):
    """A planner request that cannot be served as asked (the message names the field)."""


class PlanInputError(PlannerError):
    """tau is malformed: a missing or unknown parameter name, a non-number, NaN or inf."""


class TaskOutOfRangeError(PlanInputError):
    """A task parameter lies outside the task ranges (pass allow_extrapolation=True to plan anyway)."""

    def __init__(self, name: str, value: float, low: float, high: float, what: str):
        self.name, self.value, self.low, self.high = name, value, low, high
        super().__init__(f"tau {name}={value:g} is outside [{low:g}, {high:g}] ({what}); "
                         "allow_extrapolation (--allow-extrapolation) plans anyway")


class RepairUnavailableError(PlannerError):
    """No problem to repair with (a lone checkpoint records its problem's name, not its options)."""


def _frozen(a: np.ndarray | None) -> np.ndarray | None:
    if a is None:
        return None
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


@dataclass(frozen=True)
class Step:
    """One planned step, numpy only; its arrays are read-only. See the module docstring."""

    tau: dict[str, float]
    X: np.ndarray  # [L_T, p] the trajectory to execute (repaired where repaired, else the prediction)
    T: float
    U: np.ndarray | None  # [L_T, q] controls (joint torques); None without a problem to evaluate
    extras: dict[str, np.ndarray] | None  # the transcription's other outputs, name -> [L_T, k]
    repaired: bool  # X holds a repair solve's iterate
    converged: bool  # the repair converged (outcome 'solved' or 'acceptable')
    repair_iterations: int  # solver iterations the repair used (0 without repair)
    moved: float  # norm-inf over the metric channels of X - X_predicted (0 without repair)
    latency_s: float  # wall time of the prediction
    repair_cpu_s: float  # CPU time of the repair: lift + solve (0 without repair)
    X_predicted: np.ndarray
    T_predicted: float
    state_names: tuple[str, ...] = ()
    control_names: tuple[str, ...] = ()
    in_range: bool | None = None  # tau inside the task ranges (None: no ranges known)
    status: str = "predicted"  # 'predicted' or the repair solve's status
    outcome: str = "predicted"  # 'predicted' or the repair's outcome ('solved' | 'acceptable' | 'failed')
    repair_budget: int | None = None  # the repair's iteration budget K
    outputs_s: float = 0.0  # wall time of evaluating U / extras at the lifted prediction (no repair)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready values (NaN and inf as None)."""
        def arr(a):
            if a is None:
                return None
            a = np.asarray(a, dtype=np.float64)
            return a.tolist() if np.all(np.isfinite(a)) else np.where(np.isfinite(a), a, None).tolist()

        return {
            "tau": dict(self.tau), "T": _finite_or_none(self.T), "X": arr(self.X),
            "U": arr(self.U), "extras": None if self.extras is None else {k: arr(v) for k, v in self.extras.items()},
            "repaired": self.repaired, "converged": self.converged, "repair_iterations": self.repair_iterations,
            "repair_budget": self.repair_budget, "moved": _finite_or_none(self.moved), "latency_s": self.latency_s,
            "repair_cpu_s": self.repair_cpu_s, "outputs_s": self.outputs_s, "status": self.status,
            "outcome": self.outcome, "in_range": self.in_range, "state_names": list(self.state_names),
            "control_names": list(self.control_names), "T_predicted": _finite_or_none(self.T_predicted),
            "X_predicted": arr(self.X_predicted),
        }


def load_verified_checkpoint(path: str | os.PathLike):
    """(net, meta, run) of a checkpoint file, checked like `gtl predict` does: against the manifest
    of the run it lies in (CorruptShardError), then against the digest it carries (CheckpointError
    names a file that is no checkpoint), then loaded with weights_only. `run` is the RunDir the file
    lies in, or None."""
    from gtl_pipeline.training import load_checkpoint
    from storage.checkpoints import verify_checkpoint
    from storage.run_dir import find_run, verify_in_run

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    verify_in_run(path)
    verify_checkpoint(path)
    net, meta = load_checkpoint(path)
    return net, meta, find_run(path)


def _latest_recorded_checkpoint(rd, iteration: int | None) -> tuple[Path, int]:
    """The checkpoint of `iteration` (default: the highest iteration with one) that the manifest records,
    verified (manifest entry + its own digest)."""
    recorded = sorted({int(e["iteration"]) for rel, e in rd.shards(kind="checkpoint").items()
                       if (rd.root / rel).resolve() == rd.checkpoint_path(int(e["iteration"])).resolve()})
    if not recorded:
        raise PlannerError(f"{rd.root}: the manifest records no checkpoint (train an iteration first)")
    if iteration is None:
        iteration = recorded[-1]
    elif int(iteration) not in recorded:
        raise PlannerError(f"iteration {iteration}: {rd.root} records no checkpoint of it (recorded: {recorded})")
    return rd.checkpoint(int(iteration)), int(iteration)


def _problem_section(problem_config) -> dict:
    """The `problem:` section of a config file path, a RunConfig, a full config dict or the section itself."""
    from gtl_pipeline.config import load_config

    if isinstance(problem_config, (str, os.PathLike)):
        return dict(load_config(problem_config).problem)
    if hasattr(problem_config, "problem") and isinstance(getattr(problem_config, "problem"), Mapping):
        return dict(problem_config.problem)
    if isinstance(problem_config, Mapping):
        if "problem" in problem_config and isinstance(problem_config["problem"], Mapping):
            return dict(problem_config["problem"])
        return dict(problem_config)
    raise PlannerError(f"problem_config: a config file, a RunConfig or a problem section, got "
                       f"{type(problem_config).__name__}")


class Planner:
    """A checkpoint's network, its task ranges and (where recoverable) its problem; see the module docstring."""

    def __init__(self, net, meta: dict, problem=None, *, source: str = "", iteration: int | None = None,
                 outputs: bool = True):
        self.net = net.eval()
        self.meta = dict(meta)
        self.problem = problem
        self.source = source
        self.iteration = iteration
        self.param_names: list[str] = list(meta.get("param_names") or [])
        if len(self.param_names) != net.m:
            raise PlannerError(f"{source}: the checkpoint names {len(self.param_names)} task parameters "
                               f"({self.param_names}) for a network with {net.m} inputs")
        self.state_names: list[str] = list(meta.get("state_names") or (problem.state_names if problem else []))
        self.control_names: list[str] = list(problem.control_names) if problem is not None else []
        if problem is not None:
            self._check_agreement()
        self.low, self.high, self.range_source = self._ranges()
        self._dtype = next(net.parameters()).dtype
        self._solver = None
        self._bundle = None
        self._outputs_fn = None
        self._extra_names: list[str] = []
        if problem is not None:
            from gtl_pipeline.problems.registry import get_bundle

            self._bundle = get_bundle(problem.name)
            if outputs:
                self._build_outputs()

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, source: str | os.PathLike, *, iteration: int | None = None, problem_config=None,
             outputs: bool = True, build_solver: bool = False, torch_threads: int | None = None) -> "Planner":
        """A run directory (its latest recorded checkpoint, or `iteration`'s) or a checkpoint file.

        problem_config: for a checkpoint outside any run, the problem to evaluate and repair with (a
        config file, a RunConfig, a config dict or its `problem:` section); a run's own config is used
        otherwise. outputs: build the function that evaluates U and extras at a prediction (see the
        module docstring). build_solver: build the NLP now instead of on the first repair."""
        from gtl_pipeline.config import parse_config
        from storage import RunDir

        if torch_threads is not None:
            import torch

            torch.set_num_threads(int(torch_threads))
        path = Path(source)
        if path.is_dir():
            rd = RunDir(path)
            rd.load()  # RunDirError: not a run directory, or a corrupt manifest
            ckpt, iteration = _latest_recorded_checkpoint(rd, iteration)  # verified: manifest entry + own digest
            from gtl_pipeline.training import load_checkpoint

            net, meta = load_checkpoint(ckpt)
            run = rd
        else:
            if iteration is not None:
                raise PlannerError("iteration: only with a run directory (a checkpoint file is one iteration)")
            if not path.exists():
                raise FileNotFoundError(f"{path}: no such run directory or checkpoint file")
            ckpt = path
            net, meta, run = load_verified_checkpoint(path)
            iteration = meta.get("iteration")
        problem = None
        if run is not None and run.exists():
            if problem_config is not None:
                raise PlannerError(f"problem_config: {ckpt} belongs to the run {run.root}, whose own config is used "
                                   "(an explicit problem config is for a checkpoint outside any run)")
            cfg = parse_config(run.config(), str(run.config_file))
            section = dict(cfg.problem)
        elif problem_config is not None:
            section = _problem_section(problem_config)
        else:
            section = None
        if section is not None:
            from gtl_pipeline.problems.registry import make_problem

            problem = make_problem(section)
        planner = cls(net, meta, problem, source=str(ckpt), iteration=iteration, outputs=outputs)
        if build_solver:
            planner.solver()
        return planner

    def _check_agreement(self) -> None:
        """The problem must be the one the network was trained on: same name, parameters, states, L_T."""
        pb, meta, net = self.problem, self.meta, self.net
        wrong = []
        if meta.get("problem") not in (None, pb.name):
            wrong.append(f"problem {meta.get('problem')!r} vs {pb.name!r}")
        if self.param_names != list(pb.task_space.names):
            wrong.append(f"task parameters {self.param_names} vs {list(pb.task_space.names)}")
        if meta.get("state_names") is not None and list(meta["state_names"]) != list(pb.state_names):
            wrong.append(f"states {list(meta['state_names'])} vs {list(pb.state_names)}")
        if net.p != pb.p or net.L_T != pb.L_T:
            wrong.append(f"network output [L_T={net.L_T}, p={net.p}] vs problem [L_T={pb.L_T}, p={pb.p}]")
        if wrong:
            raise PlannerError(f"{self.source}: the checkpoint does not match the problem config: {'; '.join(wrong)}")

    def _ranges(self) -> tuple[np.ndarray | None, np.ndarray | None, str]:
        """Task ranges to check tau against: the problem's task space, intersected with the ranges the
        checkpoint was trained on (when it records them)."""
        m = len(self.param_names)
        lo = hi = None
        what = []
        if self.problem is not None:
            lo, hi = np.array(self.problem.task_space.low, float), np.array(self.problem.task_space.high, float)
            what.append("the problem's task space")
        mlo, mhi = self.meta.get("param_low"), self.meta.get("param_high")
        if mlo is not None and mhi is not None and len(mlo) == m and len(mhi) == m:
            mlo, mhi = np.asarray(mlo, float), np.asarray(mhi, float)
            lo = mlo if lo is None else np.maximum(lo, mlo)
            hi = mhi if hi is None else np.minimum(hi, mhi)
            what.append("the range the network was trained on")
        if lo is not None and np.any(lo > hi):
            i = int(np.flatnonzero(lo > hi)[0])
            raise PlannerError(f"{self.param_names[i]}: the problem's task space and the range the network was "
                               f"trained on do not overlap")
        return lo, hi, " and ".join(what)

    def _build_outputs(self) -> None:
        import casadi as ca

        tr = self.problem.transcribe()
        if tr.outputs is not None:
            # the problem's own per-sample output Function (the walking problem's mapped samples): the
            # inlined SX of the samples (tr.X_samples, tr.extras: lazy there) is then never expanded
            names = tr.outputs.name_out()
            self._extra_names = [n[len("extra_"):] for n in names if n.startswith("extra_")]
            w, tau = ca.MX.sym("w", tr.outputs.size_in("w")), ca.MX.sym("tau", tr.outputs.size_in("tau"))
            out = tr.outputs.call({"w": w, "tau": tau})
            self._outputs_fn = ca.Function("plan_outputs", [w, tau], [out["X_samples"], out["T"], out["U_samples"],
                                           *[out[f"extra_{k}"] for k in self._extra_names]])
        else:
            self._extra_names = list(tr.extras)
            self._outputs_fn = ca.Function("plan_outputs", [tr.w, tr.tau], [tr.X_samples, tr.T, tr.U_samples,
                                           *[tr.extras[k] for k in self._extra_names]])
        # One evaluation now: a problem's lift may build its own functions on first use (seconds), which
        # belongs to loading, not to the first plan.
        centre = 0.5 * (self.low + self.high) if self.low is not None else \
            self.net.tau_mean.detach().cpu().double().numpy()
        self._evaluate_outputs(centre, *self.predict(centre))

    # ------------------------------------------------------------------ solver
    @property
    def can_repair(self) -> bool:
        return self.problem is not None

    @property
    def metric_unit(self) -> str | None:
        return self._bundle.metric.unit if self._bundle is not None else None

    def solver(self):
        """The problem's ProblemSolver, built once (RepairUnavailableError without a problem)."""
        if self.problem is None:
            raise RepairUnavailableError(
                f"{self.source}: a lone checkpoint records its problem's name ({self.meta.get('problem')!r}) but not "
                "its options, so there is no NLP to repair with: load it from its run directory (--run-dir), or give "
                "the problem config it was trained with (problem_config= / --config)")
        if self._solver is None:
            self._solver = self.problem.build()
        return self._solver

    def warm_up(self, repair_iterations: int | None = 5) -> None:
        """Build the solver, and run one repair of the centre of the ranges with this budget so that
        the nlpsol of that budget exists before the first real call (None: build only)."""
        self.solver()
        if repair_iterations is not None and self.low is not None:
            centre = 0.5 * (self.low + self.high)
            self.plan(dict(zip(self.param_names, centre.tolist())), repair=True, repair_iterations=repair_iterations)

    # ------------------------------------------------------------------ planning
    def check_tau(self, tau, allow_extrapolation: bool = False) -> tuple[np.ndarray, dict[str, float], bool | None]:
        """(vector in param_names order, dict, in_range) or PlanInputError / TaskOutOfRangeError."""
        names = self.param_names
        if isinstance(tau, Mapping):
            missing = [n for n in names if n not in tau]
            unknown = [str(n) for n in tau if n not in names]
            if missing or unknown:
                raise PlanInputError(f"tau: missing {missing}, unknown {unknown}; parameters are {names}")
            items = [(n, tau[n]) for n in names]
        else:
            values = np.asarray(tau, dtype=object).ravel() if not isinstance(tau, (str, bytes)) else None
            if values is None or values.size != len(names):
                raise PlanInputError(f"tau: a mapping name -> value, or {len(names)} values in the order {names}")
            items = list(zip(names, values.tolist()))
        vec = np.empty(len(names))
        for i, (n, v) in enumerate(items):
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise PlanInputError(f"tau {n}: must be a number, got {v!r}")
            if not math.isfinite(float(v)):
                raise PlanInputError(f"tau {n}: must be a finite number, got {v!r}")
            vec[i] = float(v)
        in_range = None
        if self.low is not None:
            outside = [i for i in range(len(names)) if not self.low[i] <= vec[i] <= self.high[i]]
            in_range = not outside
            if outside and not allow_extrapolation:
                i = outside[0]
                raise TaskOutOfRangeError(names[i], vec[i], self.low[i], self.high[i], self.range_source)
        return vec, dict(zip(names, vec.tolist())), in_range

    def predict(self, tau_vec: np.ndarray) -> tuple[np.ndarray, float]:
        """The network at one checked task vector: (X [L_T, p], T), float64."""
        import torch

        with torch.inference_mode():
            X, T = self.net(torch.from_numpy(np.asarray(tau_vec, float).reshape(1, -1)).to(self._dtype))
        return X[0].numpy().astype(np.float64), float(T[0])

    def _evaluate_outputs(self, vec: np.ndarray, X: np.ndarray, T: float):
        """(U, extras) of the problem's outputs at the lifted prediction, or (None, None)."""
        if self._outputs_fn is None:
            return None, None
        w0 = self.problem.guess_from_trajectory(vec, X, T)
        outs = self._outputs_fn(w0, vec)
        U = np.asarray(outs[2])
        extras = {k: _frozen(np.asarray(v)) for k, v in zip(self._extra_names, outs[3:])}
        return U, extras

    def plan(self, tau, repair: bool = False, repair_iterations: int = 5, allow_extrapolation: bool = False) -> Step:
        """One step for task tau; see the module docstring."""
        if repair:
            if isinstance(repair_iterations, bool) or not isinstance(repair_iterations, (int, np.integer)) \
                    or repair_iterations < 1:
                raise PlannerError(f"repair_iterations: a positive number of solver iterations, got {repair_iterations!r}")
            self.solver()  # RepairUnavailableError before any work
        vec, tau_dict, in_range = self.check_tau(tau, allow_extrapolation)
        t0 = time.perf_counter()
        X_pred, T_pred = self.predict(vec)
        latency = time.perf_counter() - t0
        if not (np.all(np.isfinite(X_pred)) and math.isfinite(T_pred)):
            raise PlannerError(f"{self.source}: the prediction for this task is not finite")
        common = dict(tau=tau_dict, latency_s=latency, X_predicted=_frozen(X_pred), T_predicted=T_pred,
                      state_names=tuple(self.state_names), control_names=tuple(self.control_names), in_range=in_range)
        if not repair:
            t1 = time.perf_counter()
            U, extras = self._evaluate_outputs(vec, X_pred, T_pred)
            return Step(X=_frozen(X_pred), T=T_pred, U=_frozen(U), extras=extras, repaired=False, converged=False,
                        repair_iterations=0, moved=0.0, repair_cpu_s=0.0, outputs_s=time.perf_counter() - t1, **common)
        solver = self.solver()
        c0 = time.process_time()
        x0 = self.problem.guess_from_trajectory(vec, X_pred, T_pred)
        lift_cpu = time.process_time() - c0
        res = solver.solve(vec, x0=x0, max_iter=int(repair_iterations), start="repair")
        cpu = lift_cpu + res.solve_time_s  # not the one-time construction of a new budget's nlpsol
        if np.all(np.isfinite(res.X)) and math.isfinite(res.T):
            ch = self._bundle.error_indices(self.problem)
            moved = float(np.max(np.abs(res.X[:, ch] - X_pred[:, ch]))) if ch else 0.0
            return Step(X=_frozen(res.X), T=float(res.T), U=_frozen(res.U),
                        extras={k: _frozen(v) for k, v in res.extras.items()}, repaired=True, converged=res.success,
                        repair_iterations=max(int(res.iterations), 0), moved=moved, repair_cpu_s=cpu,
                        status=res.status, outcome=res.outcome, repair_budget=int(repair_iterations), **common)
        U, extras = self._evaluate_outputs(vec, X_pred, T_pred)  # no iterate: the prediction stays
        return Step(X=_frozen(X_pred), T=T_pred, U=_frozen(U), extras=extras, repaired=False, converged=False,
                    repair_iterations=max(int(res.iterations), 0), moved=0.0, repair_cpu_s=cpu, status=res.status,
                    outcome=res.outcome, repair_budget=int(repair_iterations), **common)

    def __repr__(self) -> str:
        pb = self.problem.name if self.problem is not None else f"{self.meta.get('problem')} (no options)"
        return f"Planner({self.source!r}, problem={pb}, iteration={self.iteration}, m={self.net.m})"
