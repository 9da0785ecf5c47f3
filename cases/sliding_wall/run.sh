#!/usr/bin/env bash
# The whole chain on the sliding-wall case (the reference paper's Section 4.4.1 analogue):
#   1. depth-averaged runout of a water column down an 18 deg incline (dampm run, to t = 1.4 s);
#   2. the columns in the channel on the flat before the wall (Ω3D: x >= 10.5 m, 0 <= y <= 5 m) into
#      3D points (dampm convert); the rest stays depth-averaged and is reported;
#   3. a KRATOS MPM deck with the terrain and the wall at x = 20 m (dampm kratos-deck);
#   4. the 3D impact in KRATOS (dampm kratos-run), impact force plot and ParaView output;
# every stage checks its totals and `dampm info` reports them. Usage: cases/sliding_wall/run.sh [OUT]
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
out="${1:-$here/out}"
dampm="$root/.venv/bin/dampm"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
rm -rf "$out"
mkdir -p "$out"
echo "== 1/4 depth-averaged runout" >&2
"$dampm" run "$here/runout.toml" --out "$out/runout"
echo "== 2/4 columns -> 3D points in the region before the wall" >&2
"$dampm" convert "$out/runout" --spacing-z 0.12 --region 10.5,0,26,5 --placement midlayer \
    -o "$out/points3d.h5"
echo "== 3/4 KRATOS deck with the wall" >&2
# the channel: free-slip side walls at y = 0 and 5 m and a free-slip floor (the flat is exact for it)
"$dampm" kratos-deck "$out/points3d.h5" --dtm "$out/runout/terrain.tif" --barrier "$here/wall.geojson" \
    --rheology water --region 10.5,0,22,5 --sides walls --ground slip --cell 0.35 --grid-height 5 --end-time 0.9 \
    -o "$out/deck"
echo "== 4/4 KRATOS impact run" >&2
"$dampm" kratos-run "$out/deck" --end-time 0.9
echo "== totals" >&2
"$dampm" info "$out/points3d.h5"
"$dampm" info "$out/deck"
