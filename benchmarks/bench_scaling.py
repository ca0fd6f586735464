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

 (5) Slurm's job start latency (`--slurm-array N`): an array of N cheap shards (each job starts Python,
     imports the worker module, writes its two files) on the Slurm of this machine; how long the
     array takes against the jobs' own run time, i.e. what share is scheduling and job start.

Backends (`--backends`, for (1) and (2)): `local` (process pool), `dask` (a LocalCluster started by the
orchestrator), `dask-ext` (an external `dask scheduler` + `dask worker` processes on 127.0.0.1, as
`gtl run --scheduler` uses), `slurm` (submitit job arrays on this machine's Slurm, `array_parallelism`
= the worker count), `slurm-pull` (the same with `pull: true`: one array element per worker, each
solving shards until none is left).

Usage: python benchmarks/bench_scaling.py [--walk-tasks 16] [--swing-tasks 200] [--sim-workers 8]
       [--sim-tasks 1000,10000,100000] [--backends local,dask-ext,slurm] [--slurm-array 100]
       [--skip walk,swing,sim,manifest]
"""
from __future__ import annotations

import argparse
import contextlib
import os
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent


def _config(path: Path, src: str, n_tasks: int, shard_size: int, executor: str, workers: int, options=None,
            **problem) -> Path:
    cfg = yaml.safe_load((ROOT / src).read_text())
    cfg["gtl"].update(n_tasks=n_tasks, shard_size=shard_size)
    cfg["problem"].update(problem)
    cfg["execution"] = {"executor": executor, "workers": workers, "options": dict(options or {})}
    path.write_text(yaml.safe_dump(cfg))
    return path


def solve_iteration(src: str, n_tasks: int, shard_size: int, executor: str, workers: int, options=None,
                    **problem) -> dict:
    """Write iteration 0's tasks and solve them (the solve stage of `gtl iteration`); times and reports."""
    from orchestrator.sampling import sample_tasks
    from orchestrator.run import open_run
    from orchestrator.solve import solve_stage
    from orchestrator.tasks import TaskSet, write_tasks

    with tempfile.TemporaryDirectory() as tmp:
        cfg_path = _config(Path(tmp) / "cfg.yaml", src, n_tasks, shard_size, executor, workers, options, **problem)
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
    first = [r["first_solve_s"] for r in reports if r.get("first_solve_s")]
    return {"wall": wall, "solve": solve, "build": build, "n": n_tasks, "workers": workers,
            "overhead_ms": overhead * 1e3, "solve_ms": solve / n_tasks * 1e3,
            "ok": int((batch.converged).sum()), "first_s": sum(first) / len(first) if first else 0.0}


@contextlib.contextmanager
def external_dask(workers: int):
    """`dask scheduler` and `workers` single-threaded `dask worker` processes on 127.0.0.1 (what
    `gtl run --scheduler` connects to); stopped afterwards."""
    import socket
    import subprocess
    import sys

    from distributed import Client

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    dask = str(Path(sys.executable).with_name("dask"))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "env": env, "cwd": ROOT}
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard",
                               "--no-show"], **quiet)]
    address = f"tcp://127.0.0.1:{port}"
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for i in range(workers):
                procs.append(subprocess.Popen([dask, "worker", address, "--nthreads", "1", "--nworkers", "1",
                                               "--host", "127.0.0.1", "--no-dashboard", "--local-directory",
                                               f"{tmp}/w{i}"], **quiet))
            deadline = time.time() + 60
            while True:
                try:
                    with Client(address, timeout=5, set_as_default=False) as c:
                        c.wait_for_workers(workers, timeout=60)
                    break
                except OSError:
                    if time.time() > deadline:
                        raise
                    time.sleep(0.5)
            yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()


def run_backend(backend: str, src: str, n: int, shard: int, workers: int, **problem) -> dict:
    """solve_iteration on one of the --backends."""
    if backend == "dask-ext":
        with external_dask(workers) as address:
            return solve_iteration(src, n, shard, "dask", workers, {"scheduler": address}, **problem)
    if backend in ("slurm", "slurm-pull"):  # slurm-pull: `pull: true`, one element per worker solving shards
        options = {"array_parallelism": workers, "poll_s": 0.5, "time": 60}
        return solve_iteration(src, n, shard, "slurm", workers,
                               {**options, "pull": True} if backend == "slurm-pull" else options, **problem)
    return solve_iteration(src, n, shard, backend, workers, **problem)


def _line(name: str, r: dict) -> str:
    return (f"  {name:<22} wall {r['wall']:7.2f} s | solves {r['solve']:7.2f} s wall in workers, NLP builds "
            f"{r['build']:5.2f} s | {r['ok']}/{r['n']} solved | overhead {r['overhead_ms']:6.1f} ms/task = "
            f"{r['overhead_ms'] / r['solve_ms']:.3f} x the mean solve ({r['solve_ms']:.0f} ms); first solve "
            f"on a fresh worker {r['first_s']:.2f} s; load {os.getloadavg()[0]:.1f}")


def _spin(n: int) -> float:
    """A pure-Python CPU loop (no memory traffic to speak of): CPU s it took in this process."""
    t = time.process_time()
    s = 0
    for i in range(n):
        s += i * i
    return time.process_time() - t


def machine_ceiling(n: int = 30_000_000, rounds: int = 3) -> float:
    """What this machine gives a second process before any of our code runs: a CPU loop alone, then
    two copies at once (CPU s per copy), interleaved `rounds` times. The ratio is the ceiling of any
    2-worker efficiency here (on a VM whose second core is not free, below 1)."""
    import multiprocessing as mp

    alone, pair = [], []
    with mp.get_context("spawn").Pool(2) as pool:
        pool.map(_spin, [1000, 1000])  # the workers are started and warm
        for _ in range(rounds):
            alone.append(pool.apply(_spin, (n,)))
            pair.extend(pool.map(_spin, [n, n], chunksize=1))
    ratio = sorted(alone)[len(alone) // 2] / sorted(pair)[len(pair) // 2]
    print(f"[machine] a pure-Python CPU loop: {sorted(alone)[len(alone) // 2]:.2f} CPU s alone, "
          f"{sorted(pair)[len(pair) // 2]:.2f} CPU s each with two at once (medians of {rounds} / {2 * rounds}): "
          f"ceiling of a 2-worker efficiency here {ratio:.2f}; load {os.getloadavg()[0]:.1f}", flush=True)
    return ratio


def scaling(n_walk: int, n_swing: int, skip: set[str], backends: list[str], walk_problem: dict,
            walk_shard: int = 0) -> None:
    for name, src, n, shard, key, problem in (
            ("walking", "configs/talos_walk.yaml", n_walk, walk_shard or max(1, n_walk // 4), "walk", walk_problem),
            ("swing-up", "configs/swingup.yaml", n_swing, max(1, n_swing // 4), "swing", {})):
        if key in skip:
            continue
        print(f"[scaling] {name} ({src}{', problem ' + str(problem) if problem else ''}), {n} tasks in shards of {shard}")
        for backend in backends:
            res = {}
            for w in (1, 2):
                res[w] = r = run_backend(backend, src, n, shard, w, **problem)
                print(_line(f"{backend}, {w} worker(s)", r), flush=True)
            t1, t2 = res[1]["wall"], res[2]["wall"]
            slow = res[2]["solve"] / res[1]["solve"]  # the same solves, side by side vs alone
            print(f"  {backend}: efficiency T1 / (2 T2) = {t1:.1f} / (2 x {t2:.1f}) = {t1 / (2 * t2):.2f}; the solves "
                  f"took {slow:.2f}x as long side by side, so the orchestration's own efficiency (the efficiency "
                  f"x that ratio) is {t1 / (2 * t2) * slow:.2f}", flush=True)


def slurm_array(n_shards: int) -> None:
    """An array of n cheap shards through the real dispatcher and submitit on this machine's Slurm."""
    import re
    import shutil

    from gtl_pipeline.config import ExecutionConfig
    from orchestrator.dispatch import ShardJob, dispatch_shards
    from orchestrator.executors import make_backend

    if shutil.which("sbatch") is None:
        print("[slurm array] skipped: no sbatch here (.ci/slurm-single-node starts a single-node Slurm)")
        return
    cpus = int(os.popen("sinfo -h -o %C").read().strip().split("/")[-1] or 0)
    print(f"[slurm array] {n_shards} cheap shards as one job array on {cpus} CPU(s) of this machine's Slurm")
    with tempfile.TemporaryDirectory(dir=ROOT / ".pytest_cache" if (ROOT / ".pytest_cache").is_dir() else None) as tmp:
        logs = Path(tmp) / "logs"
        backend = make_backend(ExecutionConfig(executor="slurm", workers=1, options={
            "poll_s": 0.5, "time": 10, "folder": str(logs)}))
        jobs = [ShardJob(i, f"task_{i}", str(Path(tmp) / f"out_{i:05d}.parquet"), 1) for i in range(n_shards)]
        cwd = os.getcwd()
        os.chdir(ROOT)  # the jobs import benchmarks.bench_scaling from their working directory
        try:
            t0 = time.time()
            dispatch_shards(backend, jobs, {"rows": 1}, None, show_progress=False, worker_fn=cheap_shard)
            wall = time.time() - t0
        finally:
            os.chdir(cwd)
        stamp = re.compile(r"\((\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d+)\) - (Starting with|Exiting after)")
        runs, starts = [], []
        for log in logs.glob("*_log.out"):
            times = {}
            for m in stamp.finditer(log.read_text()):
                times[m.group(2)] = time.mktime(time.strptime(m.group(1).split(",")[0], "%Y-%m-%d %H:%M:%S")) + float(
                    "0." + m.group(1).split(",")[1])
            if len(times) == 2:
                runs.append(times["Exiting after"] - times["Starting with"])
                starts.append(times["Starting with"] - t0)
    busy = sum(runs)
    slots = max(cpus, 1)
    print(f"  {n_shards} jobs in {wall:.1f} s = {wall / n_shards * slots:.2f} s per job per CPU slot; in-job time "
          f"(Python start, worker imports, the shard) {busy / max(len(runs), 1):.2f} s mean; first job started "
          f"{min(starts):.1f} s after submission; scheduling and job start {1 - busy / (wall * slots):.0%} of the "
          f"{slots} slots' time", flush=True)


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
    from orchestrator.solve import record_solved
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
    ap.add_argument("--backends", default="local,dask-ext,slurm", help="comma-separated: local, dask, dask-ext, slurm, slurm-pull")
    ap.add_argument("--walk-shard", type=int, default=0, help="walking tasks per shard (default: a quarter)")
    ap.add_argument("--ceiling", action="store_true",
                    help="first measure the machine's own 2-process ceiling with a pure-Python CPU loop")
    ap.add_argument("--walk-single-start", action="store_true",
                    help="walking without the config's multi-start (one solve per task: the per-solve figures)")
    ap.add_argument("--slurm-array", type=int, default=0, help="shards of the Slurm start-latency array (0: skip)")
    args = ap.parse_args()
    skip = {s for s in args.skip.split(",") if s}
    t_start = time.perf_counter()
    print(f"# bench_scaling {time.strftime('%Y-%m-%d %H:%M')}; load average {os.getloadavg()}")
    if args.ceiling:
        machine_ceiling()
    scaling(args.walk_tasks, args.swing_tasks, skip, [b for b in args.backends.split(",") if b],
            {"multistart": None} if args.walk_single_start else {}, args.walk_shard)
    if args.ceiling:
        machine_ceiling()
    if args.slurm_array:
        slurm_array(args.slurm_array)
    if "sim" not in skip:
        simulated_cluster(args.sim_workers, [int(x) for x in args.sim_tasks.split(",")])
    if "manifest" not in skip:
        manifest_growth()
        resume_check()
    print(f"# done in {time.perf_counter() - t_start:.0f} s; load average {os.getloadavg()}")
