#!/usr/bin/env bash
# The whole chain on real terrain, the Kontertal avalanche (avaKot, EPSG:31287) against its dam:
#   1. depth-averaged runout from the release polygon REL/relKot.shp on 2 ranks (mpiexec -n 2 dampm run),
#      Voellmy snow, to t = 40.5 s, when the front is ~10 m before the toe of the dam (final checkpoint);
#   2. the columns in a box around the southern part of the DAM line (Ω3D, EPSG:31287 metres) into 3D
#      points (dampm convert), with w = u . grad Z (with the paper's w = 0 the points leave the steep
#      slope ballistically and the deck blows up on landing); the rest stays depth-averaged and is reported;
#   3. a KRATOS MPM deck over the avaKot DTM with DAM/dam.shp as the barrier (crest elevation from its
#      vertex Z, side slope from its slope attribute, crest thickness 4 m), Mohr-Coulomb mu = 0.4;
#      free-slip ground (--ground slip: with a no-slip bottom layer the points there shear without bound
#      and KRATOS's constitutive update fails ~1.5 s after the start, whatever the time step), 36 m grid;
#   4. the 3D impact in KRATOS for 2.5 s (dampm kratos-run), impact force plot and ParaView output;
#   5. figures (cases/kot_dam/figures.py).
# Reduced resolution (about 5 minutes on 2 cores): 8000 columns, r = 0.5 m, KRATOS cells 6 x 6 x 3 m.
# Needs ../shared/data (not shipped with the repository). Usage: cases/kot_dam/run.sh [OUT]
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
out="${1:-$here/out}"
dampm="$root/.venv/bin/dampm"
mpiexec="$root/.venv/bin/mpiexec"
[ -x "$mpiexec" ] || mpiexec="$(command -v mpiexec || true)"
data="$(cd "$root/.." && pwd)/shared/data/avaKot"
for f in avaKot.asc REL/relKot.shp DAM/dam.shp; do
    if [ ! -f "$data/$f" ]; then
        echo "kot_dam: $data/$f is missing; this case needs the avaKot data in ../shared/data (beside the repository), not shipped with it" >&2
        exit 2
    fi
done
if [ -z "$mpiexec" ]; then
    echo "kot_dam: mpiexec not found (expected $root/.venv/bin/mpiexec or on PATH)" >&2
    exit 2
fi
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
# Ω3D: the front and the southern ~250 m of the DAM line (the part the flow reaches within 4 s)
region=178250,377480,178460,377900
rm -rf "$out"
mkdir -p "$out"
echo "== 1/4 depth-averaged runout on 2 ranks" >&2
"$mpiexec" -n 2 "$dampm" run "$here/case.toml" --out "$out/runout"
echo "== 2/4 columns -> 3D points in the region around the DAM line" >&2
"$dampm" convert "$out/runout" --spacing-z 0.5 --vertical-velocity terrain --region "$region" -o "$out/points3d.h5"
echo "== 3/4 KRATOS deck with the DAM line as the barrier" >&2
"$dampm" kratos-deck "$out/points3d.h5" --dtm "$data/avaKot.asc" --crs EPSG:31287 \
    --barrier "$data/DAM/dam.shp" --barrier-thickness 4 --rheology coulomb --mu 0.4 \
    --region "$region" --cell 6 --cell-z 3 --grid-height 36 --ground slip --end-time 2.5 \
    --output-interval 0.05 -o "$out/deck"
echo "== 4/4 KRATOS impact run" >&2
"$dampm" kratos-run "$out/deck"
echo "== figures" >&2
"$root/.venv/bin/python" "$here/figures.py" "$out" "$here/figures"
echo "== totals" >&2
"$dampm" info "$out/runout"
"$dampm" info "$out/points3d.h5"
"$dampm" info "$out/deck"
