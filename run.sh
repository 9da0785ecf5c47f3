#!/usr/bin/env bash
# The main job on the built-in default case: creates .venv from PyPI on first use, then runs
#   dampm particles cases/alr_crop/case.toml
# (particles on a terrain crop that ships with the repository; outputs in cases/alr_crop/out/).
# Extra arguments go to dampm particles, e.g. ./run.sh --set particles.n=1000000
set -euo pipefail
cd "$(dirname "$0")"
./scripts/bootstrap.sh
.venv/bin/dampm particles cases/alr_crop/case.toml "$@"
.venv/bin/dampm info cases/alr_crop/out/particles.h5
