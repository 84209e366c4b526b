"""One training at a time in a model folder: a lock file beside MODEL_DIR.

``.<MODEL_DIR name>.train.lock`` in MODEL_DIR's parent (beside it, not inside: the finished model is swapped
into place by renaming folders, which would carry a lock inside along).  It is created atomically
(``O_CREAT | O_EXCL``) and holds JSON: ``{"pid", "host", "started" (UTC), "command"}``.  A second training
into the same folder is refused with a Deep4DError naming the holder.  The lock is stale, and taken over,
when its process is not alive on this host (killed, machine restarted): a lock held from another host is
never broken here.  It is removed on every way out of the training (finished, failed, cancelled); under
torchrun only rank 0 takes it (the other ranks never write).  Creating it is also the first write into
MODEL_DIR's parent, so a read-only place fails here, before training, not when the model is written.

Within one process the lock is re-entrant (``train`` takes it, then the part's own training function).
"""
from __future__ import annotations

import contextlib
import json
import os
import platform
import sys
import time
import uuid
from pathlib import Path

from ..core.errors import Deep4DError
from ..core.fileio import WriteError, _reason, pid_alive

SUFFIX = ".train.lock"
_held: dict = {}          # lock path -> how many times this process holds it


def lock_path(model_dir) -> Path:
    model_dir = Path(model_dir)
    return model_dir.parent / f".{model_dir.name}{SUFFIX}"


def _read(path: Path):
    """The lock's JSON, None when it cannot be read (gone, or half written), never raises."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _stale(holder, path: Path) -> bool:
    if holder is None:
        # Unreadable: being written this instant, or left half written by a process that died; a lock file
        # is written in one call right after it is created, so one older than a few seconds is stale.
        try:
            return time.time() - path.stat().st_mtime > 10
        except OSError:
            return True
    if holder.get("host") != platform.node():
        return False
    try:
        pid = int(holder.get("pid"))
    except (TypeError, ValueError):
        return True
    return pid == os.getpid() or not pid_alive(pid)      # our own pid, not held by us: a leftover of ours


def _cannot_write(model_dir: Path, reason: str) -> WriteError:
    return WriteError(f"{model_dir}: cannot write here ({reason}); choose a model folder in a place you can write "
                      "to", model_dir, reason)


def _make_parent(folder: Path, model_dir: Path) -> None:
    if folder.is_dir():
        return
    above = next((p for p in (folder, *folder.parents) if os.path.lexists(p)), None)
    if above is not None and not above.is_dir():
        raise _cannot_write(model_dir, f"{above} is a file, not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise _cannot_write(model_dir, _reason(e)) from None


def _create(path: Path, model_dir: Path) -> bool:
    """Create the lock; False when it exists already."""
    record = {"pid": os.getpid(), "host": platform.node(),
              "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "command": " ".join(sys.argv)[:300]}
    _make_parent(path.parent, model_dir)
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    except OSError as e:
        raise _cannot_write(model_dir, _reason(e)) from None
    try:
        os.write(fd, (json.dumps(record) + "\n").encode("utf-8"))
    except OSError as e:
        with contextlib.suppress(OSError):
            os.unlink(path)
        raise _cannot_write(model_dir, _reason(e)) from None
    finally:
        os.close(fd)
    return True


def _break(path: Path, holder) -> None:
    """Remove a stale lock, unless another process replaced it meanwhile (moved aside, then checked)."""
    aside = path.with_name(f"{path.name}.stale-{uuid.uuid4().hex[:8]}")
    try:
        os.rename(path, aside)
    except OSError:
        return                          # gone already (another process broke it first)
    if _read(aside) == holder or holder is None:
        with contextlib.suppress(OSError):
            os.unlink(aside)
    else:                               # a fresh lock was taken between our read and the rename: put it back
        with contextlib.suppress(OSError):
            os.rename(aside, path)


def acquire(model_dir) -> Path:
    """Take MODEL_DIR's lock (re-entrant in one process); a Deep4DError names the holder when another live
    training has it.  Returns the lock's path."""
    model_dir = Path(model_dir)
    path = lock_path(model_dir)
    key = str(path)
    if _held.get(key):
        _held[key] += 1
        return path
    for _ in range(3):
        if _create(path, model_dir):
            _held[key] = 1
            return path
        holder = _read(path)
        if not _stale(holder, path):
            who = "another training" if holder is None else \
                f"another training (pid {holder.get('pid')} on {holder.get('host')}, since {holder.get('started')})"
            raise Deep4DError(f"{model_dir}: {who} is writing this model folder; wait for it to finish or cancel "
                              f"it (its lock: {path})")
        _break(path, holder)
    raise Deep4DError(f"{model_dir}: cannot take the training lock {path}; try again")


def release(model_dir) -> None:
    path = lock_path(Path(model_dir))
    key = str(path)
    n = _held.get(key, 0)
    if n > 1:
        _held[key] = n - 1
        return
    _held.pop(key, None)
    holder = _read(path)
    if holder is not None and holder.get("pid") == os.getpid() and holder.get("host") == platform.node():
        with contextlib.suppress(OSError):
            os.unlink(path)


@contextlib.contextmanager
def held(model_dir, rank: int = 0):
    """``with held(MODEL_DIR):`` the training inside holds the lock (rank 0 only; other ranks take none)."""
    if rank != 0:
        yield
        return
    acquire(model_dir)
    try:
        yield
    finally:
        release(model_dir)
