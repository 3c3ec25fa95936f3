"""The study's stage engine: a stage cache keyed by a hash of its config, one lock per stage folder, a clock that
counts every process that worked on a stage, and the archive of the stages' small files.

A stage ``name`` with config ``c`` lives in ``<out>/<name>-<config_hash(c)>``; ``DONE.json`` there marks it finished
and holds its record (config, result, seconds). A finished stage with the same hash is skipped; a changed config
runs again into a new folder. The archive (``archive_dir``) keeps each stage folder's records, logs and episode
rows, so a fresh run folder restores them and skips what is done. ``benchmarks.study_pipeline.Study`` runs the
study's stages on it.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import threading
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping

try:
    import fcntl  # POSIX: per-stage locks (StageEngine._stage_lock)
except ImportError:  # Windows: one process per run folder is then the user's to keep
    fcntl = None

from carlalite_env.atomic import atomic_path, is_temporary, write_text

ARCHIVE_SUFFIXES = (".json", ".jsonl", ".csv", ".md")  # a stage folder's small files (records, logs, rows)
CLOCK_EVERY_S = 30.0  # [s] how often a stage's clock file is rewritten (what a kill loses at most)


def config_hash(config: Mapping[str, Any]) -> str:
    """The stage folder's key: 10 hex digits of the config's sha256 (keys sorted, so dict order does not count)."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:10]


def portable(d: Mapping[str, Any]) -> Dict[str, Any]:
    """A config without machine paths (weights are named by their sha256), so a stage's hash is the same on
    another machine or checkout."""
    return {k: v for k, v in d.items() if k != "weights"}


@contextlib.contextmanager
def _clock(d: Path):
    """Keeps ``d/seconds-<pid>-<start>.json`` (archived with the stage) at this process's time inside the stage,
    rewritten every CLOCK_EVERY_S, so a stage that was killed and resumed, in the same run folder or in one restored
    from the archive, records the time of every process that worked on it (``_clocked_seconds``), not only the
    last one's (at most CLOCK_EVERY_S lost per kill)."""
    t0, stop = time.time(), threading.Event()
    path = d / f"seconds-{os.getpid()}-{int(t0)}.json"

    def tick():
        while not stop.wait(CLOCK_EVERY_S):
            write_text(path, f"{time.time() - t0:.1f}")

    write_text(path, "0.0")
    th = threading.Thread(target=tick, daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join()
        write_text(path, f"{time.time() - t0:.1f}")


def _clocked_seconds(d: Path) -> float:
    return sum(float(f.read_text() or 0) for f in d.glob("seconds-*.json") if not is_temporary(f))


class StageEngine:
    """Runs (and resumes) stages in the run folder ``out``; ``archiving``: copy each stage's small files to
    ``archive_dir`` as they are made. ``stage_log`` lists the stages met, in order, with their seconds."""

    def __init__(self, *, out: str | os.PathLike, archive_dir: str | os.PathLike, archiving: bool = False,
                 log: Callable[[str], None] = print):
        self.out = Path(out)
        self.archive_dir = Path(archive_dir)
        self.archiving, self.log = archiving, log
        self.stage_log: List[Dict[str, Any]] = []
        self._stages: Dict[str, tuple] = {}
        self._rebuilt: set = set()  # stage folders run again in this process (rebuild_stage)
        self._held: set = set()  # stage folders whose lock this process holds (_stage_lock)

    # -------------------------------------------------------------------------------------------- stages
    def run_stage(self, name: str, config: Mapping[str, Any], fn: Callable[[Path], Any], *,
                  wait: bool = True) -> Dict[str, Any] | None:
        """Run ``fn(folder)`` unless ``name-hash(config)/DONE.json`` exists; returns that stage's record."""
        h = config_hash(config)
        d = self.out / f"{name}-{h}"
        done = d / "DONE.json"
        self._stages[d.name] = (name, config, fn)  # how to rebuild it (rebuild_stage)
        with self._stage_lock(d.name, wait=wait) as held:
            return self._run_stage_locked(name, config, fn, h=h, d=d, done=done) if held else None

    @contextlib.contextmanager
    def _stage_lock(self, folder: str, *, wait: bool = True):
        """One process at a time per stage folder: a second ``python -m benchmarks.study`` (or a helper script) on
        the same run folder waits here, then finds the stage done instead of writing the same rows twice. With
        ``wait=False`` it yields False at once instead of waiting, so the caller can do other work first."""
        if folder in self._held or fcntl is None:  # a stage this process is already inside (or no POSIX locks)
            yield True
            return
        self.out.mkdir(parents=True, exist_ok=True)
        with open(self.out / f".{folder}.lock", "a") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                if not wait:
                    self.log(f"[study] {folder}: another process is running this stage; coming back to it later")
                    yield False
                    return
                self.log(f"[study] {folder}: another process is running this stage; waiting for it to finish")
                fcntl.flock(f, fcntl.LOCK_EX)
            self._held.add(folder)
            try:
                yield True
            finally:
                self._held.discard(folder)
                fcntl.flock(f, fcntl.LOCK_UN)

    def _run_stage_locked(self, name: str, config: Mapping[str, Any], fn: Callable[[Path], Any], *, h: str, d: Path,
                          done: Path) -> Dict[str, Any]:
        if done.is_file():
            rec = json.loads(done.read_text())
            self.log(f"[study] {name}: done already ({d.name}, {rec['seconds']:.0f} s when run)")
            self.stage_log.append({"stage": name, "folder": d.name, "seconds": rec["seconds"], "cached": True,
                                   "every_process": "seconds_last_process" in rec})
            return rec
        d.mkdir(parents=True, exist_ok=True)
        write_text(d / "config.json", json.dumps(config, indent=1, sort_keys=True, default=str))
        self.log(f"[study] {name}: running in {d}")
        t0 = time.time()
        with _clock(d):
            result = fn(d)
        rec = {"stage": name, "hash": h, "folder": d.name, "config": config, "result": result,
               "seconds": round(_clocked_seconds(d), 1), "seconds_last_process": round(time.time() - t0, 1)}
        write_text(done, json.dumps(rec, indent=1, sort_keys=True, default=str))
        if self.archiving:
            self.archive()
        self.stage_log.append({"stage": name, "folder": d.name, "seconds": rec["seconds"], "cached": False,
                               "every_process": True})
        return rec

    def rebuild_stage(self, folder: str, why: str = "an evaluation needs its agent files") -> Dict[str, Any]:
        """Run a finished stage again from its seeds: what a run folder restored from the archive does when an
        evaluation still needs an agent file that the archive does not keep (fine-tuned agents, ~50 MB each). The
        old folder is kept aside as ``<folder>.stale-<time>``."""
        name, config, fn = self._stages[folder]
        self._rebuilt.add(folder)
        d = self.out / folder
        if d.is_dir():
            d.rename(d.with_name(f"{folder}.stale-{int(time.time())}"))
        self.log(f"[study] {name}: {why}, which the run folder lacks (the archive does not keep them): running "
                 f"it again from its seeds into {d}")
        return self.run_stage(name, config, fn)

    # -------------------------------------------------------------------------------------------- archive
    def archive_files(self, stage: Path) -> List[Path]:
        """The small files of a stage folder that the archive keeps: its records, logs, episode rows and
        frozen-mode head files (not demos, features, full agent files or training states); a training stage's only
        once it is done, an evaluation's as its rows come."""
        if not (stage / "DONE.json").is_file() and not stage.name.startswith(("eval-", "final-")):
            return []  # a training stage's logs are of no use without its frames and states: kept once it is done
        out = [f for f in stage.iterdir() if f.is_file() and f.suffix in ARCHIVE_SUFFIXES and not is_temporary(f)]
        return sorted(out + list(stage.glob("agents/round_*/head.pt")))

    def archive(self) -> int:
        """Copy every stage folder's small files to ``archive_dir`` (what ``restore`` fills an empty run folder
        from, in a fresh clone). Returns the number of files written."""
        n = 0
        for stage in sorted(p for p in self.out.glob("*-*") if p.is_dir() and ".stale-" not in p.name):
            for f in self.archive_files(stage):
                dst = self.archive_dir / f.relative_to(self.out)
                a, b = f.stat(), dst.stat() if dst.is_file() else None
                if b is not None and (b.st_size, b.st_mtime_ns) == (a.st_size, a.st_mtime_ns):
                    continue  # copied already (copy2 keeps the time): no re-reading of heads every 12 episodes
                with atomic_path(dst) as tmp:
                    shutil.copy2(f, tmp)
                n += 1
        return n

    def restore(self) -> int:
        """Copy archived files that this run folder lacks (or holds fewer episode rows of) into it, so that
        finished stages are skipped and a half-done evaluation goes on. Returns the number copied."""
        n = 0
        if not self.archive_dir.is_dir():
            return 0
        for f in sorted(self.archive_dir.rglob("*")):
            if not f.is_file() or is_temporary(f):
                continue
            dst = self.out / f.relative_to(self.archive_dir)
            fewer = (dst.is_file() and f.name.endswith(".episodes.jsonl")
                     and dst.read_text().count("\n") < f.read_text().count("\n"))
            if dst.is_file() and not fewer:
                continue
            dst.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(dst) as tmp:
                shutil.copyfile(f, tmp)
            n += 1
        if n:
            self.log(f"[study] restored {n} files from {self.archive_dir}")
        return n
