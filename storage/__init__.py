"""Storage: Parquet + MCAP shards, run-directory layout and manifest, atomic writes, summaries."""
from .atomic import atomic_path, atomic_write_bytes, sha256_file
from .batches import FORMAT_VERSION, OUTCOMES, STARTS, ShardMeta, TaskBatch, TrajectoryBatch, value_counts
from .errors import CheckpointError, CorruptShardError, OverwriteError, RunDirError, RunLockedError, ShardError, StorageError
from .inspect import format_summary, summarize
from .mcap_shards import read_mcap_joint_states, write_mcap_shard
from .parquet_shards import (
    read_shard_info,
    read_task_shard,
    read_trajectory_shard,
    write_task_shard,
    write_trajectory_shard,
)
from .run_dir import RunDir, ShardFolder, find_run, verify_in_run
from .checkpoints import seal_checkpoint, verify_checkpoint
from .worker_io import validate_task_batch, write_trajectory_outputs

__all__ = [
    "FORMAT_VERSION", "OUTCOMES", "STARTS",
    "ShardMeta", "TaskBatch", "TrajectoryBatch", "value_counts",
    "StorageError", "ShardError", "CheckpointError", "CorruptShardError", "OverwriteError", "RunDirError", "RunLockedError",
    "atomic_path", "atomic_write_bytes", "sha256_file",
    "write_trajectory_shard", "read_trajectory_shard", "write_task_shard", "read_task_shard", "read_shard_info",
    "write_mcap_shard", "read_mcap_joint_states",
    "RunDir", "ShardFolder", "summarize", "format_summary", "find_run", "verify_in_run",
    "seal_checkpoint", "verify_checkpoint", "validate_task_batch", "write_trajectory_outputs",
]
