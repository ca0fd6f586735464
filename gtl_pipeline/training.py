"""Training of :class:`~gtl_pipeline.network.TrajectoryNet`: R_gamma loss, Adam, validation split,
early stopping, warm start and checkpoints.

Loss
----
``R_gamma = mean_i [ mean_{t,c} (Xn_hat - Xn)^2 + gamma^2 (Tn_hat - Tn)^2 ]`` where ``Xn``/``Tn``
are the targets normalised with the network's buffers (per-state-channel mean/std, T mean/std),
i.e. the paper's regression loss on the trajectory plus gamma^2 times the loss on the duration.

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

Epoch 0
-------
``history[0]`` (``epoch == 0``) holds the losses of the initial network (fresh or warm-started),
evaluated before any update; epochs ``1..`` are training epochs (``train_loss`` is the mean of the
mini-batch losses of that epoch, ``val_loss`` the full validation loss after it).  Early stopping
monitors ``val_loss`` (``train_loss`` when ``val_fraction == 0``) and always restores the best
state seen, which can be the initial one (``best_epoch == 0``).
"""

from __future__ import annotations

import copy
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch

from storage.atomic import atomic_path

from .config import NetworkConfig, TrainConfig
from .network import TrajectoryNet

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "TrainConfig",
    "TrainResult",
    "load_checkpoint",
    "r_gamma_loss",
    "resolve_device",
    "save_checkpoint",
    "split_indices",
    "train",
]

CHECKPOINT_FORMAT = "gtl-trajectory-net"
CHECKPOINT_VERSION = 1
_RESERVED_META = ("format", "format_version", "m", "p", "L_T", "net_config")


@dataclass
class TrainResult:
    net: TrajectoryNet  # best weights, on CPU, eval mode
    history: list[dict[str, Any]]
    best_epoch: int
    best_val_loss: float  # best monitored loss (the train loss when there is no validation set)
    wall_time_s: float
    n_train: int
    n_val: int
    epochs_run: int = 0
    stopped_early: bool = False
    stop_reason: str = "max_epochs"  # 'max_epochs' | 'patience' | 'non_finite_loss'
    warm_start: bool = False
    device: str = "cpu"
    config: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """Plain-Python summary (JSON- and checkpoint-friendly), without the net and history."""
        first = self.history[0] if self.history else {}
        return {
            "best_epoch": int(self.best_epoch),
            "best_val_loss": float(self.best_val_loss),
            "initial_train_loss": first.get("train_loss"),
            "initial_val_loss": first.get("val_loss"),
            "wall_time_s": float(self.wall_time_s),
            "n_train": int(self.n_train),
            "n_val": int(self.n_val),
            "epochs_run": int(self.epochs_run),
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


def r_gamma_loss(
    Xn_hat: torch.Tensor, Tn_hat: torch.Tensor, Xn: torch.Tensor, Tn: torch.Tensor, gamma: float
) -> torch.Tensor:
    """R_gamma on normalised quantities: mean over samples/channels of (Xn_hat - Xn)^2 plus
    gamma^2 (Tn_hat - Tn)^2, averaged over the batch."""
    per_task = ((Xn_hat - Xn) ** 2).mean(dim=(1, 2)) + gamma**2 * (Tn_hat - Tn) ** 2
    return per_task.mean()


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
) -> TrainResult:
    """Fit a TrajectoryNet on tau [n, m] -> (X [n, L_T, p], T [n]).

    ``init_state``: a ``state_dict`` of a TrajectoryNet with the same (m, p, L_T, net_config) to
    warm-start from (its normalisation is kept, see the module docstring).  ``progress`` is called
    after every training epoch (not epoch 0) with that epoch's history entry.
    """
    config = TrainConfig() if config is None else config
    net_config = NetworkConfig() if net_config is None else net_config
    tau, X, T = _check_data(tau, X, T)
    n, m = tau.shape
    L_T, p = X.shape[1:]
    t_start = time.perf_counter()

    prev_threads = torch.get_num_threads()
    if config.num_threads > 0:
        torch.set_num_threads(config.num_threads)
    try:
        device = resolve_device(config.device)
        train_idx, val_idx = split_indices(n, config.val_fraction, config.seed)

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

        with torch.no_grad():
            tau_n = net.normalise_tau(to_dev(tau))
            Xn, Tn = net.normalise_targets(to_dev(X), to_dev(T))
        tr = torch.as_tensor(train_idx, device=device)
        va = torch.as_tensor(val_idx, device=device)
        data_tr = (tau_n[tr], Xn[tr], Tn[tr])
        data_va = (tau_n[va], Xn[va], Tn[va])
        gamma = float(config.gamma)

        @torch.no_grad()
        def evaluate(data: tuple[torch.Tensor, ...]) -> float | None:
            k = data[0].shape[0]
            if k == 0:
                return None
            net.eval()
            total = 0.0
            for i in range(0, k, 1024):
                a, b, c = (d[i : i + 1024] for d in data)
                Xh, Th = net.forward_normalised(a)
                total += float(r_gamma_loss(Xh, Th, b, c, gamma)) * a.shape[0]
            return total / k

        opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        sched = None
        if config.lr_schedule == "plateau":
            sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
                opt, factor=config.lr_factor, patience=config.lr_patience, min_lr=config.min_lr
            )

        has_val = len(val_idx) > 0
        t0 = time.perf_counter()
        tl0, vl0 = evaluate(data_tr), evaluate(data_va)
        history: list[dict[str, Any]] = [
            {"epoch": 0, "train_loss": tl0, "val_loss": vl0, "lr": config.lr,
             "time_s": time.perf_counter() - t0}
        ]
        best = vl0 if has_val else tl0
        best_epoch, best_state = 0, _state_copy(net)
        stop_reason, epochs_run = "max_epochs", 0
        gen = torch.Generator().manual_seed(config.seed)
        n_tr = len(train_idx)

        for epoch in range(1, config.epochs + 1):
            t0 = time.perf_counter()
            net.train()
            order = torch.randperm(n_tr, generator=gen).to(device)
            total = 0.0
            for i in range(0, n_tr, config.batch_size):
                idx = order[i : i + config.batch_size]
                Xh, Th = net.forward_normalised(data_tr[0][idx])
                loss = r_gamma_loss(Xh, Th, data_tr[1][idx], data_tr[2][idx], gamma)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total += float(loss.detach()) * idx.shape[0]
            train_loss = total / n_tr
            val_loss = evaluate(data_va)
            epochs_run = epoch
            monitor = val_loss if has_val else train_loss
            entry = {"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss,
                     "lr": opt.param_groups[0]["lr"], "time_s": time.perf_counter() - t0}
            history.append(entry)
            if progress is not None:
                progress(entry)
            if not math.isfinite(monitor) or not math.isfinite(train_loss):
                stop_reason = "non_finite_loss"
                break
            if monitor < best - config.min_delta:
                best, best_epoch, best_state = monitor, epoch, _state_copy(net)
            if sched is not None:
                sched.step(monitor)
            if epoch - best_epoch >= config.patience:
                stop_reason = "patience"
                break

        net.load_state_dict(best_state)
        net.to("cpu").eval()
    finally:
        if config.num_threads > 0:
            torch.set_num_threads(prev_threads)

    return TrainResult(
        net=net,
        history=history,
        best_epoch=best_epoch,
        best_val_loss=float(best),
        wall_time_s=time.perf_counter() - t_start,
        n_train=int(len(train_idx)),
        n_val=int(len(val_idx)),
        epochs_run=epochs_run,
        stopped_early=stop_reason != "max_epochs",
        stop_reason=stop_reason,
        warm_start=warm,
        device=str(device),
        config=config.to_dict(),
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
    payload = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    version = payload.get("format_version")
    if not isinstance(version, int) or version > CHECKPOINT_VERSION:
        raise ValueError(f"{path}: unsupported checkpoint format_version {version!r}")
    cfg = NetworkConfig.from_dict(payload["net_config"])
    net = TrajectoryNet(payload["m"], payload["p"], payload["L_T"], cfg)
    net.load_state_dict(payload["state_dict"], strict=True)
    if isinstance(map_location, (str, torch.device)):
        net.to(map_location)
    net.eval()
    meta = dict(payload.get("extra") or {})
    meta.update({k: copy.deepcopy(payload[k]) for k in _RESERVED_META})
    return net, meta
