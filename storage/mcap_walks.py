"""MCAP of a simulated walk, for watching it in Foxglove's 3D panel (no ROS needed).

Channels (JSON messages with JSON schemas, as `mcap_shards` writes trajectories):

- ``/joint_states`` (``foxglove.JointStates``, the schema of `mcap_shards`): measured joint positions,
  velocities and commanded torques, one message per sample, plus the tracked reference
  (``reference``) and the step index (``step``).
- ``/tf`` (``foxglove.FrameTransforms``): per sample, ``world -> <base link>`` (the floating base from
  the simulator) and ``<parent link> -> <child link>`` for every joint (its placement times the joint
  rotation, computed by the caller), plus the fixed frames: the whole tree, so that the 3D panel
  places every link of the URDF from the transforms alone.
- ``/robot_description`` (``std_msgs/String``-like ``{"data": urdf}``), one message at time 0: the
  URDF for the 3D panel's URDF layer (source: topic). The same text is attached to the file
  (attachment ``robot.urdf``) and the walk's summary is the ``gtl`` metadata record.

Log time is the simulation time from 0 (ns).
"""
from __future__ import annotations

import json
import os
import struct
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from .atomic import atomic_path
from .errors import ShardError
from .mcap_shards import JOINT_STATE_SCHEMA
from .mcap_shards import SCHEMA_NAME as JOINT_STATES_SCHEMA_NAME

FRAME_TRANSFORMS = "foxglove.FrameTransforms"
STRING_SCHEMA = "std_msgs/String"
TOPIC_JOINTS, TOPIC_TF, TOPIC_URDF = "/joint_states", "/tf", "/robot_description"
WORLD_FRAME = "world"

_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
FRAME_TRANSFORMS_SCHEMA = {
    "title": FRAME_TRANSFORMS,
    "description": "An array of FrameTransform messages",
    "type": "object",
    "properties": {"transforms": {"type": "array", "items": {
        "type": "object", "title": "foxglove.FrameTransform",
        "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                       "child_frame_id": {"type": "string"}, "translation": _VEC3, "rotation": _QUAT}}}},
}
WALK_JOINT_SCHEMA = json.loads(json.dumps(JOINT_STATE_SCHEMA))
WALK_JOINT_SCHEMA["properties"].pop("task_id", None)
WALK_JOINT_SCHEMA["properties"]["reference"] = {"type": "array", "items": {"type": "number"}}
WALK_JOINT_SCHEMA["properties"]["step"] = {"type": "integer"}
STRING_JSON_SCHEMA = {"title": STRING_SCHEMA, "type": "object", "properties": {"data": {"type": "string"}}}


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _tf(ns: int, parent: str, child: str, p, q) -> dict:
    return {"timestamp": _stamp(ns), "parent_frame_id": parent, "child_frame_id": child,
            "translation": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
            "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}}


def write_walk_mcap(path: str | os.PathLike, *, t: np.ndarray, joint_names: Sequence[str], q: np.ndarray,
                    v: np.ndarray, effort: np.ndarray, base_link: str, base_pose: np.ndarray, urdf: str,
                    joint_transforms: Sequence[tuple[str, str, np.ndarray]] = (),
                    fixed_transforms: Sequence[tuple[str, str, np.ndarray]] = (),
                    reference: np.ndarray | None = None, step: np.ndarray | None = None,
                    summary: Mapping[str, Any] | None = None, overwrite: bool = False) -> Path:
    """Write one walk (see the module docstring).

    t [n] s; q, v, effort [n, J]; base_pose [n, 7] (x, y, z, qx, qy, qz, qw) of `base_link` in the
    world; joint_transforms: (parent, child, [n, 7] poses of child in parent); fixed_transforms:
    (parent, child, [7]). The file is written atomically."""
    t = np.asarray(t, float)
    n = len(t)
    for name, a in (("q", q), ("v", v), ("effort", effort)):
        if np.shape(a) != (n, len(joint_names)):
            raise ValueError(f"{name}: expected shape {(n, len(joint_names))}, got {np.shape(a)}")
    if np.shape(base_pose) != (n, 7):
        raise ValueError(f"base_pose: expected shape {(n, 7)}, got {np.shape(base_pose)}")
    if n and (not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0) or t[0] < 0):
        raise ValueError("t: finite, non-negative, non-decreasing times expected")
    ns = np.rint(t * 1e9).astype(np.int64)
    with atomic_path(path, overwrite=overwrite) as tmp, open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="gtl-pipeline")
        w.add_metadata("gtl", {"kind": "walk", "summary": json.dumps(dict(summary or {}), sort_keys=True,
                                                                    default=str)})
        w.add_attachment(create_time=0, log_time=0, name="robot.urdf", media_type="application/xml",
                         data=urdf.encode())
        s_js = w.register_schema(JOINT_STATES_SCHEMA_NAME, "jsonschema", json.dumps(WALK_JOINT_SCHEMA).encode())
        s_tf = w.register_schema(FRAME_TRANSFORMS, "jsonschema", json.dumps(FRAME_TRANSFORMS_SCHEMA).encode())
        s_str = w.register_schema(STRING_SCHEMA, "jsonschema", json.dumps(STRING_JSON_SCHEMA).encode())
        c_js = w.register_channel(TOPIC_JOINTS, "json", s_js)
        c_tf = w.register_channel(TOPIC_TF, "json", s_tf)
        c_urdf = w.register_channel(TOPIC_URDF, "json", s_str)
        w.add_message(c_urdf, log_time=0, publish_time=0, sequence=0, data=json.dumps({"data": urdf}).encode())
        for i in range(n):
            k = int(ns[i])
            joints = [{"name": nm, "position": float(q[i, j]), "velocity": float(v[i, j]),
                       "effort": float(effort[i, j])} for j, nm in enumerate(joint_names)]
            msg = {"timestamp": _stamp(k), "joints": joints, "control": [float(x) for x in effort[i]]}
            if reference is not None:
                msg["reference"] = [float(x) for x in reference[i]]
            if step is not None:
                msg["step"] = int(step[i])
            w.add_message(c_js, log_time=k, publish_time=k, sequence=i, data=json.dumps(msg).encode())
            bp = base_pose[i]
            tfs = [_tf(k, WORLD_FRAME, base_link, bp[:3], bp[3:])]
            tfs += [_tf(k, par, ch, P[i, :3], P[i, 3:]) for par, ch, P in joint_transforms]
            tfs += [_tf(k, par, ch, P[:3], P[3:]) for par, ch, P in fixed_transforms]
            w.add_message(c_tf, log_time=k, publish_time=k, sequence=i, data=json.dumps({"transforms": tfs}).encode())
        w.finish()
    return Path(path)


def read_walk_mcap(path: str | os.PathLike) -> dict[str, Any]:
    """What a walk MCAP holds: schemas per topic, message counts, attachments, the summary, and the
    joint positions and base poses read back ([n, J], [n, 7])."""
    out: dict[str, Any] = {"schemas": {}, "encodings": {}, "counts": {}, "attachments": [], "summary": None}
    q, base, times = [], [], []
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for rec in reader.iter_metadata():
                if rec.name == "gtl":
                    out["summary"] = json.loads(rec.metadata["summary"])
            f.seek(0)
            reader = make_reader(f)
            out["attachments"] = [a.name for a in reader.iter_attachments()]
            f.seek(0)
            reader = make_reader(f)
            for schema, channel, message in reader.iter_messages():
                out["schemas"][channel.topic] = schema.name
                out["encodings"][channel.topic] = (schema.encoding, channel.message_encoding)
                out["counts"][channel.topic] = out["counts"].get(channel.topic, 0) + 1
                d = json.loads(message.data)
                if channel.topic == TOPIC_JOINTS:
                    q.append([j["position"] for j in d["joints"]])
                    times.append(message.log_time * 1e-9)
                elif channel.topic == TOPIC_TF:
                    b = next(x for x in d["transforms"] if x["parent_frame_id"] == WORLD_FRAME)
                    base.append([b["translation"][k] for k in "xyz"] + [b["rotation"][k] for k in "xyzw"])
                elif channel.topic == TOPIC_URDF:
                    out["urdf"] = d["data"]
    except FileNotFoundError as exc:
        raise ShardError(path, "no such file") from exc
    except (McapError, OSError, ValueError, KeyError, TypeError, StopIteration, struct.error, EOFError) as exc:
        raise ShardError(path, f"unreadable MCAP ({type(exc).__name__}: {exc})") from exc
    out["t"], out["q"], out["base_pose"] = np.asarray(times), np.asarray(q, float), np.asarray(base, float)
    return out
