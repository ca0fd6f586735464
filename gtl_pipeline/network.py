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

Heads (``NetworkConfig.head``)
------------------------------
``'deconv'`` (default) is the paper's decoder above: p free output channels, so the predicted
velocities are not the derivative of the predicted positions.

``'spline'``: a trajectory by construction.  The state layout is ``[positions..., velocities...]``
(``p = 2 n`` with ``n`` generalised positions; ``problem.position_names`` are the first half of
``state_names`` and the second half are their time derivatives, in the same order).  The head only
accepts an even p and *assumes* that layout: it cannot check it.  From the last hidden features a
linear layer predicts, per position channel c, the ``N + 3`` coefficients ``a_c`` of a uniform
cubic B-spline with ``N = spline_intervals`` intervals over normalised time ``s = t / T`` in
[0, 1] (knots ``j / N``), and the duration head predicts T as before.  The L_T samples (at
``s_i = i / (L_T - 1)``, the problem's sample grid) come from fixed linear maps (non-trainable
buffers ``spline_basis`` = B [L_T, N+3] and ``spline_basis_ds`` = B' = dB/ds, rebuilt from
(L_T, N) at construction, not stored in the state_dict)::

    q_c(s_i) = x_mean_c + x_std_c (B a_c)_i              (positions, physical units)
    v_c(s_i) = x_std_c (B' a_c)_i / T                    (velocities = dq_c/dt, physical units)

The coefficients are predicted in standardised position units (the B-spline basis sums to 1, so
``x_mean_c + x_std_c a_c`` are the physical coefficients, :meth:`TrajectoryNet.spline_coefficients`);
positions are un-standardised *before* differentiating and the velocity is divided by the predicted
duration in physical units, so ``v = dq/dt`` holds exactly in physical units.  The velocity
channels' own buffers ``x_mean/x_std`` are only used to express that velocity in the normalised
units the loss sees (``forward_normalised``); they never change it.  In the division T is floored at
1% of the training data's mean duration (``|t_mean|``; 0.01 before the normalisation is fitted):
far below any duration of the data, so the identity holds for every sensible prediction.

Why a cubic B-spline on the problem's knot grid: the walking problem's linear-acceleration
collocation on N intervals makes the accelerations piecewise linear and continuous, the velocities
piecewise quadratic and q a C2 piecewise cubic on the uniform knot grid (uniform in s, since the
knots are uniform in time for a given T).  That space has dimension N + 3 and is exactly the span
of the uniform cubic B-splines with N intervals, so the spline head with ``spline_intervals`` = the
problem's ``knots`` outputs the problem's own interpolant (and only such trajectories).  The
trapezoidal scheme (q piecewise quadratic, C1) is not inside that span; there the head is a smooth
approximation.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping

import numpy as np
import torch
from torch import nn

from gtl_pipeline.checks import check_int as _check_int
from gtl_pipeline.config import ACTIVATION_NAMES, NETWORK_HEADS, UPSAMPLE_MODES, NetworkConfig

__all__ = ["ACTIVATIONS", "NETWORK_HEADS", "UPSAMPLE_MODES", "NetworkConfig", "TrajectoryNet", "bspline_basis"]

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
# Spline head: T is floored at this fraction of |t_mean| where the velocity divides by it.
_T_FLOOR_FRACTION = 0.01


def bspline_basis(s: Any, n_intervals: int, derivative: int = 0) -> np.ndarray:
    """Uniform cubic B-spline basis on [0, 1] with ``n_intervals`` (N) equal intervals.

    Returns the [len(s), N + 3] matrix of the basis functions (``derivative`` 0), or of their first
    or second derivatives with respect to s (1, 2), at the points ``s`` (clipped to [0, 1]).  Basis
    function j (0 <= j <= N + 2) is the cardinal cubic B-spline on the knots (j - 3) / N ... (j + 1) / N,
    so on interval k (``k / N <= s < (k + 1) / N``, the last one closed) the non-zero functions are
    j = k .. k + 3.  The functions sum to 1 at every s (partition of unity)."""
    _check_int("n_intervals", n_intervals, 1, 100_000)
    if derivative not in (0, 1, 2):
        raise ValueError(f"derivative must be 0, 1 or 2, got {derivative!r}")
    n = int(n_intervals)
    s = np.clip(np.asarray(s, dtype=np.float64).reshape(-1), 0.0, 1.0)
    x = s * n
    k = np.minimum(np.floor(x).astype(np.int64), n - 1)
    u = x - k
    if derivative == 0:
        w = [(1 - u) ** 3 / 6, (3 * u**3 - 6 * u**2 + 4) / 6, (-3 * u**3 + 3 * u**2 + 3 * u + 1) / 6, u**3 / 6]
    elif derivative == 1:
        w = [-((1 - u) ** 2) / 2, (3 * u**2 - 4 * u) / 2, (-3 * u**2 + 2 * u + 1) / 2, u**2 / 2]
    else:
        w = [1 - u, 3 * u - 2, 1 - 3 * u, u]
    B = np.zeros((s.size, n + 3))
    rows = np.arange(s.size)
    for j, wj in enumerate(w):
        B[rows, k + j] = wj * float(n) ** derivative
    return B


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
    """tau [B, m] (physical units) -> (X_hat [B, L_T, p], T_hat [B]) (physical units), either head."""

    def __init__(self, m: int, p: int, L_T: int, config: NetworkConfig | None = None) -> None:
        super().__init__()
        _check_int("m", m, 1, 1_000_000)
        _check_int("p", p, 1, 1_000_000)
        _check_int("L_T", L_T, 1, 10_000_000)
        config = NetworkConfig() if config is None else config
        if not isinstance(config, NetworkConfig):
            raise TypeError(f"config must be a NetworkConfig, got {type(config).__name__}")
        self.m, self.p, self.L_T, self.config = int(m), int(p), int(L_T), config
        self.head = config.head
        act = ACTIVATIONS[config.activation]
        if self.head == "spline" and self.p % 2:
            raise ValueError(
                f"network.head 'spline' needs the state [positions..., velocities...] (an even p), got p={self.p}"
            )

        layers: list[nn.Module] = []
        width = self.m
        for _ in range(config.n_hidden_layers):
            layers += [nn.Linear(width, config.hidden_size), act()]
            width = config.hidden_size
        self.hidden = nn.Sequential(*layers)
        if self.head == "spline":
            self._init_spline_head(width)
        else:
            self._init_deconv_head(width, act)

        self.register_buffer("tau_mean", torch.zeros(self.m))
        self.register_buffer("tau_std", torch.ones(self.m))
        self.register_buffer("x_mean", torch.zeros(self.p))
        self.register_buffer("x_std", torch.ones(self.p))
        self.register_buffer("t_mean", torch.zeros(1))
        self.register_buffer("t_std", torch.ones(1))
        self.register_buffer("norm_fitted", torch.zeros((), dtype=torch.bool))

    def _init_spline_head(self, width: int) -> None:
        """Linear map hidden features -> (p/2) x (N + 3) B-spline coefficients; fixed bases B, B'."""
        self.n_positions = self.p // 2
        self.n_coefficients = self.config.spline_intervals + 3
        self.n_channels, self.L0, self.L_up, self.crop_start = self.n_positions, self.n_coefficients, self.L_T, 0
        self.coef_head = nn.Linear(width, self.n_positions * self.n_coefficients)
        self.t_head = nn.Linear(width, 1)
        s = np.linspace(0.0, 1.0, self.L_T)  # the problems' sample grid: L_T uniform samples, ends included
        dtype = torch.get_default_dtype()
        # Fixed functions of (L_T, N): rebuilt here, so not part of the state_dict (checkpoints unchanged).
        self.register_buffer("spline_basis", torch.as_tensor(
            bspline_basis(s, self.config.spline_intervals), dtype=dtype), persistent=False)
        self.register_buffer("spline_basis_ds", torch.as_tensor(
            bspline_basis(s, self.config.spline_intervals, derivative=1), dtype=dtype), persistent=False)

    def _init_deconv_head(self, width: int, act: type[nn.Module]) -> None:
        config = self.config
        chans = decoder_channels(self.p, config.n_up)
        self.n_channels = chans[0]  # N_ch
        self.L0 = math.ceil(self.L_T / 2**config.n_up)
        self.L_up = self.L0 * 2**config.n_up  # length before cropping
        # Padding distorts the first and last few decoded samples; a centred crop leaves them outside
        # the trajectory. Measured on the swing-up (1000 tasks): the error at t = 0 was most of the
        # norm-inf error with zero padding and a start crop (median 0.24 rad at t = 0).
        self.crop_start = (self.L_up - self.L_T) // 2 if config.crop == "center" else 0
        self.project = nn.Sequential(nn.Linear(width, self.n_channels * self.L0), act())
        self.t_head = nn.Linear(width, 1)  # created here, between project and decoder: the order of the seeded init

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
        """Decoder input [B, N_ch, L0] for normalised tasks (head 'deconv');
        head 'spline': the standardised B-spline coefficients [B, p/2, N + 3]."""
        h = self.hidden(tau_n)
        if self.head == "spline":
            return self.coef_head(h).view(-1, self.n_positions, self.n_coefficients)
        return self.project(h).view(-1, self.n_channels, self.L0)

    def duration_for_derivative(self, T: torch.Tensor) -> torch.Tensor:
        """The physical duration the spline head divides by: T, floored at 1% of |t_mean| (0.01
        before the normalisation is fitted); see the module docstring."""
        floor = torch.where(self.norm_fitted, _T_FLOOR_FRACTION * self.t_mean.abs(),
                            torch.full_like(self.t_mean, _T_FLOOR_FRACTION)).clamp_min(1e-12)
        return torch.maximum(T, floor)

    def _spline_outputs(self, tau_n: torch.Tensor):
        """Head 'spline': (q [B, L_T, n] physical, q standardised, v [B, L_T, n] physical, T physical, T normalised)."""
        h = self.hidden(tau_n)
        a = self.coef_head(h).view(-1, self.n_positions, self.n_coefficients)  # standardised position units
        Tn = self.t_head(h).squeeze(-1)
        n = self.n_positions
        qn = torch.einsum("lk,bck->blc", self.spline_basis, a)
        dqn_ds = torch.einsum("lk,bck->blc", self.spline_basis_ds, a)
        std, mean = self.x_std[:n], self.x_mean[:n]
        T = Tn * self.t_std + self.t_mean
        q = qn * std + mean  # un-standardised before differentiating: dq/ds = std * dqn/ds
        v = dqn_ds * std / self.duration_for_derivative(T)[:, None, None]  # dq/dt = (dq/ds) / T
        return q, qn, v, T, Tn

    def forward_normalised(self, tau_n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised tau [B, m] -> normalised (X [B, L_T, p], T [B]); what the loss sees."""
        if self.head == "spline":
            _, qn, v, _, Tn = self._spline_outputs(tau_n)
            n = self.n_positions
            vn = (v - self.x_mean[n:]) / self.x_std[n:]  # the physical dq/dt, expressed in normalised units
            return torch.cat([qn, vn], dim=2), Tn
        h = self.hidden(tau_n)
        z = self.project(h).view(-1, self.n_channels, self.L0)
        x = self.decoder(z)[:, :, self.crop_start: self.crop_start + self.L_T]  # [B, p, L_up] -> [B, p, L_T]
        return x.transpose(1, 2), self.t_head(h).squeeze(-1)

    def forward(self, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Physical tau [B, m] -> physical (X_hat [B, L_T, p], T_hat [B])."""
        if self.head == "spline":  # physical outputs directly (no normalise/denormalise round trip)
            q, _, v, T, _ = self._spline_outputs(self.normalise_tau(tau))
            return torch.cat([q, v], dim=2), T
        Xn, Tn = self.forward_normalised(self.normalise_tau(tau))
        return self.denormalise_outputs(Xn, Tn)

    @torch.no_grad()
    def spline_coefficients(self, tau: Any) -> tuple[np.ndarray, np.ndarray]:
        """Head 'spline': tau [n, m] (physical) -> (coefficients [n, p/2, N + 3] in physical position
        units, T [n]) float64 numpy, such that ``q_c(s) = bspline_basis(s, N) @ coef[:, c]`` and
        ``v_c(s) = bspline_basis(s, N, 1) @ coef[:, c] / T`` (T floored as in the module docstring)."""
        if self.head != "spline":
            raise ValueError(f"spline_coefficients needs network.head 'spline', this network's head is {self.head!r}")
        tau_np = np.asarray(tau, dtype=np.float64)
        tau_np = tau_np[None, :] if tau_np.ndim == 1 else tau_np
        param = self.tau_mean
        was_training = self.training
        self.eval()
        try:
            tau_t = torch.from_numpy(tau_np).to(device=param.device, dtype=param.dtype)
            h = self.hidden(self.normalise_tau(tau_t))
            a = self.coef_head(h).view(-1, self.n_positions, self.n_coefficients)
            n = self.n_positions
            coef = a * self.x_std[:n, None] + self.x_mean[:n, None]
            T = self.t_head(h).squeeze(-1) * self.t_std + self.t_mean
        finally:
            if was_training:
                self.train()
        return coef.cpu().numpy().astype(np.float64), T.cpu().numpy().astype(np.float64)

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
        if self.head == "spline":
            return (f"m={self.m}, p={self.p}, L_T={self.L_T}, head=spline, "
                    f"intervals={self.config.spline_intervals}, coefficients={self.n_positions}x{self.n_coefficients}")
        return (
            f"m={self.m}, p={self.p}, L_T={self.L_T}, N_ch={self.n_channels}, L0={self.L0}, "
            f"L_up={self.L_up}"
        )
