"""Per-task inference latency of TrajectoryNet at paper sizes (CPU by default).

Usage: python benchmarks/bench_inference.py [--m 6] [--p 24] [--L_T 200] [--threads 1]
Prints the median and min per-task latency for batch 1 (tensor forward and numpy ``predict``) and
for batch 1000 (``predict``), in microseconds.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from gtl_pipeline.network import NetworkConfig, TrajectoryNet


def _time(fn, repeats: int) -> tuple[float, float]:
    """(median, min) wall time of fn() in seconds; min ~ the uncontended cost on a shared box."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--m", type=int, default=6)
    ap.add_argument("--p", type=int, default=24)
    ap.add_argument("--L_T", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=300)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    net = TrajectoryNet(args.m, args.p, args.L_T, NetworkConfig()).eval()
    print(f"TrajectoryNet m={args.m} p={args.p} L_T={args.L_T} {net.config}")
    print(f"parameters: {net.n_parameters}, N_ch={net.n_channels}, L0={net.L0}, threads={args.threads}")
    rng = np.random.default_rng(0)
    tau1 = rng.normal(size=(1, args.m))
    tau1000 = rng.normal(size=(1000, args.m))
    t1 = torch.from_numpy(tau1).float()

    with torch.inference_mode():
        for _ in range(20):
            net(t1)
        fwd = _time(lambda: net(t1), args.repeats)
    for _ in range(20):
        net.predict(tau1)
    pred1 = _time(lambda: net.predict(tau1), args.repeats)
    net.predict(tau1000)
    pred1000 = _time(lambda: net.predict(tau1000), max(5, args.repeats // 30))

    print("per-task latency (median / min over repeats)")
    print(f"batch 1    forward : {fwd[0] * 1e6:8.1f} / {fwd[1] * 1e6:8.1f} us")
    print(f"batch 1    predict : {pred1[0] * 1e6:8.1f} / {pred1[1] * 1e6:8.1f} us")
    print(
        f"batch 1000 predict : {pred1000[0] / 1000 * 1e6:8.1f} / {pred1000[1] / 1000 * 1e6:8.1f} us"
        f"  ({pred1000[0] * 1e3:.1f} ms per batch)"
    )


if __name__ == "__main__":
    main()
