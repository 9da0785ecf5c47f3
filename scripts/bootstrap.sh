#!/usr/bin/env bash
# Create or refresh .venv with this package and everything it needs, from PyPI only.
# Re-runs are cheap: the install is skipped while pyproject.toml is unchanged.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 10))' 2>/dev/null; then
  echo "bootstrap: Python >= 3.10 is needed (set PYTHON=/path/to/python3.x)" >&2; exit 1
fi
stamp=.venv/.installed-$(sha256sum pyproject.toml | cut -c1-16)
if [ ! -f "$stamp" ]; then
  if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv || { echo "bootstrap: 'python3 -m venv' failed; on Debian: apt-get install python3-venv" >&2; exit 1; }
  fi
  echo "bootstrap: installing into .venv (first run takes a few minutes)..." >&2
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e '.[mpich,kratos,test]'
  # compile the numba kernels into their on-disk cache now, so that the first dampm command does not
  # (about 10-20 s once; README "First run")
  .venv/bin/python -m dampm_kratos.warmup
  rm -f .venv/.installed-*
  touch "$stamp"
fi
# the package's bytecode, at every bootstrap (only what changed is compiled, ~0.1 s): where
# PYTHONDONTWRITEBYTECODE is set, a module edited or pulled since the last compile would be compiled from
# source by every command again (11 stale modules cost each process 0.04 s)
.venv/bin/python -m compileall -q dampm_kratos
# the runout's kernels built ahead of time (README "First run"): after a pull that changed the kernels the
# build no longer matches them (the JIT serves meanwhile); rebuilt once per state of the sources, and where it
# cannot be built (no C compiler) the marker keeps later runs from trying again
aot=$(.venv/bin/python -c 'from dampm_kratos.kernels import aot; print("ok" if aot._find() or not aot.enabled() else aot.stamp())')
if [ "$aot" != ok ] && [ ! -f ".venv/.aot-tried-$aot" ]; then
  echo "bootstrap: the kernels changed since their ahead-of-time build; rebuilding it (~20 s)..." >&2
  .venv/bin/python -m dampm_kratos.warmup || true
  rm -f .venv/.aot-tried-*
  touch ".venv/.aot-tried-$aot"
fi
