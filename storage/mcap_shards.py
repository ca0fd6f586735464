"""MCAP export of trajectories, for looking at them in Foxglove (no ROS needed).

One topic per trajectory, `/trajectory/<task_id>`, one JSON message per sample in Foxglove's own
`foxglove.JointStates` schema ({timestamp{sec,nsec}, joints[{name, position, velocity, effort}]}),
so Foxglove's joint-state panels recognise it without ROS. Two extra top-level fields ride along:
`control` (the full control vector: under-actuated problems have fewer controls than joints) and
`task_id`. Schema encoding "jsonschema", message encoding "json".

Time: sample i of a trajectory of duration T is logged at t_i = i*T/(L_T-1), in ns, so EVERY
trajectory starts at log time 0 (they overlay in Foxglove's timeline instead of queuing).

Joints: `meta.position_names` if given, with the remaining states as their velocities (only when
there are as many); otherwise the first p//2 states are positions and the rest velocities (odd p:
all states are positions, no velocities). `effort` is U when q equals the joint count, else [].
A non-finite value is left out of its joint object (read back as NaN); a trajectory whose T is not a
finite, non-negative number has no time axis and is skipped (listed in the file metadata).
"""
from __future__ import annotations

import json
import os
import struct
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from .atomic import atomic_path
from .batches import ShardMeta, TrajectoryBatch
from .errors import ShardError

SCHEMA_NAME = "foxglove.JointStates"  # the name Foxglove recognises (docs.foxglove.dev, schemas/joint-states)
TOPIC_PREFIX = "/trajectory/"

_NUM = {"type": "number"}
JOINT_STATE_SCHEMA = {
    "title": SCHEMA_NAME,
    "description": "The state of a set of joints at a given time (one trajectory sample), plus the control vector.",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
        },
        "joints": {
            "type": "array",
            "items": {
                "type": "object", "title": "foxglove.JointState",
                "properties": {"name": {"type": "string"}, "position": _NUM, "velocity": _NUM,
                               "acceleration": _NUM, "effort": _NUM},
            },
        },
        "control": {"type": "array", "items": {"type": ["number", "null"]}},
        "task_id": {"type": "integer"},
    },
}


def joint_layout(meta: ShardMeta) -> tuple[list[int], list[int], bool]:
    """(position state indices, velocity state indices, effort is U) following the module rule."""
    if meta.position_names is not None:
        pos = [meta.state_names.index(s) for s in meta.position_names]
        rest = [i for i in range(meta.p) if i not in pos]
        vel = rest if len(rest) == len(pos) else []
    elif meta.p % 2 == 0:
        pos, vel = list(range(meta.p // 2)), list(range(meta.p // 2, meta.p))
    else:
        pos, vel = list(range(meta.p)), []
    return pos, vel, meta.q == len(pos)


def _floats(row: np.ndarray) -> list[float | None]:
    return [float(v) if np.isfinite(v) else None for v in row]


def write_mcap_shard(path: str | os.PathLike, meta: ShardMeta, batch: TrajectoryBatch, *,
                     overwrite: bool = False) -> Path:
    """Write the batch as an MCAP file atomically (see the module docstring for the layout)."""
    batch.validate(meta)
    pos, vel, effort_is_u = joint_layout(meta)
    names = [meta.state_names[i] for i in pos]
    L = meta.L_T
    keep = [r for r in range(len(batch)) if np.isfinite(batch.T[r]) and batch.T[r] >= 0]
    skipped = sorted(set(int(t) for t in batch.task_id) - set(int(batch.task_id[r]) for r in keep))
    if len(set(batch.task_id.tolist())) != len(batch):
        raise ValueError("TrajectoryBatch.task_id: duplicate ids, MCAP topics would collide")
    with atomic_path(path, overwrite=overwrite) as tmp, open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="gtl-pipeline")
        info = meta.to_dict() | {"kind": "trajectories", "skipped_task_ids": skipped}
        w.add_metadata("gtl", {"meta": json.dumps(info, sort_keys=True)})
        schema_id = w.register_schema(SCHEMA_NAME, "jsonschema", json.dumps(JOINT_STATE_SCHEMA).encode())
        channels, times = {}, {}
        for r in keep:
            tid = int(batch.task_id[r])
            channels[r] = w.register_channel(
                f"{TOPIC_PREFIX}{tid}", "json", schema_id,
                {"task_id": str(tid), "T": repr(float(batch.T[r])), "outcome": str(batch.outcome[r]),
                 "tau": json.dumps(dict(zip(meta.param_names, batch.tau[r].tolist())))})
            times[r] = np.rint(np.arange(L) * (batch.T[r] / (L - 1)) * 1e9).astype(np.int64)
        # Interleave by log time so the file streams in order.
        order = sorted(((int(times[r][i]), r, i) for r in keep for i in range(L)))
        for ns, r, i in order:
            x, u = batch.X[r, i], batch.U[r, i]
            joints = []
            for j, name in enumerate(names):
                joint = {"name": name, "position": x[pos[j]]}
                if vel:
                    joint["velocity"] = x[vel[j]]
                if effort_is_u:
                    joint["effort"] = u[j]
                joints.append({k: (float(v) if k != "name" else v) for k, v in joint.items()
                               if k == "name" or np.isfinite(v)})
            msg = {
                "timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
                "joints": joints, "control": _floats(u), "task_id": int(batch.task_id[r]),
            }
            w.add_message(channels[r], log_time=ns, data=json.dumps(msg).encode(), publish_time=ns, sequence=i)
        w.finish()
    return Path(path)


def _array(values: list[list[float | None]], width: int) -> np.ndarray:
    arr = np.array([[np.nan if v is None else v for v in row] for row in values], dtype=np.float64)
    return arr.reshape(len(values), width)


def read_mcap_joint_states(path: str | os.PathLike) -> dict[int, dict[str, Any]]:
    """task_id -> {t [L_T], position [L_T,k], velocity [L_T,k'], effort, control, name}."""
    rows: dict[int, dict[str, list]] = {}
    L_T = None
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for record in reader.iter_metadata():
                if record.name == "gtl":
                    L_T = int(json.loads(record.metadata["meta"])["L_T"])
            f.seek(0)
            reader = make_reader(f)
            for schema, channel, message in reader.iter_messages():
                if not channel.topic.startswith(TOPIC_PREFIX):
                    continue
                tid = int(channel.topic[len(TOPIC_PREFIX):])
                d = json.loads(message.data)
                joints = d["joints"]
                acc = rows.setdefault(tid, {"t": [], "position": [], "velocity": [], "effort": [], "control": [],
                                            "name": [j["name"] for j in joints]})
                acc["t"].append(d["timestamp"]["sec"] + d["timestamp"]["nsec"] * 1e-9)
                for k in ("position", "velocity", "effort"):
                    present = any(k in j for j in joints)
                    acc[k].append([j.get(k) for j in joints] if present else [])
                acc["control"].append(d["control"])
    except FileNotFoundError as exc:
        raise ShardError(path, "no such file") from exc
    except (McapError, OSError, ValueError, KeyError, TypeError, struct.error, EOFError) as exc:
        raise ShardError(path, f"unreadable MCAP ({type(exc).__name__}: {exc})") from exc
    lengths = {len(acc["t"]) for acc in rows.values()}
    if L_T is None or lengths - {L_T}:
        raise ShardError(path, f"incomplete MCAP: samples per trajectory {sorted(lengths)}, expected L_T={L_T}")
    out = {}
    for tid, acc in rows.items():
        out[tid] = {"t": np.asarray(acc["t"], dtype=np.float64), "name": list(acc["name"])}
        for k in ("position", "velocity", "effort", "control"):
            width = len(acc[k][0]) if acc[k] else 0
            out[tid][k] = _array(acc[k], width)
    return out
