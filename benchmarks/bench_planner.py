"""Prediction latency of the exported predictors: batch 1, one thread, torch eager vs TorchScript vs onnxruntime.

    .venv/bin/python benchmarks/bench_planner.py [--n 2000] [--head deconv|spline|both]
        [--m 6] [--p 24] [--L_T 200] [--checkpoint W.pt]

The paper-size network of benchmarks/bench_inference.py (m = 6, p = 24, L_T = 200, the default
NetworkConfig: 1 hidden layer of 200, N_up = 5, kernel 5; random weights: latency does not depend on
them) unless --checkpoint gives a trained one. Each backend is exported by gtl_pipeline/export.py
(and so checked against the network to 1e-6 first) and timed on the same 2000 calls, interleaved
in blocks of 50 so that a load change on a shared machine hits every backend alike. One call is
what a planner pays: a float32 numpy tau [1, m] in, numpy X [1, L_T, p] and T [1] out (torch:
``torch.from_numpy`` + forward under ``inference_mode`` + ``.numpy()``; onnxruntime:
``session.run`` with intra_op_num_threads = inter_op_num_threads = 1). Prints p50 / p90 / min in
microseconds and each backend's p50 and p90 as a ratio to torch eager's, measured in the same run.
Run it on an idle machine: it measures one core.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gtl_pipeline import export  # noqa: E402
from gtl_pipeline.network import NetworkConfig, TrajectoryNet  # noqa: E402

BLOCK = 50


def _net(args, head: str):
    if args.checkpoint:
        from gtl_pipeline.planner import load_verified_checkpoint

        return load_verified_checkpoint(args.checkpoint)[0]
    torch.manual_seed(0)
    net = TrajectoryNet(args.m, args.p, args.L_T, NetworkConfig(head=head))
    rng = np.random.default_rng(0)
    net.fit_normalisation(rng.normal(size=(64, args.m)), rng.normal(size=(64, args.L_T, args.p)), 1 + rng.random(64))
    return net.eval()


def _backends(net, folder: Path) -> dict:
    """name -> callable(tau float32 [1, m]) -> (X, T) numpy, each exported and checked first."""
    calls = {}

    def eager(tau):
        with torch.inference_mode():
            X, T = net(torch.from_numpy(tau))
        return X.numpy(), T.numpy()

    calls["torch eager"] = eager
    info = export.export_torchscript(net, folder / "p.pt")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=export._JIT_DEPRECATED)
        ts = torch.jit.load(str(folder / "p.pt"))

    def torchscript(tau):
        with torch.inference_mode():
            X, T = ts(torch.from_numpy(tau))
        return X.numpy(), T.numpy()

    calls["torchscript"] = torchscript
    errors = {"torchscript": info}
    try:
        info = export.export_onnx(net, folder / "p.onnx")
    except export.ExportError as exc:
        print(f"onnxruntime: skipped ({exc})")
    else:
        sess = export.onnx_session(folder / "p.onnx", threads=1)
        names = ["X", "T"]

        def onnxruntime(tau):
            X, T = sess.run(names, {"tau": tau})
            return X, T

        calls["onnxruntime"] = onnxruntime
        errors["onnxruntime"] = info
    return calls, errors


def _time(calls: dict, tau: np.ndarray, n: int, warmup: int) -> dict[str, np.ndarray]:
    for fn in calls.values():
        for _ in range(warmup):
            fn(tau)
    times = {name: [] for name in calls}
    done = 0
    while done < n:
        k = min(BLOCK, n - done)
        for name, fn in calls.items():  # interleaved blocks: the same load on every backend
            out = times[name]
            for _ in range(k):
                t0 = time.perf_counter()
                fn(tau)
                out.append(time.perf_counter() - t0)
        done += k
    return {name: np.asarray(v) for name, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="timed calls per backend")
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--head", choices=["deconv", "spline", "both"], default="both")
    ap.add_argument("--m", type=int, default=6)
    ap.add_argument("--p", type=int, default=24)
    ap.add_argument("--L_T", type=int, default=200)
    ap.add_argument("--checkpoint", default=None, help="a trained checkpoint instead of the random paper-size net")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.set_num_interop_threads(1)
    heads = ["checkpoint"] if args.checkpoint else (["deconv", "spline"] if args.head == "both" else [args.head])
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, {args.n} calls per backend, batch 1")
    for head in heads:
        net = _net(args, head)
        print(f"\n{head}: TrajectoryNet m={net.m} p={net.p} L_T={net.L_T} head={net.config.head}, "
              f"{net.n_parameters} parameters")
        with tempfile.TemporaryDirectory() as tmp:
            calls, errors = _backends(net, Path(tmp))
            tau = np.random.default_rng(1).normal(size=(1, net.m)).astype(np.float32)
            times = _time(calls, tau, args.n, args.warmup)
        base = times["torch eager"]
        b50, b90 = np.percentile(base, 50), np.percentile(base, 90)
        print(f"{'backend':<14} {'p50 us':>9} {'p90 us':>9} {'min us':>9} {'p50 ratio':>10} {'p90 ratio':>10}  "
              "error vs eager: max abs / scaled (export.scaled_error)")
        for name, t in times.items():
            p50, p90 = np.percentile(t, 50), np.percentile(t, 90)
            err = "" if name == "torch eager" else \
                f"{errors[name]['max_abs_err']:.2g} / {errors[name]['max_scaled_err']:.2g}"
            print(f"{name:<14} {p50 * 1e6:9.1f} {p90 * 1e6:9.1f} {t.min() * 1e6:9.1f} {p50 / b50:10.3f} "
                  f"{p90 / b90:10.3f}  {err}")


if __name__ == "__main__":
    main()
