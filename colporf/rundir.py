"""The run folder beside OUT_DIR: one writer per output, checkpoints for ``--resume``, clean stops.

A refinement can run for an hour on a user's only copy of a project, so everything it writes
goes to one hidden folder next to the output, and the output appears whole at the end::

    PARENT/.NAME.colporf/
        lock          flock()ed by the run that owns the folder, with its pid: a second run on
                      the same output stops at once; after a crash (even kill -9) the kernel
                      drops the lock, and the next run finds the folder stale
        inputs.json   what the checkpoints belong to: settings, versions, input fingerprints
        work/         the private COLMAP workspace (rebuilt at every start: seconds)
        feature/      the feature stage: its denser database while it grows (extraction and
                      matching skip what it already holds), its result once complete
        joint.pt      the joint optimisation's state, every ``checkpoint_every`` seconds and at a stop
        staging/      OUT_DIR being assembled, moved into place at the end
        old/          the previous OUT_DIR during an ``--overwrite`` swap (restored if a crash
                      left OUT_DIR missing)

On success the folder is removed; on an error too (nothing half-done is kept); on SIGINT or
SIGTERM the checkpoints stay for ``--resume``.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import shutil
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from . import ColporfError, __version__, logger


class Interrupted(BaseException):
    """SIGINT or SIGTERM arrived; ``kept`` says what stays for ``--resume``. A BaseException, like
    KeyboardInterrupt, so that no ``except Exception`` around a COLMAP call turns it into an error."""

    def __init__(self, signum: int, kept: str = ""):
        super().__init__(signal.Signals(signum).name)
        self.signum, self.kept = signum, kept

    @property
    def exit_code(self) -> int:
        return 128 + self.signum  # the shell's convention: 130 for SIGINT, 143 for SIGTERM


class StopSignals:
    """While entered (main thread only), SIGINT and SIGTERM raise :class:`Interrupted`, except
    inside :meth:`deferred`: there the first one is only recorded (:meth:`requested`), so a
    training iteration or the final swap is never cut in half. A second signal raises at once."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self._pending: int | None = None
        self._depth = 0
        self._saved: dict[int, Any] = {}

    def __enter__(self) -> "StopSignals":
        if threading.current_thread() is threading.main_thread():
            self._saved = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc: object) -> None:
        for s, handler in self._saved.items():
            signal.signal(s, handler)

    def _handle(self, signum: int, frame: object) -> None:
        if self._depth and self._pending is None:
            self._pending = signum
            logger.warning("%s: stopping after the current step", signal.Signals(signum).name)
            return
        raise Interrupted(signum)

    def requested(self) -> int | None:
        """The signal that asked to stop, if any."""
        return self._pending

    @contextmanager
    def deferred(self, raise_after: bool = True) -> Iterator[None]:
        """Signals wait until the block ends; then the first one raises (unless not ``raise_after``:
        a stop asked for while the output was being moved into place comes too late to matter)."""
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
        if raise_after and not self._depth and self._pending is not None:
            raise Interrupted(self._pending)


def atomic_write(path: Path, write) -> None:
    """``write(tmp_path)``, synced, then renamed over ``path``: a stop or crash at any moment
    leaves the old file or the new one, never a torn one."""
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def torch_save(obj: object, path: Path) -> None:
    """``torch.save`` through :func:`atomic_write`, into a file we close: torch's own writer keeps a
    file it failed to finish (a full disk) open, and its space taken, until the process ends."""
    import torch  # only where a torch state is written: the lock and fingerprint need no torch

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            torch.save(obj, f)

    atomic_write(path, write)


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def fingerprint(settings: dict, device: str, sparse_dir: Path, images_dir: Path, database: Path,
                image_names: list[str]) -> dict:
    """What a checkpoint is valid for: the settings, the colporf version, the model's bytes, and
    the database's and images' sizes and modification times (hashing gigabytes of photos at every
    start would cost more than it protects)."""
    def stat(p: Path) -> list[int] | None:
        return [p.stat().st_size, p.stat().st_mtime_ns] if p.is_file() else None

    images = hashlib.sha256()
    for name in sorted(image_names):
        images.update(json.dumps([name, stat(images_dir / name)]).encode())
    return {
        "colporf": __version__, "settings": settings, "device": device,
        "model": {p.name: _file_digest(p) for p in sorted(sparse_dir.iterdir()) if p.is_file()},
        "database": [stat(database), stat(database.with_name(database.name + "-wal"))],
        "images": images.hexdigest(),
    }


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def differences(old: dict, new: dict) -> list[str]:
    """What changed between two fingerprints, in words (settings by name)."""
    what = {"colporf": "the colporf version", "device": "the device", "model": "the model files",
            "database": "the database", "images": "the images"}
    out = []
    a, b = _flat(old.get("settings", {})), _flat(new["settings"])
    out += [f"{k} {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
    out += [what[k] for k in what if old.get(k) != new[k]]
    return out


class RunDir:
    """The hidden run folder of one output; see the module docstring."""

    def __init__(self, out_dir: Path):
        self.out = out_dir
        self.root = out_dir.parent / f".{out_dir.name}.colporf"
        self.work, self.feature, self.staging = self.root / "work", self.root / "feature", self.root / "staging"
        self.joint = self.root / "joint.pt"
        self._lock_fd: int | None = None
        self._made: list[Path] = []  # parent folders this run created (removed again if nothing is written)
        self._prepared = False
        self.stale_pid: str | None = None

    def acquire(self) -> None:
        """Take the output's lock, or stop with one line if another run holds it. A folder left by a
        run that is gone (its lock free) is noted in ``stale_pid``; an interrupted ``--overwrite``
        swap that left no OUT_DIR gets the old one back."""
        if self.out.parent.exists() and not self.out.parent.is_dir():
            raise ColporfError(f"cannot create the run folder {self.root}: {self.out.parent} is not a folder")
        try:
            self._made = [p for p in (self.out.parent, *self.out.parent.parents) if not p.exists()]
            self.out.parent.mkdir(parents=True, exist_ok=True)
            while True:
                self.root.mkdir(exist_ok=True)
                fd = os.open(self.root / "lock", os.O_RDWR | os.O_CREAT, 0o644)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    owner = os.read(fd, 200).decode(errors="replace").split()
                    os.close(fd)
                    raise ColporfError(
                        f"output {self.out} is being written by another colporf run (pid"
                        f" {owner[0] if owner else '?'}{' on ' + owner[1] if len(owner) > 1 else ''}); wait for it"
                        " to finish or choose another output folder") from None
                try:  # the owner may have finished and removed the folder between our open and lock
                    same = os.fstat(fd).st_ino == os.stat(self.root / "lock").st_ino
                except FileNotFoundError:
                    same = False
                if same:
                    break
                os.close(fd)
            previous = os.read(fd, 200).decode(errors="replace").split()
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()} {socket.gethostname()} {time.strftime('%Y-%m-%dT%H:%M:%S')}\n".encode(), 0)
        except OSError as e:
            raise ColporfError(f"cannot create the run folder {self.root}: {e.strerror or e}") from None
        self._lock_fd = fd
        if any(p.name != "lock" for p in self.root.iterdir()):
            self.stale_pid = previous[0] if previous else "?"
        old = self.root / "old"
        if old.is_dir() and not self.out.exists():
            os.replace(old, self.out)
            logger.warning("restored %s, which an interrupted --overwrite had moved aside", self.out)

    def prepare(self, fp: dict, resume: bool) -> bool:
        """Keep the checkpoints of a stale run of the same inputs and settings if ``resume``
        (refuse one of other inputs or settings), else clear them; rebuild ``work`` and
        ``staging``. Returns whether checkpoints were kept."""
        keep = False
        if self.stale_pid is not None:
            try:
                old = json.loads((self.root / "inputs.json").read_text())
            except (OSError, ValueError):
                old = None
            if resume and old is not None:
                diff = differences(old, json.loads(json.dumps(fp)))  # tuples compare as the lists JSON gives
                if diff:
                    raise ColporfError(
                        f"--resume: the interrupted run of {self.out} was for other inputs or settings"
                        f" ({'; '.join(diff[:6])}{'; ...' if len(diff) > 6 else ''}); rerun without --resume to"
                        " start again")
                keep = True
                logger.info("resuming the run of %s that stopped (pid %s)", self.out, self.stale_pid)
            else:
                logger.warning("removed what an earlier run of %s (pid %s, no longer running) left in %s%s", self.out,
                               self.stale_pid, self.root, "" if resume else "; --resume continues such a run instead")
        elif resume:
            logger.info("--resume: no interrupted run of %s found; starting from the beginning", self.out)
        for p in self.root.iterdir():
            if p.name != "lock" and not (keep and p.name in ("feature", "joint.pt")):
                _remove(p)
        self._prepared = True
        self.work.mkdir()
        self.staging.mkdir()
        atomic_write(self.root / "inputs.json", lambda t: t.write_text(json.dumps(fp, indent=1)))
        return keep

    def publish(self, stop: StopSignals) -> None:
        """Move the complete staging folder into place (replacing OUT_DIR if it exists); not cut by a signal."""
        with stop.deferred(raise_after=False):
            if self.out.exists():
                os.replace(self.out, self.root / "old")
                os.replace(self.staging, self.out)
                shutil.rmtree(self.root / "old")
            else:
                os.replace(self.staging, self.out)

    def close(self, keep_checkpoints: bool) -> str:
        """Release the output: remove the folder, or keep only its checkpoints (and the lock file
        with our pid, which marks them stale once we are gone). Returns what was kept, in words."""
        if self._lock_fd is None:
            return ""
        if not self._prepared and self.stale_pid is not None:  # stopped before deciding about a stale run's
            os.close(self._lock_fd)  # checkpoints (a refused --resume): they stay as they were
            self._lock_fd = None
            return ""
        kept = []
        if keep_checkpoints:
            if (self.feature / "result.pkl").is_file():
                kept.append("the feature stage")
            else:
                if (self.feature / "database_dense.db").is_file():
                    kept.append("the denser features matched so far")
                if (self.feature / "database_ka.db").is_file():
                    kept.append("the adjusted keypoints")
                if (self.feature / "user_tracks" / "database_ka.db").is_file():
                    kept.append("the adjusted keypoints of the database's own matches")
            if self.joint.is_file():
                kept.append("the joint optimisation's last checkpoint")
        for p in self.root.iterdir():
            if p.name != "lock" and not (kept and p.name in ("feature", "joint.pt", "inputs.json")):
                _remove(p)
        if not kept:
            (self.root / "lock").unlink(missing_ok=True)  # while we hold it: a waiting run retries on a new one
            for p in [self.root] + ([] if self.out.exists() else self._made):
                try:
                    p.rmdir()
                except OSError:
                    break
        os.close(self._lock_fd)
        self._lock_fd = None
        return ", ".join(kept)


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        try:
            p.unlink()
        except OSError as e:
            if e.errno != errno.ENOENT:
                raise


T = TypeVar("T")


def check_overlap(out: Path, inputs: list[Path]) -> None:
    """An output inside an input (or around it) would be written into what is being read."""
    for p in inputs:
        r, o = p.resolve(), out.resolve()
        if r == o or o in r.parents or r in o.parents:
            raise ColporfError(f"output {out} overlaps the input {p}; choose another folder")


def disk_full(path: Path, margin: int = 1 << 20) -> bool:
    """Whether the file system of ``path`` has (almost) no space left: COLMAP reports a full disk
    as a plain write or SQLite failure."""
    try:
        return shutil.disk_usage(path).free < margin
    except OSError:
        return False


def produce(out_dir: Path, overwrite: bool, fp: dict, build: Callable[[RunDir, StopSignals, bool], T],
            resume: bool = False) -> T:
    """Write ``out_dir`` whole or not at all: ``build(run, stop, resumed)`` assembles it in
    ``run.staging`` (and may keep checkpoints in the run folder), then it is moved into place.

    A stop (SIGINT/SIGTERM) raises :class:`Interrupted` saying what was kept for ``resume``; any
    error removes the run folder, and a full disk or an unwritable output becomes one line."""
    run = RunDir(out_dir)
    with StopSignals() as stop:
        run.acquire()
        try:
            if out_dir.exists() and not overwrite:
                raise ColporfError(f"output {out_dir} already exists (use --overwrite to replace it)")
            result = build(run, stop, run.prepare(fp, resume))
            run.publish(stop)
        except (Interrupted, KeyboardInterrupt) as e:
            kept = run.close(keep_checkpoints=True)
            raise Interrupted(getattr(e, "signum", signal.SIGINT), f"{out_dir} was not written; " + (
                f"kept for --resume (in {run.root}): {kept}" if kept else "nothing was kept")) from None
        except BaseException as e:
            full = isinstance(e, Exception) and disk_full(run.root)  # whatever hit it (COLMAP, SQLite, torch), and
            run.close(keep_checkpoints=False)  # however it said so (a failed triangulation, a torn file)
            if full:
                reason = str(e).strip().splitlines()[-1][:120] if str(e).strip() else type(e).__name__
                raise ColporfError(f"no space left on the device of {out_dir.parent} ({reason}); nothing was"
                                   " written") from None
            if isinstance(e, OSError):
                raise ColporfError(f"{e.strerror or e}: {e.filename or out_dir}; nothing was written") from None
            raise
        run.close(keep_checkpoints=False)
    return result
