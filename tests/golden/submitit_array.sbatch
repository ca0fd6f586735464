#!/bin/bash

# Parameters
#SBATCH --account=gtl
#SBATCH --array=0-11%12
#SBATCH --constraint=avx2
#SBATCH --cpus-per-task=1
#SBATCH --error=<RUN_DIR>/slurm_logs/%A_%a_0_log.err
#SBATCH --job-name=gtl
#SBATCH --mem=4G
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=1
#SBATCH --open-mode=append
#SBATCH --output=<RUN_DIR>/slurm_logs/%A_%a_0_log.out
#SBATCH --partition=cpu
#SBATCH --signal=USR2@90
#SBATCH --time=30
#SBATCH --wckey=submitit

# setup
export OMP_NUM_THREADS=1
export OPENBLAS_NUM_THREADS=1
export MKL_NUM_THREADS=1
source /opt/venv/bin/activate

# command
export SUBMITIT_EXECUTOR=slurm
srun --unbuffered --output <RUN_DIR>/slurm_logs/%A_%a_%t_log.out --error <RUN_DIR>/slurm_logs/%A_%a_%t_log.err <PYTHON> -u -m submitit.core._submit <RUN_DIR>/slurm_logs
