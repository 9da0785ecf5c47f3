"""A run folder belongs to one run: its manifest, its lock, its restart chain and the files it wrote.

``DIR/run_manifest.json`` is the first file a run writes (after its inputs are checked, before any
output): the run's id, case hash, the inputs with their SHA-256, the package version, the start time,
and then, kept current as the run goes,

- ``files``: every file the run wrote (paths relative to ``DIR``), listed *before* it is written, so
  that ``--overwrite`` can remove all of them after any crash, and nothing else;
- ``checkpoints``: the restart chain, oldest first: the checkpoints of this run's lineage, which
  ``--restart latest``, ``dampm info DIR``, ``dampm convert DIR`` and ``checkpoint.keep`` go by;
- ``segments``: one entry per ``dampm run`` that wrote into the folder (a start and its restarts), with
  ranks, start and end, status and exit code.

``DIR/.dampm.lock`` is locked (``flock``) while a run writes; a second run into the same folder is
refused while the first holds it (the lock goes with the process, also after ``kill -9``).

A new run into a folder that holds another run is refused unless ``--overwrite`` (which removes the
files the old run's manifest lists, never others) or ``--restart`` (which continues the chain). A
restart from a checkpoint that is not the newest of the chain moves the newer ones aside into
``checkpoints/superseded/`` (kept, out of the chain). The user guide: ``docs/run-folders.md``.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import re
import socket
import uuid
from pathlib import Path

from .. import __version__
from ..errors import InputError, OutputError
from ..io.atomic import write_text
from ..io.provenance import FORMAT, RUN_MANIFEST, legacy_run_file, toolkit_file

LOCK = ".dampm.lock"
MANIFEST_VERSION = 1
#: names a run writes (relative to DIR), for folders without a manifest (older versions)
RUN_OUTPUTS = re.compile(r"^(run\.json|timeseries\.csv|terrain\.tif|(peak_[a-z_]+|arrival_time)\.(tif|png)|"
                         r"snapshots/(snapshots\.pvd|snap_\d+\.vtu)|checkpoints/ckpt_\d{8}\.h5)$")


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).astimezone().isoformat(timespec="seconds")


class RunFolder:
    """The folder of one run (module docstring). Every method runs on rank 0 only.

    Parameters
    ----------
    path : path
        The run folder ``DIR``.
    say : callable, optional
        Where messages go (``say(text)``).
    """

    def __init__(self, path, say=None):
        self.path = Path(os.path.abspath(path))
        self.say = say or (lambda m: None)
        self.manifest: dict | None = None
        self._lock_fh = None
        self._created_dir = False
        self._lock_existed = False
        self._lock_before = ""
        self._ours = {}             # rel path -> (inode, size, mtime) of files found to carry the toolkit's marker

    # --- lock ----------------------------------------------------------------------------------------
    def acquire(self):
        """Create ``DIR`` if needed and lock it; refuse if another run holds the lock."""
        import fcntl
        if self.path.exists() and not self.path.is_dir():
            raise InputError("the output folder is a file", file=self.path, field="--out",
                             fix="give a folder (it is created if it does not exist)")
        try:
            if not self.path.exists():
                self.path.mkdir(parents=True)
                self._created_dir = True
            self._lock_existed = (self.path / LOCK).exists()
            fh = open(self.path / LOCK, "a+")
        except OSError as exc:
            raise OutputError.from_os(exc, self.path / LOCK) from None
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            who = fh.read().strip() or "another process"
            fh.close()
            raise InputError(f"another dampm run is writing into this folder ({who})", file=self.path,
                             field="--out", fix="wait for it to end, or give another --out folder") from None
        except OSError:
            pass                                   # a file system without flock: no lock, go on
        fh.seek(0)
        self._lock_before = fh.read()
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} on {socket.gethostname()}, since {_now()}\n")
        fh.flush()
        self._lock_fh = fh

    def release(self, *, failed_before_start=False):
        """Unlock. A run refused before it wrote anything leaves the folder as it found it: the lock file
        as it was, a folder it created removed again."""
        if self._lock_fh is not None:
            if failed_before_start and self.manifest is None and self._lock_existed:
                self._lock_fh.seek(0)
                self._lock_fh.truncate()
                self._lock_fh.write(self._lock_before)
            self._lock_fh.close()
            self._lock_fh = None
        if failed_before_start and self.manifest is None:
            lock = self.path / LOCK
            if lock.exists() and not self._lock_existed:
                lock.unlink()
            if self._created_dir:
                try:
                    self.path.rmdir()
                except OSError:
                    pass

    # --- what is there ---------------------------------------------------------------------------------
    def read_manifest(self) -> dict | None:
        m = self.path / RUN_MANIFEST
        if not m.exists():
            return None
        try:
            doc = json.loads(m.read_text())
        except (OSError, ValueError) as exc:
            raise InputError(f"the run manifest cannot be read ({exc})", file=m, field=RUN_MANIFEST,
                             fix="restore it from a backup, or move the folder aside and start a new run") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT or doc.get("kind") != "run-manifest":
            raise InputError("not a dampm run manifest", file=m, field=RUN_MANIFEST,
                             fix="this file was not written by dampm run: move it, or choose another --out")
        return doc

    def _is_ours(self, rel) -> bool:
        """Whether the file ``rel`` carries the toolkit's marker (:func:`toolkit_file`); a file found so is
        not opened again while it is unchanged (a new run with --overwrite checks the old run's files when
        it claims the folder and again when it clears them)."""
        p = self.path / rel
        try:
            st = p.stat()
        except OSError:
            return False
        key = (st.st_ino, st.st_size, st.st_mtime_ns)
        if self._ours.get(rel) == key:
            return True
        ours = toolkit_file(p)
        if ours:
            self._ours[rel] = key
        return ours

    def _legacy_files(self) -> list[str]:
        out = []
        for sub in ("", "snapshots", "checkpoints"):
            folder = self.path / sub
            if not folder.is_dir():
                continue
            for p in folder.iterdir():
                rel = p.relative_to(self.path).as_posix()
                if p.is_file() and RUN_OUTPUTS.match(rel):
                    out.append(rel)
        return sorted(out)

    def describe(self, doc) -> str:
        seg = (doc.get("segments") or [{}])[-1]
        status = seg.get("status", "unknown")
        if status == "running":          # described under the lock: that run is not running any more
            status = "ended without a summary (killed?)"
        where = f", t = {seg['time']:.6g} s" if isinstance(seg.get("time"), (int, float)) else ""
        return (f"the run {doc.get('run_id')} of {doc.get('case') or 'a case'} (case hash {doc.get('case_hash')}, "
                f"started {doc.get('started')}, {status}{where}, {len(doc.get('checkpoints') or [])} checkpoint(s))")

    # --- a new run --------------------------------------------------------------------------------------
    def start_new(self, *, overwrite: bool, case, inputs: dict, ranks: int, argv=None):
        """Claim the folder for a new run (``--overwrite`` clears the old run's files first) and write
        the manifest."""
        old, legacy = self.check_new(overwrite=overwrite)
        if legacy:
            self._remove(legacy, what="an earlier run (no manifest)")
        elif old is not None:
            self.clear(old)
        self.manifest = {
            "format": FORMAT, "kind": "run-manifest", "manifest_version": MANIFEST_VERSION,
            "run_id": f"{_dt.datetime.now():%Y%m%dT%H%M%S}-{uuid.uuid4().hex[:8]}",
            "case": str(case.source) if getattr(case, "source", None) else None,
            "case_hash": case.hash(), "physics_hash": case.physics_hash(), "package_version": __version__,
            "started": _now(), "inputs": inputs, "overrides": list(case.overrides),
            "files": [], "checkpoints": [], "superseded": [], "segments": []}
        self._segment(ranks, argv, restart_from=None)
        self.write()

    def check_new(self, *, overwrite: bool):
        """Refuse a new run into this folder unless it is free or ``overwrite`` may clear it (nothing is
        changed). Returns the old manifest (or None) and the outputs of an earlier run without one."""
        old = self.read_manifest()
        legacy = [] if old is not None else self._legacy_files()
        if old is not None and not overwrite:
            raise InputError(f"the folder holds {self.describe(old)}", file=self.path, field="--out",
                             fix="continue it with --restart latest, replace it with --overwrite (removes only "
                                 "the files that run wrote), or give another --out folder")
        if legacy:
            ours = [r for r in legacy if legacy_run_file(self.path / r)]
            foreign = [r for r in legacy if r not in ours]
            if foreign:
                raise InputError(f"{len(foreign)} file(s) where the run writes its outputs were not written by "
                                 f"dampm-kratos: {', '.join(foreign[:5])}", file=self.path / foreign[0],
                                 field="--out", fix="move them, or give another --out folder")
            if not overwrite:
                raise InputError(f"the folder holds the outputs of an earlier dampm run (no manifest: "
                                 f"{', '.join(legacy[:4])}{', ...' if len(legacy) > 4 else ''})", file=self.path,
                                 field="--out", fix="continue it with --restart latest, replace it with --overwrite, "
                                                    "or give another --out folder")
        if old is not None:
            listed = set((old.get("files") or []) + (old.get("checkpoints") or []) + (old.get("superseded") or []))
            foreign = [r for r in sorted(listed) if (self.path / r).is_file() and not self._is_ours(r)]
            if foreign:
                raise InputError(f"{len(foreign)} file(s) listed by the old run were replaced by files dampm-kratos "
                                 f"did not write: {', '.join(foreign[:5])}", file=self.path / foreign[0],
                                 field="--overwrite", fix="move them out of the folder, then run again")
        return old, legacy

    def clear(self, old: dict):
        """Remove what the run of manifest ``old`` wrote (after checking each file is still its own)."""
        listed = list(dict.fromkeys((old.get("files") or []) + (old.get("checkpoints") or []) +
                                    (old.get("superseded") or [])))
        present = [r for r in listed if (self.path / r).is_file()]
        foreign = [r for r in present if not self._is_ours(r)]
        if foreign:
            raise InputError(f"{len(foreign)} file(s) listed by the old run were replaced by files dampm-kratos did "
                             f"not write: {', '.join(foreign[:5])}", file=self.path / foreign[0], field="--overwrite",
                             fix="move them out of the folder, then run again")
        self._remove(present, what=f"the run {old.get('run_id')}")
        (self.path / RUN_MANIFEST).unlink(missing_ok=True)

    def _remove(self, rels, *, what):
        for r in rels:
            (self.path / r).unlink(missing_ok=True)
        # temporary files of interrupted writes of those names (atomic writes: ".NAME.<random>.tmp")
        names = {Path(r).name for r in rels}
        for sub in ("", "checkpoints", "snapshots", "checkpoints/superseded"):
            folder = self.path / sub
            if not folder.is_dir():
                continue
            for p in folder.iterdir():
                if not (p.is_file() and p.name.startswith(".") and p.name.endswith(".tmp")):
                    continue
                base = p.name[1:]
                if any(base.startswith(n + ".") for n in names) or \
                        any(RUN_OUTPUTS.match(f"{sub}/{base[:k]}".lstrip("/")) for k in range(len(base)) if base[k] == "."):
                    p.unlink(missing_ok=True)
        for sub in ("checkpoints/superseded", "checkpoints", "snapshots"):
            try:
                (self.path / sub).rmdir()
            except OSError:
                pass
        self.say(f"--overwrite: removed {len(rels)} file(s) of {what} from {self.path}")

    # --- a restart ------------------------------------------------------------------------------------
    def continue_from(self, checkpoint: Path, info: dict, *, case, inputs: dict, ranks: int, argv=None):
        """Continue the chain from ``checkpoint`` (read and checked by the caller)."""
        checkpoint = Path(os.path.abspath(checkpoint))
        doc = self.read_manifest()
        try:
            rel = checkpoint.relative_to(self.path).as_posix()
        except ValueError:
            rel = None
        if doc is None:
            legacy = self._legacy_files()
            foreign = [r for r in legacy if not legacy_run_file(self.path / r)]
            if foreign:
                raise InputError(f"file(s) where the run writes its outputs were not written by dampm-kratos: "
                                 f"{', '.join(foreign[:5])}", file=self.path / foreign[0], field="--out",
                                 fix="move them, or give another --out folder")
            if legacy and rel is None:
                raise InputError(f"the folder holds the outputs of another run; the checkpoint {checkpoint} is not "
                                 f"one of them", file=self.path, field="--restart",
                                 fix="give another --out folder for a run that continues that checkpoint")
            cps = [r for r in legacy if r.startswith("checkpoints/")]
            self.manifest = {
                "format": FORMAT, "kind": "run-manifest", "manifest_version": MANIFEST_VERSION,
                "run_id": info.get("run_id") or f"adopted-{uuid.uuid4().hex[:8]}",
                "case": str(case.source) if getattr(case, "source", None) else None,
                "case_hash": case.hash(), "physics_hash": case.physics_hash(), "package_version": __version__,
                "started": _now(), "inputs": inputs, "overrides": list(case.overrides),
                "files": [r for r in legacy if not r.startswith("checkpoints/")],
                "checkpoints": sorted(cps), "superseded": [], "segments": []}
            if legacy:
                self.say(f"{self.path} has no manifest (an earlier version): its {len(legacy)} output file(s) are "
                         f"adopted by this run")
        else:
            self.manifest = doc
            chain = doc.get("checkpoints") or []
            if rel is None or rel not in chain:
                if rel is not None and rel in (doc.get("superseded") or []):
                    raise InputError("this checkpoint was superseded by a restart from an earlier one", file=checkpoint,
                                     field="--restart", fix="restart from one of the chain (--restart latest), or "
                                                            "copy the run folder and restart the copy")
                raise InputError(f"the folder holds {self.describe(doc)}; this checkpoint is not one of its chain",
                                 file=checkpoint, field="--restart",
                                 fix="give another --out folder for a run that continues this checkpoint")
        chain = self.manifest["checkpoints"]
        if rel is not None and rel in chain:
            later = chain[chain.index(rel) + 1:]
            if later:
                (self.path / "checkpoints" / "superseded").mkdir(parents=True, exist_ok=True)
                for r in later:
                    src = self.path / r
                    dst = f"checkpoints/superseded/{Path(r).name}"
                    if src.exists():
                        os.replace(src, self.path / dst)
                    self.manifest["superseded"].append(dst)
                    self.manifest["files"].append(dst)
                del chain[chain.index(rel) + 1:]
                self.say(f"restart from {Path(rel).name}, which is not the newest checkpoint: the {len(later)} newer "
                         f"one(s) are moved to {self.path / 'checkpoints' / 'superseded'} (out of the chain)")
        self._segment(ranks, argv, restart_from=str(checkpoint))
        self.write()

    # --- while the run writes --------------------------------------------------------------------------
    def _segment(self, ranks, argv, *, restart_from):
        from ..kernels.aot import active
        self.manifest["segments"].append({"started": _now(), "ranks": int(ranks), "restart_from": restart_from,
                                          "argv": list(argv) if argv else None, "status": "running",
                                          "package_version": __version__,
                                          # which compiled kernels ran the segment (the results are the same)
                                          "kernels": "ahead-of-time" if active() else "numba"})

    def write(self):
        write_text(self.path / RUN_MANIFEST, json.dumps(self.manifest, indent=1, default=str) + "\n")

    def rel(self, path) -> str:
        return Path(os.path.abspath(path)).relative_to(self.path).as_posix()

    def owns(self, path) -> bool:
        """Whether ``path`` is this run's file (the guard lets the run replace it)."""
        if self.manifest is None:
            return False
        try:
            rel = self.rel(path)
        except ValueError:
            return False
        return rel in (RUN_MANIFEST, LOCK) or rel in self.manifest["files"] or rel in self.manifest["checkpoints"]

    def claim(self, *paths):
        """List files in the manifest before the run writes them (a file there that is not the toolkit's
        is refused, naming it)."""
        new = []
        for p in paths:
            rel = self.rel(p)
            if rel in self.manifest["files"] or rel in self.manifest["checkpoints"] or rel in new:
                continue
            full = self.path / rel
            if full.exists() and not toolkit_file(full):
                raise InputError("a file of this name exists in the run folder and was not written by dampm-kratos: "
                                 "it is not replaced", file=full, field="--out",
                                 fix="move or rename it, or give another --out folder")
            new.append(rel)
        if new:
            self.manifest["files"].extend(new)
            self.write()

    def add_checkpoint(self, path):
        rel = self.rel(path)
        chain = self.manifest["checkpoints"]
        if rel in chain:
            chain.remove(rel)
        chain.append(rel)
        if rel in self.manifest["files"]:
            self.manifest["files"].remove(rel)
        self.write()

    def prune(self, keep: int) -> list[Path]:
        """Delete the oldest checkpoints of this run's chain beyond the newest ``keep`` (0: keep all)."""
        chain = self.manifest["checkpoints"]
        if not keep or len(chain) <= keep:
            return []
        old, chain[:] = chain[:-keep], chain[-keep:]
        self.write()
        gone = []
        for r in old:
            p = self.path / r
            p.unlink(missing_ok=True)
            gone.append(p)
        return gone

    def finish(self, *, status: str, exit_code: int, time=None, step=None):
        seg = self.manifest["segments"][-1]
        seg.update(status=status, exit_code=int(exit_code), ended=_now(), time=time, step=step)
        self.write()

    def chain(self) -> list[Path]:
        return [self.path / r for r in self.manifest["checkpoints"]]
