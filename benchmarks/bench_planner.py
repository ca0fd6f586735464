"""Prediction latency of the exported predictors: batch 1, one thread, torch eager vs TorchScript vs
onnxruntime vs the C file of gtl_pipeline/export_c.py; batched throughput against the machine's
1-thread matmul FLOP rate measured in the same run.

    .venv/bin/python benchmarks/bench_planner.py [--n 2000] [--head deconv|spline|both]
        [--m 6] [--p 24] [--L_T 200] [--checkpoint W.pt] [--batch 1000] [--no-c]
        [--c-baseline OLD_export_c.py]

The paper-size network of benchmarks/bench_inference.py (m = 6, p = 24, L_T = 200, the default
NetworkConfig: 1 hidden layer of 200, N_up = 5, kernel 5; random weights: latency does not depend on
them) unless --checkpoint gives a trained one. Each backend is exported by gtl_pipeline/export.py
(and so checked against the network to 1e-6 first) and timed on the same 2000 calls, interleaved
in blocks of 50 so that a load change on a shared machine hits every backend alike. One call is
what a planner pays: a float32 numpy tau [1, m] in, numpy X [1, L_T, p] and T [1] out (torch:
``torch.from_numpy`` + forward under ``inference_mode`` + ``.numpy()``; onnxruntime:
``session.run`` with intra_op_num_threads = inter_op_num_threads = 1). The C file is exported
(and checked to 1e-6 of each channel's scale) once, compiled twice: portable ``-O3 -std=c99`` and
``-O3 -march=native -std=c99``; its call goes through ctypes with the pointers made once (what a
controller with fixed buffers pays), and ``c in-process`` is the same loop timed inside C
(clock_gettime around each call, no Python), the figure an embedded controller sees. Prints p50 /
p90 / min in microseconds and each backend's p50 and p90 as a ratio to torch eager's, measured in
the same run.

Batched (--batch B tasks per call, one thread): tasks/s of each backend, and its FLOP rate as a
fraction of this machine's 1-thread float32 matmul rate (numpy and torch, 1024 x 1024 x 1024, the
best of 5, measured in the same run). FLOPs per task are the network's as torch computes it
(dense: every multiply-add of the linear layers, the convolutions or the spline einsums, 2 FLOPs
each); the C spline head skips the zeros of the B-spline basis (4 of N + 3 per sample), so its
executed FLOPs are fewer and its rate is given both ways. Run it on an idle machine: it measures
one core.

``--c-baseline F``: F is another version of gtl_pipeline/export_c.py (``git show REV:gtl_pipeline/export_c.py
> F``); its C file of the same network, compiled native, joins the batched timing as ``c baseline
native``, interleaved with the others, so that a kernel change is read as a ratio of one run (its
FLOPs are counted as the current file's).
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

from gtl_pipeline import export, export_c  # noqa: E402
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


C_TIMER = r"""
static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }
/* n calls on the same tau, each timed: the in-process latency (no Python in the loop) */
int gtl_time_calls(int n, const float *tau, float *X, float *T, float *work, double *seconds) {
  for (int i = 0; i < n; ++i) {
    double t0 = now();
    int rc = gtl_predict(tau, X, T, work);
    seconds[i] = now() - t0;
    if (rc) return rc;
  }
  return 0;
}
"""


def _c_backends(net, folder: Path, tau: np.ndarray) -> tuple[dict, dict, dict]:
    """The exported C file (checked), compiled portable and native: (batch-1 calls, in-C timers, libraries)."""
    import ctypes

    rec = export_c.export_c(net, folder / "c")
    src = (folder / "c" / "gtl_predictor.c").read_text()
    # the timer needs clock_gettime (POSIX): its feature macro and include go before the file's own
    (folder / "c" / "gtl_predictor.c").write_text("#define _POSIX_C_SOURCE 199309L\n#include <time.h>\n" + src + C_TIMER)
    calls, timers, libs = {}, {}, {}
    for label, flags in (("c -O3", export_c.PORTABLE_FLAGS), ("c -O3 native", export_c.NATIVE_FLAGS)):
        lib = export_c.compile_shared(folder / "c", "gtl", folder / f"lib_{len(libs)}.so", flags)
        cp = export_c.CPredictor(lib, net.m, net.p, net.L_T, rec["workspace"])
        X, T = np.zeros((net.L_T, net.p), np.float32), np.zeros(1, np.float32)
        calls[label] = cp.bound(np.ascontiguousarray(tau[0]), X, T)
        fp = ctypes.POINTER(ctypes.c_float)
        tf = cp.lib.gtl_time_calls
        tf.argtypes = [ctypes.c_int, fp, fp, fp, fp, ctypes.POINTER(ctypes.c_double)]
        tf.restype = ctypes.c_int
        timers[label] = (tf, cp, np.ascontiguousarray(tau[0]), X, T)
        libs[label] = cp
    print(f"C export: scaled error X {rec['scaled_error']['X']:.2g}, T {rec['scaled_error']['T']:.2g} "
          f"(64 tasks, portable build), workspace {rec['workspace']} floats; flags {' '.join(export_c.PORTABLE_FLAGS)} "
          f"and {' '.join(export_c.NATIVE_FLAGS)}")
    return calls, timers, libs


def _c_baseline(net, folder: Path, module_file: str):
    """The C file written by another version of export_c.py (module_file), checked and compiled native."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("gtl_pipeline._export_c_baseline", module_file)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "gtl_pipeline"  # its relative imports (export, planner) are today's
    spec.loader.exec_module(mod)
    rec = mod.export_c(net, folder / "c_baseline")
    lib = mod.compile_shared(folder / "c_baseline", "gtl", folder / "lib_baseline.so", mod.NATIVE_FLAGS)
    return mod.CPredictor(lib, net.m, net.p, net.L_T, rec["workspace"])


def _time_in_c(timers: dict, n: int) -> dict[str, np.ndarray]:
    import ctypes

    out = {}
    for label, (tf, cp, tau, X, T) in timers.items():
        fp = ctypes.POINTER(ctypes.c_float)
        sec = np.zeros(n, np.float64)
        tf(200, tau.ctypes.data_as(fp), X.ctypes.data_as(fp), T.ctypes.data_as(fp), cp.work.ctypes.data_as(fp),
           sec.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))  # warm-up
        rc = tf(n, tau.ctypes.data_as(fp), X.ctypes.data_as(fp), T.ctypes.data_as(fp), cp.work.ctypes.data_as(fp),
                sec.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))
        if rc:
            raise SystemExit(f"{label}: the C predictor returned {rc}")
        out[label + " in-process"] = sec
    return out


def network_flops(net) -> tuple[float, float]:
    """(FLOPs per task as torch computes it, FLOPs the C file executes) of one forward pass."""
    from torch import nn

    dense = 0.0
    for mod in net.modules():
        if isinstance(mod, nn.Linear):
            dense += 2.0 * mod.in_features * mod.out_features
    executed = dense
    if net.head == "spline":
        n, K = net.n_positions, net.n_coefficients
        dense += 2 * 2.0 * net.L_T * n * K
        executed += 2 * 2.0 * net.L_T * n * min(4, K)
    else:
        L = net.L0
        for block in net.decoder:
            conv = next(x for x in block if isinstance(x, nn.Conv1d))
            L *= 2
            f = 2.0 * conv.in_channels * conv.out_channels * conv.kernel_size[0] * L
            dense += f
            executed += f
    return dense, executed


def matmul_rate(size: int = 1024, repeat: int = 5) -> dict[str, float]:
    """1-thread float32 matmul FLOP/s of numpy and torch (best of `repeat`)."""
    a = np.random.default_rng(0).normal(size=(size, size)).astype(np.float32)
    b = np.random.default_rng(1).normal(size=(size, size)).astype(np.float32)
    out = {}
    for name, mm in (("numpy", lambda: a @ b), ("torch", lambda ta=torch.from_numpy(a), tb=torch.from_numpy(b): ta @ tb)):
        mm()
        best = min(_wall(mm) for _ in range(repeat))
        out[name] = 2.0 * size ** 3 / best
    return out


def _wall(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def batched(net, calls_batch: dict, B: int, repeat: int = 5) -> dict[str, float]:
    """tasks/s of each batched call on B tasks (best of `repeat`, interleaved)."""
    tau = np.random.default_rng(2).normal(size=(B, net.m)).astype(np.float32)
    best = {k: np.inf for k in calls_batch}
    for fn in calls_batch.values():
        fn(tau)
    for _ in range(repeat):
        for k, fn in calls_batch.items():
            best[k] = min(best[k], _wall(lambda: fn(tau)))
    return {k: B / v for k, v in best.items()}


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
    ap.add_argument("--batch", type=int, default=1000, help="tasks per call of the batched throughput (0: skip)")
    ap.add_argument("--no-c", action="store_true", help="leave the C file out")
    ap.add_argument("--c-baseline", default=None, metavar="FILE",
                    help="another export_c.py whose C file joins the batched timing (a same-run baseline)")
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
            libs = {}
            if not args.no_c:
                c_calls, timers, libs = _c_backends(net, Path(tmp), tau)
                wrapped = {k: (lambda _tau, f=f: f()) for k, f in c_calls.items()}
                calls.update(wrapped)
                for k in c_calls:
                    errors[k] = None
            times = _time(calls, tau, args.n, args.warmup)
            if not args.no_c:
                times.update(_time_in_c(timers, args.n))
            if args.batch > 0:
                if args.c_baseline and not args.no_c:
                    libs = {**libs, "c baseline native": _c_baseline(net, Path(tmp), args.c_baseline)}
                _report_batched(net, calls, errors, libs, args.batch)
        base = times["torch eager"]
        b50, b90 = np.percentile(base, 50), np.percentile(base, 90)
        print(f"{'backend':<14} {'p50 us':>9} {'p90 us':>9} {'min us':>9} {'p50 ratio':>10} {'p90 ratio':>10}  "
              "error vs eager: max abs / scaled (export.scaled_error)")
        for name, t in times.items():
            p50, p90 = np.percentile(t, 50), np.percentile(t, 90)
            info = errors.get(name.replace(" in-process", ""))
            err = "" if info is None else f"{info['max_abs_err']:.2g} / {info['max_scaled_err']:.2g}"
            if name.startswith("c "):
                err = "checked by export_c (above)"
            print(f"{name:<14} {p50 * 1e6:9.1f} {p90 * 1e6:9.1f} {t.min() * 1e6:9.1f} {p50 / b50:10.3f} "
                  f"{p90 / b90:10.3f}  {err}")


def _report_batched(net, calls, errors, libs, B: int) -> None:
    dense, executed = network_flops(net)
    rate = matmul_rate()
    peak = max(rate.values())
    print(f"\nbatched, {B} tasks per call, 1 thread; matmul 1024^3 float32: numpy {rate['numpy'] / 1e9:.1f}, "
          f"torch {rate['torch'] / 1e9:.1f} GFLOP/s (the rate below divides by the larger); "
          f"{dense / 1e3:.0f} kFLOP per task as torch computes it, {executed / 1e3:.0f} kFLOP executed by the C file")

    def eager(tau):
        with torch.inference_mode():
            net(torch.from_numpy(tau))
    batch_calls = {"torch eager": eager}
    Xb, Tb = np.empty((B, net.L_T, net.p), np.float32), np.empty(B, np.float32)  # the caller's buffers, made once
    for k, cp in libs.items():
        batch_calls[k] = lambda tau, cp=cp: cp.predict_batch(tau, Xb, Tb)
    tput = batched(net, batch_calls, B)
    print(f"{'backend':<16} {'tasks/s':>10} {'us/task':>9} {'GFLOP/s':>9} {'of matmul':>10}")
    for k, v in tput.items():
        fl = executed if k.startswith("c ") else dense
        extra = f"  (dense-equivalent {dense * v / peak:.1%})" if k.startswith("c ") and executed != dense else ""
        print(f"{k:<16} {v:10.0f} {1e6 / v:9.2f} {fl * v / 1e9:9.2f} {fl * v / peak:10.1%}{extra}")


if __name__ == "__main__":
    main()
