"""Exported predictors: the network's forward in physical units, tau [B, m] -> (X [B, L_T, p], T [B]).

    gtl export --checkpoint W.pt --out DIR [--format torchscript|onnx|all]

writes, into DIR, each atomically and only once it reproduces the network:

* ``predictor.torchscript.pt``: `torch.jit.trace` of `PhysicalPredictor` (the normalisation buffers
  and either head, 'deconv' or 'spline', are inside the traced graph); loads with
  ``torch.jit.load`` in Python or ``torch::jit::load`` in C++ (libtorch), no project code needed.
  TorchScript is deprecated since torch 2.9 (it warns; torch 2.13 still traces, saves and loads it):
  the ONNX file is the one to build a controller on.
* ``predictor.onnx``: `torch.onnx.export` of the same module (opset 17, the TorchScript-based
  exporter, ``dynamo=False``: the torch.export-based one needs onnxscript, which this project does
  not install), a dynamic batch axis, input ``tau`` float32 [B, m], outputs ``X`` float32
  [B, L_T, p] and ``T`` float32 [B]; checked with ``onnx.checker`` and run through onnxruntime.
* ``predictor.json``: what a controller needs to call them without this package: parameter names
  (the order of tau's columns), the task ranges trained on, state names (the order of X's last axis),
  L_T, the time grid (sample i at t_i = i / (L_T - 1) * T), the checkpoint's sha256 and the
  measured agreement of each file with the network.

Agreement
---------
Each exported file is run on 64 tasks sampled in the checkpoint's task ranges and on batch 1; it
must give the network's outputs (torch eager, float32) to 1e-6 of each output channel's amplitude
(`scaled_error`: ``|a - b| <= 1e-6 * max(1, max |b_c|)``, the max over the batch and the samples
of state channel c; the same for T): absolute for channels within +-1, such as joint angles in
rad. A relative-per-element or a plain absolute 1e-6 cannot hold in float32: a float32 ulp at 8 is
~1e-6, and the spline head's velocities are sums of large terms of both signs, so where a velocity
crosses zero its rounding error is that of the terms (measured: 2.5e-6 absolute on a sample of
-0.38 rad/s in a channel of amplitude 27, which is 1e-7 of that amplitude; onnxruntime's kernels
sum in another order than torch's). Measured (tests/test_export.py; benchmarks/bench_planner.py,
paper-size network with random weights): TorchScript identical (0.0); onnxruntime 1-4e-7 absolute
on the deconv head, 2e-7 scaled on the spline head. A float64 ONNX file is no way out:
onnxruntime's CPU provider has no float64 Elu.

C-callable path for an embedded controller
------------------------------------------
The ONNX file is the path of choice: onnxruntime has a plain C API (``onnxruntime_c_api.h``,
``libonnxruntime.so``, also built for aarch64 and armv7; ORT Minimal builds strip it further), no
Python and no libtorch. Once, at start-up (never in the control loop)::

    const OrtApi* ort = OrtGetApiBase()->GetApi(ORT_API_VERSION);
    ort->CreateEnv(ORT_LOGGING_LEVEL_WARNING, "gtl", &env);
    ort->CreateSessionOptions(&so);
    ort->SetIntraOpNumThreads(so, 1);                  // one thread: predictable latency
    ort->SetInterOpNumThreads(so, 1);
    ort->SetSessionGraphOptimizationLevel(so, ORT_ENABLE_ALL);
    ort->CreateSession(env, "predictor.onnx", so, &session);
    ort->CreateCpuMemoryInfo(OrtArenaAllocator, OrtMemTypeDefault, &mem);
    // caller-owned buffers, reused for every call: float tau[m], X[L_T * p], T[1]
    ort->CreateTensorWithDataAsOrtValue(mem, tau, m * sizeof(float), (int64_t[]){1, m}, 2,
                                        ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT, &in);
    ort->CreateTensorWithDataAsOrtValue(mem, X, L_T * p * sizeof(float), (int64_t[]){1, L_T, p}, 3, ..., &outX);
    ort->CreateTensorWithDataAsOrtValue(mem, T, sizeof(float), (int64_t[]){1}, 1, ..., &outT);
    ort->CreateIoBinding(session, &io);
    ort->BindInput(io, "tau", in); ort->BindOutput(io, "X", outX); ort->BindOutput(io, "T", outT);

and per step: write tau (in predictor.json's parameter order, physical units), then
``ort->RunWithBinding(session, NULL, io)``; X (row-major [1, L_T, p]) and T are in the caller's
buffers, no allocation on the call path. Check every ``OrtStatus*`` (``ort->GetErrorMessage``,
``ort->ReleaseStatus``). Run it in the planner's thread between steps, not in the servo loop;
benchmarks/bench_planner.py measures the call from Python (the C call skips Python's share).

Without ONNX: the TorchScript file from C++ via libtorch (``torch::jit::load`` then
``module.forward({tau}).toTuple()`` under ``c10::InferenceMode``, ``at::set_num_threads(1)``),
exposed to C through an ``extern "C"`` shim; libtorch is ~10x the size of onnxruntime.

Both files hold the network's weights and normalisation only: the task-range check (planner.py)
and any repair are the caller's; a controller should refuse tau outside predictor.json's ranges.
"""
from __future__ import annotations

import io
import json
import os
import warnings
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import torch
from torch import nn

from storage.atomic import atomic_write_bytes, sha256_file

__all__ = ["FORMATS", "ONNX_OPSET", "TOLERANCE", "ExportError", "PhysicalPredictor", "export_checkpoint",
           "export_onnx", "export_torchscript", "onnx_session", "scaled_error", "verification_tasks"]

FORMATS = ("torchscript", "onnx")
ONNX_OPSET = 17
TOLERANCE = 1e-6  # scaled: |a - b| <= TOLERANCE * max(1, amplitude of b's output channel), see scaled_error
# TorchScript is deprecated in torch >= 2.9 (it warns on trace, save and load) but still works and is what
# libtorch loads; the warnings say nothing about this export.
_JIT_DEPRECATED = r"`torch\.jit\.\w+` is deprecated"
FILES = {"torchscript": "predictor.torchscript.pt", "onnx": "predictor.onnx", "metadata": "predictor.json"}
EXTRA_HINT = "pip install 'gtl-pipeline[export]' (onnx and onnxruntime)"


class ExportError(ValueError):
    """An export cannot be made or does not reproduce the network (the message says which)."""


class PhysicalPredictor(nn.Module):
    """tau [B, m] float32 (physical units) -> (X [B, L_T, p], T [B]) float32 (physical units):
    the network's forward, normalisation included; the module that is traced and exported."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net.eval()

    def forward(self, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        X, T = self.net(tau)
        return X, T


def _float32_copy(net: nn.Module) -> nn.Module:
    import copy

    net = copy.deepcopy(net).float().eval()
    for p in net.parameters():
        p.requires_grad_(False)
    return net


def verification_tasks(net, low=None, high=None, n: int = 64, seed: int = 0) -> np.ndarray:
    """n tasks [n, m] float32: uniform in [low, high] when given, else tau_mean +- 2 tau_std."""
    rng = np.random.default_rng(seed)
    if low is None or high is None:
        mean = net.tau_mean.detach().cpu().double().numpy()
        std = net.tau_std.detach().cpu().double().numpy()
        low, high = mean - 2 * std, mean + 2 * std
    low, high = np.asarray(low, float), np.asarray(high, float)
    return (low + (high - low) * rng.random((n, net.m))).astype(np.float32)


def scaled_error(a: np.ndarray, ref: np.ndarray) -> float:
    """max |a - ref| / max(1, amplitude of the output channel): X [B, L_T, p] per state channel
    (max |ref| over the batch and the samples), T [B] over the batch. Absolute for a channel within
    +-1, relative to its amplitude above."""
    a, ref = np.asarray(a, np.float64), np.asarray(ref, np.float64)
    if a.shape != ref.shape:
        raise ExportError(f"exported output shape {a.shape} differs from the network's {ref.shape}")
    if not a.size:
        return 0.0
    if not np.all(np.isfinite(a)):
        return float("inf")
    axes = tuple(range(ref.ndim - 1)) if ref.ndim >= 2 else None
    scale = np.maximum(1.0, np.max(np.abs(ref), axis=axes, keepdims=True))
    return float(np.max(np.abs(a - ref) / scale))


def _reference(net, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with torch.inference_mode():
        X, T = net(torch.from_numpy(tau))
    return X.numpy(), T.numpy()


def _agreement(run, net, tau: np.ndarray, what: str) -> dict[str, float]:
    """Run `run` (float32 numpy tau -> (X, T)) on batch 1 and on the whole batch; compare with the network."""
    worst = {"max_abs_err": 0.0, "max_scaled_err": 0.0}
    for batch in (tau[:1], tau):
        X_ref, T_ref = _reference(net, batch)
        X, T = run(batch)
        for a, b in ((X, X_ref), (T, T_ref)):
            worst["max_scaled_err"] = max(worst["max_scaled_err"], scaled_error(a, b))
            worst["max_abs_err"] = max(worst["max_abs_err"], float(np.max(np.abs(np.asarray(a, float) - b))))
    if not worst["max_scaled_err"] <= TOLERANCE:
        raise ExportError(f"{what} differs from the network by {worst['max_scaled_err']:.3g} (scaled; absolute "
                          f"{worst['max_abs_err']:.3g}), more than {TOLERANCE:g}: not written")
    return worst


def export_torchscript(net, path: str | os.PathLike, tau: np.ndarray | None = None) -> dict[str, Any]:
    """Trace the physical forward, check it on `tau` (default: verification_tasks), save atomically.
    Returns {"path", "max_abs_err", "max_scaled_err"}."""
    net = _float32_copy(net)
    tau = verification_tasks(net) if tau is None else np.asarray(tau, np.float32)
    module = PhysicalPredictor(net).eval()
    buf = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.filterwarnings("ignore", message=_JIT_DEPRECATED)
        traced = torch.jit.trace(module, torch.from_numpy(tau[:1]), check_inputs=[(torch.from_numpy(tau),)])
        torch.jit.save(traced, buf)
        loaded = torch.jit.load(io.BytesIO(buf.getvalue()))  # what a reader of the file gets

    def run(batch):
        with torch.inference_mode():
            X, T = loaded(torch.from_numpy(batch))
        return X.numpy(), T.numpy()

    agreement = _agreement(run, net, tau, "the TorchScript module")
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return {"path": str(path), **agreement}


def _require_onnx():
    try:
        import onnx
        import onnxruntime
    except ImportError as exc:
        raise ExportError(f"ONNX export needs onnx and onnxruntime ({exc.name} is missing): {EXTRA_HINT}") from None
    return onnx, onnxruntime


def onnx_session(model: str | os.PathLike | bytes, threads: int = 1):
    """An onnxruntime CPU session with `threads` intra-op threads and one inter-op thread."""
    _, ort = _require_onnx()
    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    src = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(src, so, providers=["CPUExecutionProvider"])


def export_onnx(net, path: str | os.PathLike, tau: np.ndarray | None = None, opset: int = ONNX_OPSET) -> dict[str, Any]:
    """Export the physical forward to ONNX (dynamic batch), check it with onnx.checker and against the
    network through onnxruntime on `tau`, save atomically. Returns {"path", "opset", "max_abs_err", ...}."""
    onnx, ort = _require_onnx()
    if int(opset) < 17:
        raise ExportError(f"opset {opset}: this export targets opset >= 17")
    net = _float32_copy(net)
    tau = verification_tasks(net) if tau is None else np.asarray(tau, np.float32)
    module = PhysicalPredictor(net).eval()
    buf = io.BytesIO()
    with warnings.catch_warnings():
        # the TorchScript-based exporter says it is deprecated in favour of dynamo (which needs onnxscript)
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", message=_JIT_DEPRECATED)
        # the crop's Slice: a constant slice, folded or not; onnxruntime runs either
        warnings.filterwarnings("ignore", message="Constant folding - Only steps=1")
        with torch.no_grad():
            torch.onnx.export(module, (torch.from_numpy(tau[:1]),), buf, input_names=["tau"], output_names=["X", "T"],
                              opset_version=int(opset), dynamic_axes={"tau": {0: "batch"}, "X": {0: "batch"},
                                                                      "T": {0: "batch"}},
                              do_constant_folding=True, dynamo=False)
    data = buf.getvalue()
    model = onnx.load_from_string(data)
    onnx.checker.check_model(model, full_check=True)
    sess = onnx_session(data)

    def run(batch):
        X, T = sess.run(["X", "T"], {"tau": batch})
        return X, T

    agreement = _agreement(run, net, tau, "the ONNX model (onnxruntime)")
    path = Path(path)
    atomic_write_bytes(path, data)
    opsets = {o.domain or "ai.onnx": int(o.version) for o in model.opset_import}
    return {"path": str(path), "opset": opsets.get("ai.onnx", int(opset)), "onnxruntime": ort.__version__, **agreement}


def export_checkpoint(checkpoint: str | os.PathLike, out_dir: str | os.PathLike,
                      formats: Iterable[str] = FORMATS) -> dict[str, Any]:
    """Export a verified checkpoint (planner.load_verified_checkpoint) to out_dir in `formats`;
    writes predictor.json last. Returns its content."""
    formats = list(dict.fromkeys(formats))
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise ExportError(f"format {bad[0] if bad else None!r}: expected one of {', '.join(FORMATS)}")
    if "onnx" in formats:
        _require_onnx()  # before any file is written
    from gtl_pipeline.planner import load_verified_checkpoint

    net, meta, _ = load_verified_checkpoint(checkpoint)
    names = list(meta.get("param_names") or [])
    low, high = meta.get("param_low"), meta.get("param_high")
    ranges = low is not None and high is not None and len(low) == net.m and len(high) == net.m
    tau = verification_tasks(net, low if ranges else None, high if ranges else None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Any] = {}
    if "torchscript" in formats:
        files["torchscript"] = export_torchscript(net, out / FILES["torchscript"], tau)
    if "onnx" in formats:
        files["onnx"] = export_onnx(net, out / FILES["onnx"], tau)
    for info in files.values():
        info["sha256"] = sha256_file(info["path"])
        info["file"] = Path(info.pop("path")).name
    summary = {
        "format": "gtl-exported-predictor", "format_version": 1,
        "checkpoint": str(Path(checkpoint).resolve()), "checkpoint_sha256": sha256_file(checkpoint),
        "problem": meta.get("problem"), "iteration": meta.get("iteration"),
        "m": int(net.m), "p": int(net.p), "L_T": int(net.L_T), "head": net.config.head,
        "param_names": names,
        "param_low": list(low) if ranges else None, "param_high": list(high) if ranges else None,
        "state_names": meta.get("state_names"),
        "inputs": {"tau": {"dtype": "float32", "shape": ["batch", int(net.m)], "order": "param_names"}},
        "outputs": {"X": {"dtype": "float32", "shape": ["batch", int(net.L_T), int(net.p)], "order": "state_names"},
                    "T": {"dtype": "float32", "shape": ["batch"], "unit": "s"}},
        "time_grid": "sample i at t_i = i / (L_T - 1) * T",
        "tolerance": {"scaled": TOLERANCE, "definition": "|a - b| <= tolerance * max(1, |b|), vs torch eager float32",
                      "tasks": int(len(tau))},
        "torch": torch.__version__, "files": files,
    }
    atomic_write_bytes(out / FILES["metadata"], (json.dumps(summary, indent=1) + "\n").encode())
    return summary
