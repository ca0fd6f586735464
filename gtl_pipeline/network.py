"""TrajectoryNet: the trajectory generator of Duburcq et al. (2019).

Architecture (the paper's, Fig. 3):

1. A feed-forward part maps the task ``tau`` (m inputs) through ``N_h`` hidden layers of size
   ``L_h`` (each ``Linear`` + activation) and one projection layer (``Linear`` + activation) to
   ``N_ch * L0`` low-dimensional features, reshaped to ``N_ch`` channels of length ``L0``, where
   ``N_ch = p * 2**(N_up - 2)`` and ``L0 = ceil(L_T / 2**N_up)``.
2. A decoder of ``N_up`` steps, each ``x2 upsampling -> Conv1d(kernel N_k, 'same' padding) ->
   activation``.  The channel count halves at every step but never goes below ``p``; the last step
   outputs exactly ``p`` channels and has no activation.  No transposed convolution is used.
3. The result, of length ``L0 * 2**N_up >= L_T``, is cropped to its first ``L_T`` samples.
4. A separate linear head predicts the duration ``T`` from the last hidden features.

Design choices
--------------
* Upsampling uses ``nn.Upsample(mode='linear', align_corners=False)``: the targets are smooth
  trajectories, and linear interpolation hands each convolution a smooth signal, whereas
  ``'nearest'`` produces a staircase of period ``2**k`` that the convolutions then have to undo
  (it shows up as small ripples in the prediction).  On a synthetic 24-channel, L_T = 200 map
  (paper-sized net, 60 epochs) both reached the same validation loss (2.4e-2 vs 2.2e-2), but the
  mean |second difference| of the 'nearest' predictions was 10x that of 'linear' (0.038 vs
  0.0036; the true trajectories: 0.0011).  ``'nearest'`` stays selectable for ablations.
* The default activation is ELU: smooth like tanh (so the generated trajectories are smooth), but
  it does not saturate, and unlike ReLU it has no dead units and no kinks.  On the same synthetic
  map after 100 epochs: validation loss 1.3e-2 (elu), 1.7e-2 (tanh), 3.1e-2 (relu), one seed.
* Normalisation lives in registered buffers (``tau_mean/std`` [m], ``x_mean/std`` [p] per state
  channel over all samples and time steps, ``t_mean/std`` [1], plus a ``norm_fitted`` flag), so a
  ``state_dict`` carries everything needed to predict in physical units.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping

import numpy as np
import torch
from torch import nn

from gtl_pipeline.checks import check_int as _check_int
from gtl_pipeline.config import ACTIVATION_NAMES, UPSAMPLE_MODES, NetworkConfig

__all__ = ["ACTIVATIONS", "UPSAMPLE_MODES", "NetworkConfig", "TrajectoryNet"]

ACTIVATIONS: dict[str, type[nn.Module]] = {
    "elu": nn.ELU,
    "tanh": nn.Tanh,
    "relu": nn.ReLU,
    "gelu": nn.GELU,
    "silu": nn.SiLU,
    "softsign": nn.Softsign,
}
assert tuple(ACTIVATIONS) == ACTIVATION_NAMES, "config.ACTIVATION_NAMES must list network.ACTIVATIONS"

# Standard deviations below this are treated as 1 (a constant channel is only shifted).
_STD_FLOOR = 1e-8


def decoder_channels(p: int, n_up: int) -> list[int]:
    """Channel counts [N_ch, c_1, ..., c_{N_up} = p] of the decoder."""
    n_ch = max(p, p * 2 ** (n_up - 2)) if n_up >= 2 else p
    chans = [n_ch]
    for i in range(1, n_up + 1):
        chans.append(max(p, n_ch // 2**i))
    chans[-1] = p
    return chans


def _as_tensor(a: Any) -> torch.Tensor:
    if isinstance(a, torch.Tensor):
        return a.detach().to(torch.float64)
    return torch.as_tensor(np.asarray(a, dtype=np.float64))


class TrajectoryNet(nn.Module):
    """tau [B, m] (physical units) -> (X_hat [B, L_T, p], T_hat [B]) (physical units)."""

    def __init__(self, m: int, p: int, L_T: int, config: NetworkConfig | None = None) -> None:
        super().__init__()
        _check_int("m", m, 1, 1_000_000)
        _check_int("p", p, 1, 1_000_000)
        _check_int("L_T", L_T, 1, 10_000_000)
        config = NetworkConfig() if config is None else config
        if not isinstance(config, NetworkConfig):
            raise TypeError(f"config must be a NetworkConfig, got {type(config).__name__}")
        self.m, self.p, self.L_T, self.config = int(m), int(p), int(L_T), config
        act = ACTIVATIONS[config.activation]

        chans = decoder_channels(self.p, config.n_up)
        self.n_channels = chans[0]  # N_ch
        self.L0 = math.ceil(self.L_T / 2**config.n_up)
        self.L_up = self.L0 * 2**config.n_up  # length before cropping
        # Padding distorts the first and last few decoded samples; a centred crop leaves them outside
        # the trajectory. Measured on the swing-up (1000 tasks): the error at t = 0 was most of the
        # norm-inf error with zero padding and a start crop (median 0.24 rad at t = 0).
        self.crop_start = (self.L_up - self.L_T) // 2 if config.crop == "center" else 0

        layers: list[nn.Module] = []
        width = self.m
        for _ in range(config.n_hidden_layers):
            layers += [nn.Linear(width, config.hidden_size), act()]
            width = config.hidden_size
        self.hidden = nn.Sequential(*layers)
        self.project = nn.Sequential(nn.Linear(width, self.n_channels * self.L0), act())
        self.t_head = nn.Linear(width, 1)

        blocks: list[nn.Module] = []
        for i in range(config.n_up):
            last = i == config.n_up - 1
            step: list[nn.Module] = [
                nn.Upsample(
                    scale_factor=2,
                    mode=config.upsample_mode,
                    **({"align_corners": False} if config.upsample_mode == "linear" else {}),
                ),
                nn.Conv1d(chans[i], chans[i + 1], config.kernel_size, padding="same",
                          padding_mode=config.padding_mode),
            ]
            if not last:
                step.append(act())
            blocks.append(nn.Sequential(*step))
        self.decoder = nn.Sequential(*blocks)

        self.register_buffer("tau_mean", torch.zeros(self.m))
        self.register_buffer("tau_std", torch.ones(self.m))
        self.register_buffer("x_mean", torch.zeros(self.p))
        self.register_buffer("x_std", torch.ones(self.p))
        self.register_buffer("t_mean", torch.zeros(1))
        self.register_buffer("t_std", torch.ones(1))
        self.register_buffer("norm_fitted", torch.zeros((), dtype=torch.bool))

    # ------------------------------------------------------------------ normalisation
    @torch.no_grad()
    def fit_normalisation(self, tau: Any, X: Any, T: Any | None = None) -> None:
        """Set the normalisation buffers from data: tau [n, m], X [n, L_T, p], T [n] (optional)."""
        tau_t, X_t = _as_tensor(tau), _as_tensor(X)
        if tau_t.ndim != 2 or tau_t.shape[1] != self.m:
            raise ValueError(f"tau must have shape [n, {self.m}], got {tuple(tau_t.shape)}")
        if X_t.ndim != 3 or X_t.shape[1:] != (self.L_T, self.p):
            raise ValueError(
                f"X must have shape [n, {self.L_T}, {self.p}], got {tuple(X_t.shape)}"
            )

        def stats(a: torch.Tensor, dim) -> tuple[torch.Tensor, torch.Tensor]:
            mean = a.mean(dim=dim)
            std = a.std(dim=dim, unbiased=False) if a.numel() > 1 else torch.ones_like(mean)
            std = torch.where(std > _STD_FLOOR, std, torch.ones_like(std))
            return mean, std

        mean, std = stats(tau_t, 0)
        self.tau_mean.copy_(mean)
        self.tau_std.copy_(std)
        mean, std = stats(X_t.reshape(-1, self.p), 0)
        self.x_mean.copy_(mean)
        self.x_std.copy_(std)
        if T is not None:
            T_t = _as_tensor(T).reshape(-1)
            if T_t.shape[0] != tau_t.shape[0]:
                raise ValueError(f"T must have shape [{tau_t.shape[0]}], got {tuple(T_t.shape)}")
            mean, std = stats(T_t, 0)
            self.t_mean.copy_(mean.reshape(1))
            self.t_std.copy_(std.reshape(1))
        self.norm_fitted.fill_(True)

    def normalise_tau(self, tau: torch.Tensor) -> torch.Tensor:
        return (tau - self.tau_mean) / self.tau_std

    def normalise_targets(
        self, X: torch.Tensor, T: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return (X - self.x_mean) / self.x_std, (T - self.t_mean) / self.t_std

    def denormalise_outputs(
        self, Xn: torch.Tensor, Tn: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return Xn * self.x_std + self.x_mean, Tn * self.t_std + self.t_mean

    # ------------------------------------------------------------------ forward
    def features(self, tau_n: torch.Tensor) -> torch.Tensor:
        """Decoder input [B, N_ch, L0] for normalised tasks."""
        h = self.hidden(tau_n)
        return self.project(h).view(-1, self.n_channels, self.L0)

    def forward_normalised(self, tau_n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised tau [B, m] -> normalised (X [B, L_T, p], T [B]); what the loss sees."""
        h = self.hidden(tau_n)
        z = self.project(h).view(-1, self.n_channels, self.L0)
        x = self.decoder(z)[:, :, self.crop_start: self.crop_start + self.L_T]  # [B, p, L_up] -> [B, p, L_T]
        return x.transpose(1, 2), self.t_head(h).squeeze(-1)

    def forward(self, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Physical tau [B, m] -> physical (X_hat [B, L_T, p], T_hat [B])."""
        Xn, Tn = self.forward_normalised(self.normalise_tau(tau))
        return self.denormalise_outputs(Xn, Tn)

    def predict(self, tau: np.ndarray, batch_size: int = 256) -> tuple[np.ndarray, np.ndarray]:
        """numpy tau [n, m] (or [m]) -> (X [n, L_T, p], T [n]) float64 numpy, eval mode, no grad."""
        tau_np = np.asarray(tau, dtype=np.float64)
        if tau_np.ndim == 1:
            tau_np = tau_np[None, :]
        if tau_np.ndim != 2 or tau_np.shape[1] != self.m:
            raise ValueError(f"tau must have shape [n, {self.m}], got {tau_np.shape}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        n = tau_np.shape[0]
        if n == 0:
            return np.zeros((0, self.L_T, self.p)), np.zeros((0,))
        param = self.tau_mean  # buffers follow .to(device/dtype) like the weights
        was_training = self.training
        if was_training:  # eval() walks every submodule (~60 us): only when needed
            self.eval()
        X_out = np.empty((n, self.L_T, self.p), dtype=np.float64)
        T_out = np.empty((n,), dtype=np.float64)
        try:
            with torch.inference_mode():
                for i in range(0, n, batch_size):
                    chunk = torch.from_numpy(tau_np[i : i + batch_size]).to(
                        device=param.device, dtype=param.dtype
                    )
                    X, T = self(chunk)
                    X_out[i : i + batch_size] = X.cpu().numpy()
                    T_out[i : i + batch_size] = T.cpu().numpy()
        finally:
            if was_training:
                self.train()
        return X_out, T_out

    @property
    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def extra_repr(self) -> str:
        return (
            f"m={self.m}, p={self.p}, L_T={self.L_T}, N_ch={self.n_channels}, L0={self.L0}, "
            f"L_up={self.L_up}"
        )
