"""Training of :class:`~gtl_pipeline.network.TrajectoryNet`: a step budget with a learning-rate
schedule, model selection on the validation split by the error metric itself, warm start and
checkpoints.

Loss (``TrainConfig.loss``)
---------------------------
``'problem'`` (default), in physical units with the problem's channel weights
``(w, w_T) = problem.channel_weights()`` (``1 / channel_scales``, ``1 / T_scale``)::

    R = mean_i [ (1/L_T) sum_t sum_c (w_c (X_hat - X)_itc)^2 + gamma^2 (w_T (T_hat - T)_i)^2 ]

This is the guided penalty ``D`` of problems/solver.py with ``lam = 0`` and the prediction as the
target, so the fit and ADMM's penalty are one norm (:func:`weighted_loss`). A metric channel whose
scale is 1 is weighted in the metric's own unit (the swing-up's pole angle: rad, unnormalised); the
other channels and T by the stated factors 1/s_c, 1/s_T. Without weights (``channel_weights=None``)
the weights are ``1 / (sqrt(p) std_c)`` and ``1 / std_T`` from the normalisation:
``'standardised'``, the paper's per-channel standardised MSE (:func:`r_gamma_loss`), which is also
what ``loss: 'standardised'`` selects.

Velocity and acceleration weights (``velocity_weight``, ``acceleration_weight``)
-------------------------------------------------------------------------------
Both need the state layout ``[positions..., velocities...]`` (p even; the second half are the time
derivatives of the first). ``velocity_weight`` multiplies the velocity channels' weights ``w_c``
(either loss; 1.0 = unchanged): the loss' weights are :func:`effective_channel_weights`, and the
guided penalty must use the very same ones to stay the loss' norm. ``acceleration_weight`` (0 = off)
adds, per task, ::

    acceleration_weight * (1/(L_T-1)) sum_t sum_{c in velocities} (w_a,c (A_hat - A)_itc)^2,
    A_t = (V_{t+1} - V_t) / (T / (L_T - 1))

where each trajectory is differenced with its own duration (the prediction with T_hat, floored as
the spline head floors it, the target with T) and ``w_a,c = T_ref / s_c`` (:func:`acceleration_weights`):
an acceleration error of ``s_c / T_ref`` costs 1, as a velocity error of ``s_c`` does. ``s_c`` is
the problem's (unweighted) velocity scale (``1 / w_c``; with the 'standardised' loss
``sqrt(p) std_c``) and ``T_ref`` the median duration of the training split's targets (a typical
time over which the velocity changes by its own scale; the problem's ``T_scale`` is a tolerance on
T, not a duration). ``velocity_weight`` does not enter ``w_a``: the two knobs are independent.
The guided penalty D has no acceleration term, so with ``acceleration_weight > 0`` the loss and D
are no longer one norm (full GTL's ADMM then fits in another norm than the one its solves pull in).

Budget, schedule, evaluation
----------------------------
``steps`` gradient steps of ``batch_size`` trajectories each (``steps: 0``: ``epochs *
ceil(n_train / batch_size)``). Batches are index slices of a stream of seeded permutations of the
training split (tensors on the device, no per-sample Python). Every ``eval_every`` steps (default:
one epoch's worth) the loss and the norm-inf error on the error channels (physical units) are
computed on the validation split and on a fixed subset (at most ``TRAIN_EVAL_MAX``) of the training
split (or on the ``validation`` set given to :func:`train`, when one is; then every given task is
fitted); ``history`` holds one entry per evaluation, ``history[0]`` (``step == 0``) the initial
network (fresh or warm-started). The learning rate follows a linear warmup then the schedule
('cosine' to ``min_lr``, 'plateau' on the selection quantity, or 'none').

Model selection
---------------
The returned weights are those of the evaluation with the best selection quantity: the
``select_statistic`` (median/mean) of the validation metric when ``select == 'metric'`` and error
channels are given, else the validation loss (the training loss without a validation split). It
can be the initial state (``best_step == 0``). ``patience`` evaluations without improvement stop
training early (0: never).

Warm start and normalisation
----------------------------
When ``init_state`` (the previous GTL iteration's ``state_dict``) is given, the whole state is
loaded, *including its normalisation buffers*, and the normalisation is **not** refitted.  The
weights were learnt for that normalisation: refitting the buffers to the new data would change the
function the network computes (its outputs are rescaled/shifted per channel), so the "warm" start
would no longer start from the previous model and would lose most of the benefit.  In GTL the tasks
are drawn from the same task space at every iteration and the trajectories only move a little, so
the previous statistics remain a good normalisation.  A state whose ``norm_fitted`` flag is false
is normalised from the new training split.
"""

from __future__ import annotations

import copy
import math
import os
import pickle
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from storage.atomic import atomic_path
from storage.errors import CheckpointError

from .config import NetworkConfig, TrainConfig
from .network import TrajectoryNet

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "TRAIN_EVAL_MAX",
    "TrainConfig",
    "TrainResult",
    "acceleration_weights",
    "effective_channel_weights",
    "finite_difference_acceleration",
    "learning_rate",
    "load_checkpoint",
    "plan_steps",
    "r_gamma_loss",
    "resolve_device",
    "save_checkpoint",
    "split_indices",
    "train",
    "weighted_loss",
]

CHECKPOINT_FORMAT = "gtl-trajectory-net"
CHECKPOINT_VERSION = 1
_RESERVED_META = ("format", "format_version", "m", "p", "L_T", "net_config")
TRAIN_EVAL_MAX = 2048  # training tasks the train-side metric is computed on (a fixed subset)
_EVAL_CHUNK = 1024


@dataclass
class TrainResult:
    net: TrajectoryNet  # best weights, on CPU, eval mode
    history: list[dict[str, Any]]
    best_epoch: float  # best_step in epochs (best_step * batch_size / n_train)
    best_val_loss: float  # loss of the selected state (validation; train loss without a validation set)
    wall_time_s: float
    n_train: int
    n_val: int
    epochs_run: float = 0.0
    stopped_early: bool = False
    stop_reason: str = "budget"  # 'budget' | 'patience' | 'non_finite_loss'
    warm_start: bool = False
    device: str = "cpu"
    config: dict[str, Any] = field(default_factory=dict)
    best_step: int = 0
    steps_run: int = 0
    selected_by: str = "loss"  # 'metric' (validation metric statistic) | 'loss'
    best_val_metric: float | None = None  # statistic of the validation metric at best_step
    best_train_metric: float | None = None
    train_samples_per_s: float = 0.0  # trajectories per second of the gradient steps (evaluation excluded)
    epoch_time_s: float = 0.0  # seconds per epoch's worth of steps (evaluation excluded)

    def summary(self) -> dict[str, Any]:
        """Plain-Python summary (JSON- and checkpoint-friendly), without the net and history."""
        first = self.history[0] if self.history else {}
        return {
            "best_epoch": float(self.best_epoch),
            "best_step": int(self.best_step),
            "best_val_loss": float(self.best_val_loss),
            "best_val_metric": self.best_val_metric,
            "best_train_metric": self.best_train_metric,
            "selected_by": self.selected_by,
            "initial_train_loss": first.get("train_loss"),
            "initial_val_loss": first.get("val_loss"),
            "wall_time_s": float(self.wall_time_s),
            "train_samples_per_s": float(self.train_samples_per_s),
            "epoch_time_s": float(self.epoch_time_s),
            "n_train": int(self.n_train),
            "n_val": int(self.n_val),
            "steps_run": int(self.steps_run),
            "epochs_run": float(self.epochs_run),
            "stopped_early": bool(self.stopped_early),
            "stop_reason": self.stop_reason,
            "warm_start": bool(self.warm_start),
            "device": self.device,
            "train_config": dict(self.config),
        }


def resolve_device(device: str) -> torch.device:
    """'auto' -> CUDA when available, else CPU; an explicit unavailable CUDA raises ValueError."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device={device!r} requested but CUDA is not available")
    return torch.device(device)


def split_indices(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic (train_idx, val_idx), both sorted.  n_val = round(val_fraction * n), at least
    1 when val_fraction > 0, and at least one training sample is kept."""
    if n < 1:
        raise ValueError("need at least one sample")
    n_val = int(round(val_fraction * n)) if val_fraction > 0 else 0
    if val_fraction > 0:
        n_val = max(1, n_val)
    if n - n_val < 1:
        raise ValueError(
            f"val_fraction={val_fraction} leaves no training sample out of n={n} samples"
        )
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def plan_steps(config: TrainConfig, n_train: int) -> tuple[int, int]:
    """(total gradient steps, steps between evaluations) for ``n_train`` training trajectories."""
    per_epoch = math.ceil(n_train / config.batch_size)
    total = config.steps if config.steps > 0 else config.epochs * per_epoch
    every = config.eval_every if config.eval_every > 0 else per_epoch
    return int(total), int(max(1, every))


def learning_rate(config: TrainConfig, step: int, total: int, plateau_factor: float = 1.0) -> float:
    """Learning rate of gradient step ``step`` (0-based) of ``total``: linear warmup over
    ``warmup_steps``, then 'cosine' from ``lr`` to ``min_lr`` at the end of the budget, 'plateau'
    (``lr * plateau_factor``, never below ``min_lr``) or 'none' (constant ``lr``)."""
    lr, w = float(config.lr), int(config.warmup_steps)
    if w > 0 and step < w:
        return lr * (step + 1) / (w + 1)
    if config.lr_schedule == "cosine":
        span = max(1, total - w)
        frac = min(1.0, (step - w) / span)
        low = min(config.min_lr, lr)
        return low + (lr - low) * 0.5 * (1.0 + math.cos(math.pi * frac))
    if config.lr_schedule == "plateau":
        return max(lr * plateau_factor, min(config.min_lr, lr))
    return lr


def r_gamma_loss(
    Xn_hat: torch.Tensor, Tn_hat: torch.Tensor, Xn: torch.Tensor, Tn: torch.Tensor, gamma: float
) -> torch.Tensor:
    """R_gamma on normalised quantities: mean over samples/channels of (Xn_hat - Xn)^2 plus
    gamma^2 (Tn_hat - Tn)^2, averaged over the batch (the 'standardised' loss)."""
    per_task = ((Xn_hat - Xn) ** 2).mean(dim=(1, 2)) + gamma**2 * (Tn_hat - Tn) ** 2
    return per_task.mean()


def weighted_loss(
    X_hat: torch.Tensor, T_hat: torch.Tensor, X: torch.Tensor, T: torch.Tensor,
    w: torch.Tensor | Sequence[float], w_T: float, gamma: float,
    acceleration_weight: float = 0.0, w_acc: torch.Tensor | Sequence[float] | None = None,
) -> torch.Tensor:
    """The 'problem' loss in physical units: batch mean of
    ``(1/L_T) sum_t sum_c (w_c (X_hat - X))^2 + gamma^2 (w_T (T_hat - T))^2``, i.e. the guided
    penalty D (problems/solver.py) of X against the prediction, with lam = 0 (``w``: the effective
    weights, :func:`effective_channel_weights`). With ``acceleration_weight > 0``, plus
    ``acceleration_weight * (1/(L_T-1)) sum_t sum_c (w_acc_c (A_hat - A))^2`` over the velocity
    channels (:func:`finite_difference_acceleration`, each with its own T; ``w_acc`` [p/2]:
    :func:`acceleration_weights`)."""
    w = torch.as_tensor(w, dtype=X.dtype, device=X.device)
    per_task = ((w * (X_hat - X)) ** 2).sum(dim=2).mean(dim=1) + gamma**2 * (w_T * (T_hat - T)) ** 2
    if acceleration_weight > 0:
        if w_acc is None:
            raise ValueError("acceleration_weight > 0 needs w_acc (acceleration_weights)")
        wa = torch.as_tensor(w_acc, dtype=X.dtype, device=X.device)
        dA = finite_difference_acceleration(X_hat, T_hat) - finite_difference_acceleration(X, T)
        per_task = per_task + acceleration_weight * ((wa * dA) ** 2).sum(dim=2).mean(dim=1)
    return per_task.mean()


def effective_channel_weights(
    problem_weights: tuple[Sequence[float], float], training_config: TrainConfig | None = None
) -> tuple[np.ndarray, float]:
    """The loss' channel weights ``(w [p], w_T)`` from the problem's ``problem.channel_weights()``:
    the velocity half of w times ``training.velocity_weight`` (``TrainConfig.effective_channel_weights``,
    numpy only). The guided penalty stays the loss' norm when it uses scales ``1 / w``."""
    config = TrainConfig() if training_config is None else training_config
    return config.effective_channel_weights(problem_weights[0], problem_weights[1])


def acceleration_weights(problem_weights: tuple[Sequence[float], float] | Sequence[float], T_ref: float) -> np.ndarray:
    """Weights [p/2] of the acceleration term: ``T_ref * w_c`` over the velocity channels of the
    problem's (unweighted) ``w``: an acceleration error of ``s_c / T_ref`` costs 1."""
    w = problem_weights[0] if isinstance(problem_weights, tuple) else problem_weights
    w = np.asarray(w, dtype=np.float64).reshape(-1)
    if w.size % 2:
        raise ValueError(f"acceleration weights need the state [positions..., velocities...] (even p), got p={w.size}")
    if not (math.isfinite(T_ref) and T_ref > 0):
        raise ValueError(f"T_ref must be a positive duration, got {T_ref!r}")
    return float(T_ref) * w[w.size // 2:]


def finite_difference_acceleration(X: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """[B, L_T - 1, p/2]: ``(V_{t+1} - V_t) / (T / (L_T - 1))`` of the velocity half of X [B, L_T, p]."""
    L = X.shape[1]
    if L < 2 or X.shape[2] % 2:
        raise ValueError(f"need L_T >= 2 and an even p for accelerations, got X of shape {tuple(X.shape)}")
    V = X[:, :, X.shape[2] // 2:]
    dt = (T / (L - 1)).clamp_min(1e-12)
    return (V[:, 1:] - V[:, :-1]) / dt[:, None, None]


def _check_data(tau: Any, X: Any, T: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    tau = np.asarray(tau, dtype=np.float64)
    X = np.asarray(X, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64)
    if tau.ndim != 2:
        raise ValueError(f"tau must have shape [n, m], got {tau.shape}")
    n = tau.shape[0]
    if X.ndim != 3 or X.shape[0] != n:
        raise ValueError(f"X must have shape [{n}, L_T, p], got {X.shape}")
    if T.shape != (n,):
        raise ValueError(f"T must have shape [{n}], got {T.shape}")
    for name, a in (("tau", tau), ("X", X), ("T", T)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains non-finite values")
    return tau, X, T


def _state_copy(net: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


def train(
    tau: np.ndarray,
    X: np.ndarray,
    T: np.ndarray,
    config: TrainConfig | None = None,
    net_config: NetworkConfig | None = None,
    init_state: Mapping[str, torch.Tensor] | None = None,
    progress: Callable[[dict[str, Any]], None] | None = None,
    error_channels: Sequence[int] | None = None,
    channel_weights: tuple[Sequence[float], float] | None = None,
    validation: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> TrainResult:
    """Fit a TrajectoryNet on tau [n, m] -> (X [n, L_T, p], T [n]).

    ``init_state``: a ``state_dict`` of a TrajectoryNet with the same (m, p, L_T, net_config) to
    warm-start from (its normalisation is kept, see the module docstring).  ``progress`` is called
    after every evaluation but the initial one with that evaluation's history entry (it has
    ``steps_total``).  ``error_channels``: state indices of the error metric (the bundle's
    ``error_indices``); the metric is recorded and, with ``select == 'metric'``, selects the model.
    ``channel_weights``: ``(w [p], w_T)`` of the 'problem' loss (``problem.channel_weights()``);
    without them, or with ``loss: 'standardised'``, the standardised loss is used; the velocity
    and acceleration weights of the config apply to either (module docstring).
    ``validation``: ``(tau_v, X_v, T_v)`` of separate validation tasks: every task of (tau, X, T)
    is then fitted (``val_fraction`` is not used) and the validation loss and metric, hence model
    selection, are computed on the given set (e.g. original optima of held-out validation tasks,
    whereas full GTL fits X + Lambda).
    """
    config = TrainConfig() if config is None else config
    net_config = NetworkConfig() if net_config is None else net_config
    tau, X, T = _check_data(tau, X, T)
    n, m = tau.shape
    L_T, p = X.shape[1:]
    n_given_val = 0
    if validation is not None:
        if len(validation) != 3:
            raise ValueError("validation must be (tau_v, X_v, T_v)")
        tau_v, X_v, T_v = _check_data(*validation)
        if tau_v.shape[1] != m or X_v.shape[1:] != (L_T, p) or len(tau_v) < 1:
            raise ValueError(f"validation must hold >= 1 task of shapes [n, {m}], [n, {L_T}, {p}], [n], "
                             f"got {tau_v.shape}, {X_v.shape}, {T_v.shape}")
        n_given_val = len(tau_v)
        tau, X, T = np.concatenate([tau, tau_v]), np.concatenate([X, X_v]), np.concatenate([T, T_v])
    use_velocity = config.velocity_weight != 1.0 or config.acceleration_weight > 0
    if use_velocity and p % 2:
        raise ValueError(f"training.velocity_weight / acceleration_weight need the state [positions..., "
                         f"velocities...] (an even p), got p={p}")
    if config.acceleration_weight > 0 and L_T < 2:
        raise ValueError(f"training.acceleration_weight needs L_T >= 2 samples, got L_T={L_T}")
    ch = None
    if error_channels is not None:
        ch = [int(c) for c in error_channels]
        if not ch or any(c < -p or c >= p for c in ch):
            raise ValueError(f"error_channels {ch} out of range for p={p}")
    w_np, wT_np, loss_name = None, None, "standardised"
    if channel_weights is not None:
        w_np = np.asarray(channel_weights[0], dtype=np.float64).reshape(-1)
        wT_np = float(channel_weights[1])
        if w_np.shape != (p,) or not np.all(np.isfinite(w_np)) or not math.isfinite(wT_np):
            raise ValueError(f"channel_weights must be ([{p}] finite weights, finite w_T)")
        if config.loss == "problem":
            loss_name = "problem"
    t_start = time.perf_counter()

    prev_threads = torch.get_num_threads()
    if config.num_threads > 0:
        torch.set_num_threads(config.num_threads)
    try:
        device = resolve_device(config.device)
        if n_given_val:
            train_idx, val_idx = np.arange(n), np.arange(n, n + n_given_val)
        else:
            train_idx, val_idx = split_indices(n, config.val_fraction, config.seed)
        n_tr, n_va = len(train_idx), len(val_idx)
        total_steps, eval_every = plan_steps(config, n_tr)
        bs = min(config.batch_size, n_tr)

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            net = TrajectoryNet(m, p, L_T, net_config)
        warm = init_state is not None
        if warm:
            state = init_state.state_dict() if isinstance(init_state, torch.nn.Module) else init_state
            try:
                net.load_state_dict(dict(state), strict=True)
            except RuntimeError as exc:
                raise ValueError(
                    f"init_state does not match TrajectoryNet(m={m}, p={p}, L_T={L_T}, "
                    f"{net_config}): {exc}"
                ) from exc
        if not bool(net.norm_fitted):
            net.fit_normalisation(tau[train_idx], X[train_idx], T[train_idx])
        net.to(device)

        def to_dev(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(a, dtype=torch.float32).to(device)

        # Everything lives on the device, normalised once; batches are index tensors.
        with torch.no_grad():
            tau_n = net.normalise_tau(to_dev(tau))
            Xn, Tn = net.normalise_targets(to_dev(X), to_dev(T))
        tr = torch.as_tensor(train_idx, device=device)
        va = torch.as_tensor(val_idx, device=device)
        data_tr = (tau_n[tr], Xn[tr], Tn[tr])
        data_va = (tau_n[va], Xn[va], Tn[va])
        # The train-side metric: a fixed, seeded subset of the training split.
        sub = np.sort(np.random.default_rng(config.seed + 1).permutation(n_tr)[:TRAIN_EVAL_MAX])
        sub_t = torch.as_tensor(sub, device=device)
        data_tr_eval = tuple(d[sub_t] for d in data_tr)
        gamma = float(config.gamma)
        # Loss on normalised outputs with effective weights: w_c (X_hat - X) = w_c std_c (Xn_hat - Xn).
        x_std, t_std = net.x_std.to(torch.float32), net.t_std.to(torch.float32)
        # Physical-unit weights of the loss (velocity half scaled by velocity_weight), then the
        # acceleration weights T_ref / s_c of the velocity channels (module docstring).
        # In normalised units: w_c (X_hat - X) = w_c std_c (Xn_hat - Xn).
        if loss_name == "problem":
            w_eff = torch.as_tensor(config.effective_channel_weights(w_np, wT_np)[0], dtype=torch.float32,
                                    device=device) * x_std
            s_vel = 1.0 / w_np[p // 2:] if p % 2 == 0 else None
            wT_eff = float(wT_np) * t_std
        else:  # physical weights 1 / (sqrt(p) std_c): 1 / sqrt(p) in normalised units
            w_eff = torch.as_tensor(config.effective_channel_weights(np.full(p, 1.0 / math.sqrt(p)), 1.0)[0],
                                    dtype=torch.float32, device=device)
            s_vel = (math.sqrt(p) * net.x_std.detach().cpu().numpy().astype(np.float64)[p // 2:]
                     if p % 2 == 0 else None)
            wT_eff = torch.ones_like(t_std)
        w_eff2, wT_eff2 = w_eff**2, (wT_eff**2 * gamma**2)
        ch_t = None if ch is None else torch.as_tensor(ch, device=device)
        ch_std = None if ch is None else x_std[ch_t]
        acc_w = float(config.acceleration_weight)
        T_ref = float(np.median(T[train_idx])) if acc_w > 0 else None
        if acc_w > 0:
            if not T_ref > 0:
                raise ValueError(f"training.acceleration_weight needs positive durations, median T = {T_ref}")
            hv = p // 2
            # A_phys = x_std_v * (diff of normalised V) / dt: fold x_std_v into the weights.
            wa_eff2 = (torch.as_tensor(T_ref / s_vel, dtype=torch.float32, device=device) * x_std[hv:]) ** 2
            t_mean32 = net.t_mean.to(torch.float32)
            inv_span = float(L_T - 1)

        def loss_fn(Xh, Th, Xt, Tt) -> torch.Tensor:
            per_task = (((Xh - Xt) ** 2) * w_eff2).sum(dim=2).mean(dim=1) + wT_eff2 * (Th - Tt) ** 2
            if acc_w > 0:
                T_hat = net.duration_for_derivative(Th * t_std + t_mean32)  # physical, floored
                T_tgt = (Tt * t_std + t_mean32).clamp_min(1e-12)
                a_hat = (Xh[:, 1:, hv:] - Xh[:, :-1, hv:]) * (inv_span / T_hat)[:, None, None]
                a_tgt = (Xt[:, 1:, hv:] - Xt[:, :-1, hv:]) * (inv_span / T_tgt)[:, None, None]
                per_task = per_task + acc_w * (((a_hat - a_tgt) ** 2) * wa_eff2).sum(dim=2).mean(dim=1)
            return per_task.mean()

        @torch.no_grad()
        def evaluate(data: tuple[torch.Tensor, ...]) -> tuple[float | None, np.ndarray | None]:
            k = data[0].shape[0]
            if k == 0:
                return None, None
            was = net.training
            net.eval()
            total = torch.zeros((), device=device)
            errs = []
            for i in range(0, k, _EVAL_CHUNK):
                a, b, c = (d[i : i + _EVAL_CHUNK] for d in data)
                Xh, Th = net.forward_normalised(a)
                total += loss_fn(Xh, Th, b, c) * a.shape[0]
                if ch_t is not None:
                    e = ((Xh[:, :, ch_t] - b[:, :, ch_t]).abs() * ch_std).amax(dim=(1, 2))
                    errs.append(e)
            if was:
                net.train()
            err = torch.cat(errs).cpu().numpy().astype(np.float64) if errs else None
            return float(total) / k, err

        opt = torch.optim.Adam(net.parameters(), lr=learning_rate(config, 0, total_steps),
                               weight_decay=config.weight_decay)
        has_val = n_va > 0
        use_metric = config.select == "metric" and ch is not None
        selected_by = "metric" if use_metric else "loss"
        sel_stat = config.select_statistic
        history: list[dict[str, Any]] = []
        train_time = 0.0

        def record(step: int, train_loss: float | None, lr: float, t_steps: float) -> dict[str, Any]:
            t0 = time.perf_counter()
            tl, te = evaluate(data_tr_eval)
            vl, ve = evaluate(data_va)
            entry: dict[str, Any] = {
                "step": int(step), "epoch": step * bs / n_tr, "steps_total": int(total_steps),
                "train_loss": train_loss if train_loss is not None else tl,
                "train_eval_loss": tl, "val_loss": vl, "lr": float(lr),
            }
            for split, e in (("train", te), ("val", ve)):
                entry[f"{split}_metric_median"] = None if e is None else float(np.median(e))
                entry[f"{split}_metric_mean"] = None if e is None else float(np.mean(e))
                entry[f"{split}_metric_p90"] = None if e is None else float(np.percentile(e, 90))
            entry["steps_time_s"] = t_steps
            entry["eval_time_s"] = time.perf_counter() - t0
            entry["elapsed_s"] = time.perf_counter() - t_start
            history.append(entry)
            return entry

        def monitor_of(entry: dict[str, Any]) -> float:
            split = "val" if has_val else "train"
            if use_metric:
                v = entry[f"{split}_metric_{sel_stat}"]
            else:
                v = entry["val_loss"] if has_val else entry["train_loss"]
            return math.inf if v is None or not math.isfinite(v) else float(v)

        first = record(0, None, learning_rate(config, 0, total_steps), 0.0)
        best = monitor_of(first)
        best_entry, best_state = first, _state_copy(net)
        stop_reason, step = "budget", 0
        since_best_lr, since_best, plateau_factor, lr_best = 0, 0, 1.0, best
        gen = torch.Generator().manual_seed(config.seed)
        order = torch.randperm(n_tr, generator=gen).to(device)
        pos = 0
        net.train()
        run_loss = torch.zeros((), device=device)
        run_n = 0
        t_steps = 0.0
        t0 = time.perf_counter()
        while step < total_steps:
            if pos + bs > order.shape[0]:  # next permutation (a batch may straddle two)
                order = torch.cat([order[pos:], torch.randperm(n_tr, generator=gen).to(device)])
                pos = 0
            idx = order[pos : pos + bs]
            pos += bs
            lr = learning_rate(config, step, total_steps, plateau_factor)
            for g in opt.param_groups:
                g["lr"] = lr
            Xh, Th = net.forward_normalised(data_tr[0][idx])
            loss = loss_fn(Xh, Th, data_tr[1][idx], data_tr[2][idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            run_loss += loss.detach()  # no host sync per step
            run_n += 1
            step += 1
            if step % eval_every and step != total_steps:
                continue
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            dt = time.perf_counter() - t0
            train_time += dt
            t_steps += dt
            train_loss = float(run_loss) / max(1, run_n)
            run_loss.zero_()
            run_n = 0
            entry = record(step, train_loss, lr, t_steps)
            t_steps = 0.0
            if progress is not None:
                progress(entry)
            if not math.isfinite(train_loss) or (has_val and not math.isfinite(entry["val_loss"])):
                stop_reason = "non_finite_loss"
                break
            monitor = monitor_of(entry)
            if monitor < best - config.min_delta:
                best, best_entry, best_state, since_best = monitor, entry, _state_copy(net), 0
            else:
                since_best += 1
            if config.lr_schedule == "plateau":  # ReduceLROnPlateau's rule, on evaluations
                if monitor < lr_best:
                    lr_best, since_best_lr = monitor, 0
                else:
                    since_best_lr += 1
                    if since_best_lr > config.lr_patience:
                        plateau_factor *= config.lr_factor
                        since_best_lr = 0
            if config.patience > 0 and since_best >= config.patience:
                stop_reason = "patience"
                break
            t0 = time.perf_counter()

        net.load_state_dict(best_state)
        net.to("cpu").eval()
    finally:
        if config.num_threads > 0:
            torch.set_num_threads(prev_threads)

    split = "val" if has_val else "train"
    best_loss = best_entry["val_loss"] if has_val else best_entry["train_loss"]
    trained = step * bs
    return TrainResult(
        net=net,
        history=history,
        best_epoch=best_entry["epoch"],
        best_val_loss=float(best_loss),
        wall_time_s=time.perf_counter() - t_start,
        n_train=int(n_tr),
        n_val=int(n_va),
        epochs_run=step * bs / n_tr,
        stopped_early=stop_reason != "budget",
        stop_reason=stop_reason,
        warm_start=warm,
        device=str(device),
        config={**config.to_dict(), "loss_used": loss_name, "acceleration_T_ref": T_ref,
                "validation": "given" if n_given_val else "split"},
        best_step=int(best_entry["step"]),
        steps_run=int(step),
        selected_by=selected_by,
        best_val_metric=best_entry.get(f"{split}_metric_{sel_stat}") if has_val else None,
        best_train_metric=best_entry.get(f"train_metric_{sel_stat}"),
        train_samples_per_s=trained / train_time if train_time > 0 else 0.0,
        epoch_time_s=train_time * n_tr / trained if trained else 0.0,
    )


# ---------------------------------------------------------------------------------- checkpoints
def _to_plain(obj: Any, where: str) -> Any:
    """Recursively convert to what ``torch.load(weights_only=True)`` accepts: dict (str keys),
    list, str, int, float, bool, None and CPU tensors.  numpy scalars/arrays become Python
    numbers/lists, tuples become lists, paths become strings."""
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().clone()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise TypeError(f"{where}: dict keys must be str, got {k!r}")
            out[k] = _to_plain(v, f"{where}.{k}")
        return out
    if isinstance(obj, (list, tuple)):
        return [_to_plain(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    raise TypeError(f"{where}: cannot store {type(obj).__name__} in a weights_only checkpoint")


def save_checkpoint(path: str | os.PathLike, net: TrajectoryNet, extra: Mapping[str, Any] | None = None) -> Path:
    """Atomically write ``net`` (+ ``extra`` metadata) to ``path`` (temp file in the same folder,
    fsync, ``os.replace``).  The file holds only tensors and plain Python types, so it loads with
    ``torch.load(path, weights_only=True)``.  ``extra`` keys must not be one of
    ``format, format_version, m, p, L_T, net_config``."""
    extra = {} if extra is None else extra
    clash = sorted(set(extra) & set(_RESERVED_META))
    if clash:
        raise ValueError(f"extra uses reserved checkpoint key(s): {clash}")
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "m": int(net.m),
        "p": int(net.p),
        "L_T": int(net.L_T),
        "net_config": net.config.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
        "extra": _to_plain(dict(extra), "extra"),
    }
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def load_checkpoint(
    path: str | os.PathLike, map_location: Any = "cpu"
) -> tuple[TrajectoryNet, dict[str, Any]]:
    """Load a checkpoint written by :func:`save_checkpoint` with ``weights_only=True``.

    Returns ``(net, meta)``: ``net`` in eval mode (moved to ``map_location`` when it is a device
    string/``torch.device``), ``meta`` = the saved ``extra`` dict plus ``format``,
    ``format_version``, ``m``, ``p``, ``L_T`` and ``net_config`` (a dict).
    """
    try:
        with warnings.catch_warnings():  # a foreign pickle: the refusal below says all there is to say
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            payload = torch.load(path, map_location=map_location, weights_only=True)
    except (FileNotFoundError, IsADirectoryError):
        raise
    except pickle.UnpicklingError as exc:  # weights_only refuses anything but tensors and plain types
        raise CheckpointError(path, "not a checkpoint written by `gtl train`: it holds objects beyond tensors and "
                                    "plain types, and loading those could run code (refused)") from exc
    except Exception as exc:  # noqa: BLE001 - torch raises RuntimeError (not a zip), EOFError, KeyError...
        first = next((line.strip() for line in str(exc).splitlines() if line.strip()), "")
        raise CheckpointError(path, f"not a checkpoint written by `gtl train` ({type(exc).__name__}: "
                                    f"{first[:200]})") from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(path, f"not a {CHECKPOINT_FORMAT} checkpoint")
    version = payload.get("format_version")
    if not isinstance(version, int) or version > CHECKPOINT_VERSION:
        raise CheckpointError(path, f"unsupported checkpoint format_version {version!r}")
    cfg = NetworkConfig.from_dict(payload["net_config"])
    net = TrajectoryNet(payload["m"], payload["p"], payload["L_T"], cfg)
    net.load_state_dict(payload["state_dict"], strict=True)
    if isinstance(map_location, (str, torch.device)):
        net.to(map_location)
    net.eval()
    meta = dict(payload.get("extra") or {})
    meta.update({k: copy.deepcopy(payload[k]) for k in _RESERVED_META})
    return net, meta
