#!/bin/bash
# Slurm job template for a dampm runout. Submit from the repository root:
#   sbatch mpi/slurm.sbatch cases/alr_runout/case.toml runs/alr
# Slurm sends SIGTERM before the time limit (--signal gives the run time to write its checkpoint);
# resubmitting the same command with RESTART=latest continues from the newest checkpoint:
#   RESTART=latest sbatch mpi/slurm.sbatch cases/alr_runout/case.toml runs/alr
#SBATCH --job-name=dampm
#SBATCH --ntasks=8
#SBATCH --cpus-per-task=1
#SBATCH --time=02:00:00
#SBATCH --signal=TERM@120
#SBATCH --output=dampm-%j.log
set -euo pipefail
CASE=${1:?case file}
OUT=${2:?output folder}
export OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1
# the site's MPI (see mpi/README.md): module load openmpi; .venv built with --no-binary=mpi4py
ARGS=(run "$CASE" --out "$OUT")
if [ -n "${RESTART:-}" ]; then ARGS+=(--restart "$RESTART"); fi
srun .venv/bin/dampm "${ARGS[@]}"
