"""Whole-process A/B of ``dampm run`` on avaAlr: an older commit against this checkout, interleaved.

Usage::

    .venv/bin/python benchmarks/ab_process.py --old f96bfe1 --pairs 10 --end 20 [--n 10000]

The old commit is checked out into a temporary git worktree and run with ``PYTHONPATH`` pointing at it
(from a neutral working directory, so that neither tree is found through the current directory); both
trees' bytecode is compiled first, and the old tree's kernels are built ahead of time into a folder of
its own (``DAMPM_AOT_DIR``; this checkout's build must be current: ``python -m dampm_kratos.warmup``). Each pair runs old, then new, as fresh processes with the same case and
overrides (no snapshots, no checkpoints in between); the report gives the medians of the wall and CPU
(user + system) seconds and the median of the pairs' ratios new / old — on this shared machine single
processes vary by up to a factor of 1.5, so only ratios of interleaved pairs are worth reading.
Needs ``../shared/data/avaAlr``.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = ROOT / ".venv" / "bin" / "python"
CASE = ROOT / "cases" / "alr_runout" / "case.toml"


def _run(env, args, cwd):
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run([str(PY), "-m", "dampm_kratos.cli", *args], env=env, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise RuntimeError(f"exit {p.returncode}: {p.stderr[-2000:]}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", required=True, help="the commit to compare with")
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--end", type=float, default=20.0, help="time.end of the run [s]")
    ap.add_argument("--n", type=int, default=10_000, help="particles")
    ap.add_argument("--out", type=Path, help="write the raw pairs as JSON here")
    a = ap.parse_args(argv)
    if not CASE.exists() or not (ROOT.parent / "shared" / "data" / "avaAlr").exists():
        sys.exit("ab_process.py needs ../shared/data/avaAlr")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        old = tmp / "old"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(old), a.old], check=True)
        try:
            subprocess.run([str(PY), "-m", "compileall", "-q", str(old / "dampm_kratos"),
                            str(ROOT / "dampm_kratos")], check=True)
            args = ["run", str(CASE), "--out", str(tmp / "run"), "--overwrite", "-q", "--set", f"particles.n={a.n}",
                    "--set", f"time.end={a.end}", "--set", "outputs.snapshot_interval=0",
                    "--set", "checkpoint.interval=0"]
            env_new = dict(os.environ)
            env_new.pop("PYTHONPATH", None)
            env_new.pop("DAMPM_AOT_DIR", None)
            # the old tree's kernels built ahead of time too (into a folder of its own), as its bootstrap
            # would: else it would run on numba's JIT and the comparison would not be of the trees alone
            env_old = dict(env_new, PYTHONPATH=str(old), DAMPM_AOT_DIR=str(tmp / "aot_old"))
            subprocess.run([str(PY), "-m", "dampm_kratos.warmup"], env=env_old, cwd=tmp, check=True,
                           capture_output=True)
            _run(env_old, args, tmp)            # warm both numba caches and the page cache
            _run(env_new, args, tmp)
            pairs = []
            for _ in range(a.pairs):
                o = _run(env_old, args, tmp)
                n = _run(env_new, args, tmp)
                pairs.append({"old_wall": o[0], "old_cpu": o[1], "new_wall": n[0], "new_cpu": n[1]})
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old)], check=False)
    med = statistics.median
    r = {"old": a.old, "pairs": pairs, "end": a.end, "n": a.n, "load": os.getloadavg()[0],
         "wall_old": med(p["old_wall"] for p in pairs), "wall_new": med(p["new_wall"] for p in pairs),
         "wall_ratio": med(p["new_wall"] / p["old_wall"] for p in pairs),
         "cpu_old": med(p["old_cpu"] for p in pairs), "cpu_new": med(p["new_cpu"] for p in pairs),
         "cpu_ratio": med(p["new_cpu"] / p["old_cpu"] for p in pairs)}
    print(f"{a.pairs} pairs, avaAlr n={a.n} to t={a.end:g} s: wall {r['wall_old']:.3f} -> {r['wall_new']:.3f} s "
          f"(median pair ratio {r['wall_ratio']:.3f}); CPU {r['cpu_old']:.3f} -> {r['cpu_new']:.3f} s "
          f"({r['cpu_ratio']:.3f}); load average {r['load']:.2f}")
    if a.out:
        a.out.write_text(json.dumps(r, indent=1))


if __name__ == "__main__":
    main()
