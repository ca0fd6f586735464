#!/bin/bash
# gtl: iteration 0 of <RUN_DIR>: 2 shard(s), one per array element.
# Submit with `sbatch <this file>`; once the array has finished, `gtl iteration --run-dir <RUN_DIR>` trains on the shards it recorded.
# The run directory and the Python environment must be on a filesystem the compute nodes share.
#SBATCH --job-name=gtl-iter000
#SBATCH --array=0-1%64
#SBATCH --output=<RUN_DIR>/slurm_logs/%A_%a.out
#SBATCH --error=<RUN_DIR>/slurm_logs/%A_%a.err
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=1
#SBATCH --partition=cpu
#SBATCH --time=20
#SBATCH --mem=4G
#SBATCH --account=gtl
#SBATCH --constraint=avx2

set -euo pipefail
export OMP_NUM_THREADS=1
export OPENBLAS_NUM_THREADS=1
export MKL_NUM_THREADS=1
echo "array element $SLURM_ARRAY_TASK_ID" >&2

# task shard, trajectory shard: array element i is the pair at 2i, 2i+1
SHARDS=(
  <RUN_DIR>/iter_000/tasks/shard_00000.parquet <RUN_DIR>/iter_000/trajectories/shard_00000.parquet
  <RUN_DIR>/iter_000/tasks/shard_00001.parquet <RUN_DIR>/iter_000/trajectories/shard_00001.parquet
)
TASK="${SHARDS[$((2 * SLURM_ARRAY_TASK_ID))]}"
OUT="${SHARDS[$((2 * SLURM_ARRAY_TASK_ID + 1))]}"
exec <PYTHON> -m orchestrator.cli worker solve-shard "$TASK" --out "$OUT" --record
