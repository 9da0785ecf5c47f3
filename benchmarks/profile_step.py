#!/usr/bin/env python
"""Step the avaAlr runout (``cases/alr_runout``) for a while, for a sampling profiler to look at.

The kernels of the ahead-of-time build carry their names, so ``perf`` attributes samples to them (the
machine has no hardware counters: use the ``cpu-clock`` event)::

    perf record -e cpu-clock -F 5000 -o /tmp/step.data -- .venv/bin/python benchmarks/profile_step.py 8
    perf report -i /tmp/step.data --sort sym --stdio | head -30
    perf annotate -i /tmp/step.data --stdio -s <kernel symbol>   # the hot instructions of one kernel

Arguments: seconds to step (after 50 warm-up steps), ``particles.n`` (10⁴). Needs ``../shared/data/avaAlr``.
RESULTS.md ("The step at 10⁴ columns, profiled") quotes such a profile.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dampm_kratos.config.run import RunCase  # noqa: E402
from dampm_kratos.dampm.rheology import Physics  # noqa: E402
from dampm_kratos.dampm.run import _initial_particles  # noqa: E402
from dampm_kratos.dampm.solver import Solver  # noqa: E402


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    seconds = float(argv[0]) if argv else 8.0
    n = int(argv[1]) if len(argv) > 1 else 10000
    case = RunCase.load(str(ROOT / "cases/alr_runout/case.toml"), [f"particles.n={n}"])
    terrain, parts, _, rho = _initial_particles(case, 0)
    s = Solver(terrain, parts, Physics.from_case(case, rho))
    for _ in range(50):
        s.advance()
    t0 = time.perf_counter()
    steps = 0
    while time.perf_counter() - t0 < seconds:
        s.advance()
        steps += 1
    wall = time.perf_counter() - t0
    print(f"{steps} steps in {wall:.2f} s: {wall / steps * 1e3:.3f} ms a step, {len(s.p)} columns at the end")


if __name__ == "__main__":
    main()
