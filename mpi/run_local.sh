#!/usr/bin/env bash
# Run a case on N local ranks with the mpiexec of .venv (the PyPI mpich wheel).
#   mpi/run_local.sh N CASE.toml [dampm run options...]
# e.g. mpi/run_local.sh 2 cases/alr_runout/case.toml --out runs/alr
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
n=${1:?usage: mpi/run_local.sh N CASE.toml [options]}; shift
case=${1:?usage: mpi/run_local.sh N CASE.toml [options]}; shift
"$here/scripts/bootstrap.sh"
export OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1   # one core per rank
exec "$here/.venv/bin/mpiexec" -n "$n" "$here/.venv/bin/dampm" run "$case" "$@"
