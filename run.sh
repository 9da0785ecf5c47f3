#!/usr/bin/env bash
# The main job on the built-in default case: creates .venv from PyPI on first use, then runs the whole
# chain on cases/sliding_wall (generated terrain, nothing to download): depth-averaged runout ->
# conversion of the columns before the wall to 3D points -> KRATOS MPM deck with the wall -> 3D impact
# in KRATOS, impact-force plot and ParaView output, totals checked at every stage.
# Outputs in cases/sliding_wall/out/. (The particles-only demo on real terrain: cases/alr_crop.)
set -euo pipefail
cd "$(dirname "$0")"
./scripts/bootstrap.sh
exec cases/sliding_wall/run.sh "$@"
