#!/usr/bin/env bash
# The test command: creates .venv (Python >= 3.10, packages from PyPI, KRATOS wheels included) and runs
# the whole test suite, MPI tests under mpiexec with several ranks. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")"
./scripts/bootstrap.sh
exec .venv/bin/python -m pytest -q "$@"
