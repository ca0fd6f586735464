"""Benchmark (not a test): how the solve stage scales with workers, and what it costs around the solver.

Prints
 (1) scaling: wall time of one walking iteration's solve stage with 1 and 2 workers, local pool and
     Dask LocalCluster; efficiency = T1 / (2 T2) (the NLP build, once per worker, is part of it);
 (2) overhead: orchestration + storage time per task (everything but the solves and the NLP builds,
     spread over the workers), in ms and as a fraction of the mean solve time (walking, swing-up);
 (3) a simulated cluster: a Dask LocalCluster of many single-thread workers on this machine running
     trivially cheap shards through the real dispatcher and manifest (1k, 10k, 100k tasks in shards of
     100): scheduler overhead per shard and per task, and what recording in the manifest costs;
 (4) the manifest: cost of one update as the manifest grows (it is rewritten whole under flock).

Usage: python benchmarks/bench_scaling.py [--walk-tasks 16] [--swing-tasks 200] [--sim-workers 8]
       [--sim-tasks 1000,10000,100000] [--skip walk,swing,sim,manifest]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent


def _config(path: Path, src: str, n_tasks: int, shard_size: int, executor: str, workers: int, **problem) -> Path:
    cfg = yaml.safe_load((ROOT / src).read_text())
    cfg["gtl"].update(n_tasks=n_tasks, shard_size=shard_size)
    cfg["problem"].update(problem)
    cfg["execution"] = {"executor": executor, "workers": workers}
    path.write_text(yaml.safe_dump(cfg))
    return path


def solve_iteration(src: str, n_tasks: int, shard_size: int, executor: str, workers: int, **problem) -> dict:
    """Write iteration 0's tasks and solve them (the solve stage of `gtl iteration`); times and reports."""
    from orchestrator.sampling import sample_tasks
    from orchestrator.stages import TaskSet, open_run, solve_stage, write_tasks

    with tempfile.TemporaryDirectory() as tmp:
        cfg_path = _config(Path(tmp) / "cfg.yaml", src, n_tasks, shard_size, executor, workers, **problem)
        ctx = open_run(Path(tmp) / "run", cfg_path, show_progress=False)
        tasks = TaskSet(*sample_tasks(ctx.problem.task_space, n_tasks, ctx.cfg.gtl.seed, 0))
        t0 = time.perf_counter()
        shards = write_tasks(ctx, ctx.rd.shards_of(0, "tasks"), tasks, 0)
        reports = solve_stage(ctx, 0, shards)
        wall = time.perf_counter() - t0
        batch = ctx.rd.shards_of(0, "trajectories").read_trajectories()
    solve = float(batch.wall_time_s.sum())
    build = float(sum(r["build_s"] for r in reports))
    overhead = (wall * workers - solve - build) / n_tasks
    return {"wall": wall, "solve": solve, "build": build, "n": n_tasks, "workers": workers,
            "overhead_ms": overhead * 1e3, "solve_ms": solve / n_tasks * 1e3,
            "ok": int((batch.outcome != "failed").sum())}


def _line(name: str, r: dict) -> str:
    return (f"  {name:<22} wall {r['wall']:7.2f} s | solves {r['solve']:7.2f} s wall in workers, NLP builds "
            f"{r['build']:5.2f} s | {r['ok']}/{r['n']} solved | overhead {r['overhead_ms']:6.1f} ms/task = "
            f"{r['overhead_ms'] / r['solve_ms']:.3f} x the mean solve ({r['solve_ms']:.0f} ms)")


def scaling(n_walk: int, n_swing: int, skip: set[str]) -> None:
    if "walk" not in skip:
        print(f"[scaling] walking (configs/talos_walk.yaml), {n_walk} tasks in shards of {max(1, n_walk // 4)}")
        res = {}
        for executor in ("local", "dask"):
            for w in (1, 2):
                res[executor, w] = r = solve_iteration("configs/talos_walk.yaml", n_walk, max(1, n_walk // 4),
                                                       executor, w)
                print(_line(f"{executor}, {w} worker(s)", r), flush=True)
            t1, t2 = res[executor, 1]["wall"], res[executor, 2]["wall"]
            print(f"  {executor}: efficiency T1 / (2 T2) = {t1:.1f} / (2 x {t2:.1f}) = {t1 / (2 * t2):.2f}")
    if "swing" not in skip:
        print(f"[overhead] swing-up (configs/swingup.yaml), {n_swing} tasks in shards of 50, 2 workers")
        for executor in ("local", "dask"):
            print(_line(executor, solve_iteration("configs/swingup.yaml", n_swing, 50, executor, 2)), flush=True)


# ------------------------------------------------------------------------------ simulated cluster
def cheap_shard(task_shard, output, problem_config, warm_from_targets):
    """A shard that costs nothing but its two output files (what the manifest records)."""
    from workers.solve_shard import ShardReport

    out = Path(output)
    out.write_bytes(b"x" * 64)
    out.with_suffix(".mcap").write_bytes(b"y" * 64)
    rows = int(problem_config["rows"])
    return ShardReport(str(task_shard), str(output), rows, {"solved": rows}, 0.0, 0.0, 0.0)


def noop(x):
    return x


def simulated_cluster(n_workers: int, task_counts: list[int], shard_size: int = 100) -> None:
    from distributed import Client, LocalCluster

    from gtl_pipeline.config import ExecutionConfig
    from orchestrator.dispatch import ShardJob, dispatch_shards
    from orchestrator.executors import make_backend
    from orchestrator.executors.dask import DaskExecutor
    from orchestrator.stages import record_solved
    from storage import RunDir

    print(f"[simulated cluster] Dask LocalCluster, {n_workers} single-thread worker processes on "
          f"{os.cpu_count()} cores, trivially cheap tasks")
    with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster) as client:
        client.submit(noop, 0).result()
        for n in (1000, 10000):  # the scheduler's cost per task if every task were its own Dask task
            t0 = time.perf_counter()
            client.gather(client.map(noop, range(n), pure=False))
            dt = time.perf_counter() - t0
            print(f"  raw Dask tasks: {n:>6} no-op tasks in {dt:6.2f} s = {dt / n * 1e3:.2f} ms/task")
        address = cluster.scheduler_address
        for n in [8 * shard_size, *task_counts]:  # the first: warm-up (workers import the worker module)
            n_shards = max(1, n // shard_size)
            with tempfile.TemporaryDirectory() as tmp:
                rd = RunDir(tmp)
                rd.create({"bench": 1}, "bench: 1\n")
                out = rd.shards_of(0, "trajectories")
                out.folder.mkdir(parents=True)
                jobs = [ShardJob(i, f"task_{i}", str(out.path(i)), shard_size) for i in range(n_shards)]
                record_s, updates = [0.0], [0]

                def on_many(landed):
                    t = time.perf_counter()
                    record_solved(out, [rep for _, rep in landed])
                    record_s[0] += time.perf_counter() - t
                    updates[0] += 1

                backend = make_backend(ExecutionConfig(executor="dask", options={"scheduler": address}))
                backend.create = lambda: _shared_client_executor(client, DaskExecutor)  # noqa: B023
                t0 = time.perf_counter()
                dispatch_shards(backend, jobs, {"rows": shard_size}, None, show_progress=False,
                                worker_fn=cheap_shard, on_done_many=on_many)
                wall = time.perf_counter() - t0
                entries = len(rd.load()["shards"])
                size = rd.manifest_path.stat().st_size
                last = _one_update_ms(rd, out)
            sched = wall - record_s[0]
            if n == 8 * shard_size and n not in task_counts:
                continue
            print(f"  {n:>7} tasks = {n_shards:>5} shards of {shard_size}: wall {wall:7.2f} s; dispatch + scheduler "
                  f"{sched:6.2f} s = {sched / n_shards * 1e3:6.2f} ms/shard = {sched / n * 1e3:.3f} ms/task; manifest "
                  f"{record_s[0]:6.2f} s in {updates[0]} updates ({record_s[0] / n_shards * 1e3:.1f} ms/shard; "
                  f"{entries} entries, {size / 1e6:.2f} MB; one update at the end {last:.1f} ms)", flush=True)


def _shared_client_executor(client, cls):
    """A DaskExecutor on the benchmark's own client (its shutdown leaves the client open)."""
    ex = cls(client)
    ex.shutdown = lambda wait=True, *, cancel_futures=False: None
    return ex


def _one_update_ms(rd, out) -> float:
    path = out.folder / "probe.parquet"
    path.write_bytes(b"p")
    t = time.perf_counter()
    rd.record_shard(0, "trajectories", path, 1)
    return (time.perf_counter() - t) * 1e3


def manifest_growth(sizes=(100, 1000, 3000, 10000)) -> None:
    from storage import RunDir

    print("[manifest] one record_shard (locked read-modify-write of manifest.json) as the manifest grows")
    with tempfile.TemporaryDirectory() as tmp:
        rd = RunDir(tmp)
        rd.create({"bench": 1}, "bench: 1\n")
        folder = rd.trajectories_dir(0)
        folder.mkdir(parents=True)
        n = 0
        for target in sizes:
            items = []
            while n < target:
                p = folder / f"shard_{n:06d}.parquet"
                p.write_bytes(b"x")
                items.append((0, "trajectories", p, 100, {"counts": {"solved": 100}, "cpu_s": 1.0, "wall_s": 1.0}))
                n += 1
            rd.record_shards(items)  # grow it in one go
            times = []
            for j in range(5):
                p = folder / f"probe_{target}_{j}.parquet"
                p.write_bytes(b"p")
                t = time.perf_counter()
                rd.record_shard(0, "trajectories", p, 1)
                times.append(time.perf_counter() - t)
            ms = sorted(times)[len(times) // 2] * 1e3
            t = time.perf_counter()
            for _ in range(5):
                rd.load()
            load_ms = (time.perf_counter() - t) / 5 * 1e3
            print(f"  {target:>6} entries ({rd.manifest_path.stat().st_size / 1e6:5.2f} MB): {ms:7.1f} ms per update "
                  f"({load_ms:.1f} ms of it to read it); recording {target} shards one by one would take "
                  f"~{ms * target / 2e3:.0f} s in all")


def resume_check(n: int = 1000) -> None:
    """What solve_stage's look at finished shards costs (a resumed or repaired iteration checks every one)."""
    from storage import RunDir

    with tempfile.TemporaryDirectory() as tmp:
        rd = RunDir(tmp)
        rd.create({"bench": 1}, "bench: 1\n")
        out = rd.shards_of(0, "trajectories")
        out.folder.mkdir(parents=True)
        items = []
        for i in range(n):
            out.path(i).write_bytes(b"x" * 100)
            out.mcap_path(i).write_bytes(b"y" * 100)
            items += [(0, "trajectories", out.path(i), 100, {"counts": {"solved": 100}}),
                      (0, "mcap", out.mcap_path(i), 100, None)]
        rd.record_shards(items)
        t = time.perf_counter()
        for i in range(n):
            out.is_complete(i) and out.mcap_is_complete(i)
        plain = time.perf_counter() - t
        t = time.perf_counter()
        with rd.snapshot():
            for i in range(n):
                out.is_complete(i) and out.mcap_is_complete(i)
        snap = time.perf_counter() - t
    print(f"[resume] is every one of {n} shards finished ({2 * n} manifest entries)? manifest read per lookup "
          f"{plain:.2f} s; one read (RunDir.snapshot, what solve_stage does) {snap:.2f} s")


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--walk-tasks", type=int, default=16)
    ap.add_argument("--swing-tasks", type=int, default=200)
    ap.add_argument("--sim-workers", type=int, default=8)
    ap.add_argument("--sim-tasks", default="1000,10000,100000")
    ap.add_argument("--skip", default="", help="comma-separated: walk, swing, sim, manifest")
    args = ap.parse_args()
    skip = {s for s in args.skip.split(",") if s}
    t_start = time.perf_counter()
    print(f"# bench_scaling {time.strftime('%Y-%m-%d %H:%M')}; load average {os.getloadavg()}")
    scaling(args.walk_tasks, args.swing_tasks, skip)
    if "sim" not in skip:
        simulated_cluster(args.sim_workers, [int(x) for x in args.sim_tasks.split(",")])
    if "manifest" not in skip:
        manifest_growth()
        resume_check()
    print(f"# done in {time.perf_counter() - t_start:.0f} s; load average {os.getloadavg()}")
