"""Summaries of a shard, an iteration folder or a whole run: the data behind `gtl inspect`.

Only scalar columns are read (never X/U), so summarising a large run is cheap; checksums are
verified against the manifest so a corrupted or hand-edited file shows up. Everything returned
is plain JSON (int/float/str/None/list/dict).
"""
from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from .atomic import sha256_file
from .batches import SCALAR_COLUMNS
from .errors import RunDirError, ShardError, StorageError
from .parquet_shards import read_shard_columns, read_shard_info
from .run_dir import MANIFEST, RunDir

_SCALARS = ["task_id", *SCALAR_COLUMNS, "Z_T", "lam_T"]
_ITER_RE = re.compile(r"^iter_(\d+)$")
_SHARD_FOLDERS = ("tasks", "trajectories", "targets")


def _f(x: Any) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


def _percentiles(values: np.ndarray) -> dict[str, Any] | None:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if not v.size:
        return None
    p50, p90, p99 = np.percentile(v, [50, 90, 99])
    return {"p50": _f(p50), "p90": _f(p90), "p99": _f(p99), "max": _f(v.max()), "mean": _f(v.mean()), "n": int(v.size)}


def _stats(values: np.ndarray) -> dict[str, Any] | None:
    v = np.asarray(values, dtype=np.float64)
    finite = v[np.isfinite(v)]
    if not finite.size:
        return None
    return {"min": _f(finite.min()), "mean": _f(finite.mean()), "median": _f(np.median(finite)),
            "max": _f(finite.max()), "n": int(finite.size), "non_finite": int(v.size - finite.size)}


def _schema(schema: pa.Schema) -> dict[str, Any]:
    raw = schema.metadata or {}
    meta = json.loads(raw[b"gtl"]) if b"gtl" in raw else {}
    return {"columns": [{"name": f.name, "type": str(f.type)} for f in schema], "metadata": meta}


def _aggregate(paths: list[Path]) -> dict[str, Any]:
    """Summaries per shard kind over many shard files; unreadable ones go to 'errors'."""
    groups: dict[str, dict[str, Any]] = {}
    errors = []
    for path in sorted(paths):
        try:
            info = read_shard_info(path)
            meta, kind, table = read_shard_columns(path, _SCALARS + [f"tau_{n}" for n in info["meta"].param_names]
                                                   + [f"scalar_{n}" for n in info["meta"].scalar_names])
        except ShardError as exc:
            errors.append({"path": str(path), "reason": exc.reason})
            continue
        g = groups.setdefault(kind, {"meta": meta, "schema": info["schema"], "tables": [], "paths": [], "row_groups": 0})
        g["tables"].append(table)
        g["paths"].append(str(path))
        g["row_groups"] += info["row_groups"]
    out: dict[str, Any] = {"errors": errors}
    for kind, g in groups.items():
        table = pa.concat_tables(g["tables"], promote_options="permissive")
        out[kind] = _summarize_table(kind, g["meta"], table, g["schema"], g["paths"], g["row_groups"])
    return out


def _summarize_table(kind, meta, table: pa.Table, schema: pa.Schema, paths, row_groups) -> dict[str, Any]:
    col = lambda name: table.column(name).to_numpy() if name in table.column_names else None  # noqa: E731
    d: dict[str, Any] = {
        "kind": kind, "problem": meta.problem, "iteration": meta.iteration, "rows": table.num_rows,
        "shards": len(paths), "row_groups": row_groups, "paths": paths,
        "tau": {name: {"min": _f(v.min()) if v.size else None, "max": _f(v.max()) if v.size else None, "unit": unit}
                for name, unit in zip(meta.param_names, meta.param_units) for v in [col(f"tau_{name}")]},
        "guided": "Z_T" in table.column_names, "full_gtl": "lam_T" in table.column_names,
        "rho": meta.rho, "gamma": meta.gamma, "schema": _schema(schema),
    }
    if kind == "trajectories":
        for name in ("outcome", "status", "start"):
            d[name] = dict(sorted(Counter(table.column(name).to_pylist()).items()))
        d["solved_fraction"] = _f(d["outcome"].get("solved", 0) / table.num_rows) if table.num_rows else None
        d["solve_time_s"] = _percentiles(col("solve_time_s"))
        d["solve_time_total_s"] = _f(np.nansum(col("solve_time_s")))
        d["wall_time_s"] = _percentiles(col("wall_time_s"))
        d["iterations"] = _percentiles(col("iterations"))
        d["T"] = _stats(col("T"))
        d["cost"] = _stats(col("cost"))
        d["guide_distance"] = _stats(col("guide_distance"))  # None when unguided (all NaN)
        # the problem's per-trajectory scalars (e.g. the cost split): median and median share of the cost
        cost = col("cost")
        d["scalars"] = {}
        for name in meta.scalar_names:
            v = col(f"scalar_{name}")
            share = v / cost if v is not None and cost is not None else None
            d["scalars"][name] = {**(_stats(v) if v is not None and _stats(v) else {"median": None, "mean": None}),
                                  "median_share_of_cost": _f(np.nanmedian(share)) if share is not None and np.isfinite(share).any() else None}
    return d


def _verify(run: RunDir, entries: dict[str, dict[str, Any]], folders: list[Path]) -> dict[str, Any]:
    """Compare manifest entries with the files on disk; also list files the manifest lacks."""
    ok, mismatched, missing = [], [], []
    for rel, e in sorted(entries.items()):
        full = run.root / rel
        if not full.is_file():
            missing.append(rel)
        elif sha256_file(full) != e["sha256"]:
            mismatched.append(rel)
        else:
            ok.append(rel)
    on_disk = {p.relative_to(run.root).as_posix() for folder in folders if folder.is_dir()
               for p in folder.iterdir() if p.is_file() and p.suffix in (".parquet", ".mcap")}
    unrecorded = sorted(on_disk - set(entries))
    return {"checked": len(entries), "ok": len(ok), "mismatched": mismatched, "missing": missing,
            "unrecorded": unrecorded}


def _iteration(run: RunDir | None, folder: Path, k: int, manifest: dict[str, Any] | None) -> dict[str, Any]:
    shard_files = {name: sorted((folder / name).glob("*.parquet")) for name in _SHARD_FOLDERS}
    d: dict[str, Any] = {"kind": "iteration", "path": str(folder), "iteration": k, "errors": []}
    for name, files in shard_files.items():
        agg = _aggregate(files)
        d["errors"] += agg.pop("errors")
        d[name] = next(iter(agg.values()), None)  # each folder holds one shard kind
    d["mcap_files"] = len(list((folder / "trajectories").glob("*.mcap")))
    d["checkpoint"] = (folder / "checkpoint.pt").is_file()
    if manifest is not None and run is not None:
        it = manifest["iterations"].get(str(k), {})
        d["state"] = it.get("state")
        d["state_info"] = it
        entries = {rel: e for rel, e in manifest["shards"].items() if e["iteration"] == k}
        d["checksums"] = _verify(run, entries, [folder / n for n in _SHARD_FOLDERS])
    else:
        d["state"], d["state_info"], d["checksums"] = None, None, None
    return d


def _run(root: Path) -> dict[str, Any]:
    run = RunDir(root)
    manifest = run.load()
    ks = {int(m.group(1)) for p in root.iterdir() if p.is_dir() and (m := _ITER_RE.match(p.name))}
    ks |= {int(k) for k in manifest["iterations"]}  # evaluation shards are not an iteration
    iterations = {str(k): _iteration(run, run.iteration_dir(k), k, manifest) for k in sorted(ks)}
    checks = [it["checksums"] for it in iterations.values()]
    totals = {"checked": sum(c["checked"] for c in checks),
              "ok": sum(c["ok"] for c in checks),
              **{key: sorted(x for c in checks for x in c[key]) for key in ("mismatched", "missing", "unrecorded")}}
    digest = manifest.get("config_sha256")  # config.yaml against the digest recorded at creation
    if digest is not None:
        cfg_yaml = root / "config.yaml"
        totals["checked"] += 1
        if not cfg_yaml.is_file():
            totals["missing"] = sorted([*totals["missing"], "config.yaml"])
        elif sha256_file(cfg_yaml) != digest:
            totals["mismatched"] = sorted([*totals["mismatched"], "config.yaml"])
        else:
            totals["ok"] += 1
    done = sorted(int(k) for k, v in manifest["iterations"].items() if v.get("state") == "done")
    nxt = 0
    while nxt in done:
        nxt += 1
    return {
        "kind": "run", "path": str(root), "created": manifest.get("created"), "updated": manifest.get("updated"),
        "config_keys": sorted(manifest.get("config", {})),
        "states": {k: manifest["iterations"].get(k, {}).get("state") for k in iterations},
        "completed_iterations": done, "next_iteration": nxt,
        "iterations": iterations, "checksums": totals,
        "evaluation_files": sorted(p.name for p in run.evaluation_dir().iterdir()) if run.evaluation_dir().is_dir() else [],
    }


def summarize(path: str | Path) -> dict[str, Any]:
    """Summary of a shard file, an iter_XXX folder, a folder of shards, or a run folder.

    Any other folder is a RunDirError (it holds nothing to summarise)."""
    path = Path(path).absolute()  # a relative iter_XXX path must still find its run (path.parent)
    if path.is_file():
        from .run_dir import verify_in_run

        verify_in_run(path)  # a file of a run: against its manifest first
        if path.suffix == ".mcap":
            return _mcap(path)
        agg = _aggregate([path])
        if agg["errors"]:
            raise ShardError(path, agg["errors"][0]["reason"])
        (d,) = [v for k, v in agg.items() if k != "errors"]
        return d | {"path": str(path)}
    if not path.is_dir():
        raise StorageError(f"{path}: no such file or directory")
    if (path / MANIFEST).is_file():
        return _run(path)
    if m := _ITER_RE.match(path.name):
        run = RunDir(path.parent)
        try:
            manifest = run.load()
        except RunDirError:
            manifest = None
            if not any(next((path / name).glob("*.parquet"), None) for name in _SHARD_FOLDERS):
                raise RunDirError(f"{path}: an iter_XXX folder outside a run directory (no {MANIFEST} in "
                                  f"{path.parent}) with no shards") from None
        return _iteration(run, path, int(m.group(1)), manifest)
    shards = sorted(path.glob("*.parquet"))
    if not shards:
        raise RunDirError(f"{path}: not a run directory (no {MANIFEST}), an iter_XXX folder or a folder of shards")
    agg = _aggregate(shards)
    return {"kind": "folder", "path": str(path), **agg}


def _mcap(path: Path) -> dict[str, Any]:
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception as exc:  # the mcap reader raises many types; all mean "unreadable"
        raise ShardError(path, f"unreadable MCAP ({type(exc).__name__}: {exc})") from exc
    if summary is None or summary.statistics is None:
        raise ShardError(path, "MCAP without a summary section")
    return {"kind": "mcap", "path": str(path), "trajectories": len(summary.channels),
            "messages": int(summary.statistics.message_count),
            "schemas": sorted({s.name for s in summary.schemas.values()})}


# ------------------------------------------------------------------ text

def _fmt(x: Any) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.4g}"
    return str(x)


def _short_type(t: str) -> str:
    """'extension<arrow.fixed_shape_tensor[value_type=double, shape=[200,4], ...]>' -> 'double[200,4]'."""
    m = re.match(r"extension<arrow\.fixed_shape_tensor\[value_type=(\w+), shape=(\[[\d,]*\])", t)
    return f"{m.group(1)}{m.group(2)}" if m else t


def _counts(d: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in d.items()) or "-"


def _pct(d: dict[str, Any] | None, keys=("p50", "p90", "p99", "max")) -> str:
    return "-" if d is None else "  ".join(f"{k} {_fmt(d[k])}" for k in keys)


def _shard_lines(d: dict[str, Any], indent: str, with_schema: bool, label: str | None = None) -> list[str]:
    lines = [f"{indent}{label or d['kind']}: {d['rows']} rows in {d['shards']} shard(s), {d['row_groups']} row group(s);"
             f" problem {d['problem']}, iteration {d['iteration']}"
             + (f", guided (rho {_fmt(d['rho'])}, gamma {_fmt(d['gamma'])}{', with multipliers' if d['full_gtl'] else ''})"
                if d["guided"] else ", unguided")]
    i = indent + "  "
    if d["kind"] == "trajectories":
        lines += [f"{i}outcome: {_counts(d['outcome'])}  (solved fraction {_fmt(d['solved_fraction'])})",
                  f"{i}status: {_counts(d['status'])}",
                  f"{i}start: {_counts(d['start'])}",
                  f"{i}solve time (CPU s): {_pct(d['solve_time_s'])}  total {_fmt(d['solve_time_total_s'])}",
                  f"{i}wall time (s): {_pct(d['wall_time_s'])}",
                  f"{i}iterations: {_pct(d['iterations'])}",
                  f"{i}T: {_pct(d['T'], ('min', 'mean', 'max'))}",
                  f"{i}cost: {_pct(d['cost'], ('min', 'median', 'mean', 'max'))}"]
        if d["guide_distance"] is not None:
            lines.append(f"{i}guide distance: {_pct(d['guide_distance'], ('min', 'median', 'mean', 'max'))}")
        for name, v in (d.get("scalars") or {}).items():
            share = v.get("median_share_of_cost")
            lines.append(f"{i}{name}: {_pct(v, ('median', 'mean'))}"
                         + (f"  (median {100 * share:.1f}% of the cost)" if share is not None else ""))
    tau = "; ".join(f"{n} [{_fmt(v['min'])}, {_fmt(v['max'])}] {v['unit']}" for n, v in d["tau"].items())
    lines.append(f"{i}tau: {tau or '-'}")
    if with_schema:
        lines.append(f"{i}columns: " + ", ".join(f"{c['name']}:{_short_type(c['type'])}" for c in d["schema"]["columns"]))
    return lines


def _check_lines(c: dict[str, Any] | None, indent: str) -> list[str]:
    if c is None:
        return [f"{indent}checksums: no manifest"]
    lines = [f"{indent}checksums: {c['ok']}/{c['checked']} ok, {len(c['mismatched'])} mismatched, "
             f"{len(c['missing'])} missing, {len(c['unrecorded'])} unrecorded"]
    for key in ("mismatched", "missing", "unrecorded"):
        lines += [f"{indent}  {key}: {rel}" for rel in c[key]]
    return lines


def _iteration_lines(d: dict[str, Any], indent: str) -> list[str]:
    lines = [f"{indent}iteration {d['iteration']} [{d['state'] or 'no state'}]"
             f"{', checkpoint' if d['checkpoint'] else ''}, {d['mcap_files']} MCAP file(s)"]
    for name in _SHARD_FOLDERS:
        if d[name] is not None:
            lines += _shard_lines(d[name], indent + "  ", False, label=name)
    lines += _check_lines(d["checksums"], indent + "  ")
    lines += [f"{indent}  error: {e['path']}: {e['reason']}" for e in d["errors"]]
    return lines


def format_summary(d: dict[str, Any]) -> str:
    """Readable text for a summarize() result."""
    kind = d.get("kind")
    if kind == "run":
        lines = [f"run {d['path']} (created {d['created']}), completed iterations {d['completed_iterations'] or '-'},"
                 f" next {d['next_iteration']}"]
        lines += _check_lines(d["checksums"], "")
        for it in d["iterations"].values():
            lines += _iteration_lines(it, "")
        if d["evaluation_files"]:
            lines.append(f"evaluation: {', '.join(d['evaluation_files'])}")
    elif kind == "iteration":
        lines = [f"{d['path']}"] + _iteration_lines(d, "")
    elif kind == "mcap":
        lines = [f"{d['path']}: MCAP, {d['trajectories']} trajectories, {d['messages']} messages, schemas {d['schemas']}"]
    elif kind == "folder":
        lines = [f"{d['path']}"]
        for k in ("tasks", "trajectories"):
            if k in d:
                lines += _shard_lines(d[k], "  ", False)
        lines += [f"  error: {e['path']}: {e['reason']}" for e in d["errors"]]
    else:
        lines = [f"{d['path']}"] + _shard_lines(d, "  ", True)
    return "\n".join(lines)
