"""Atomic file writes: a temporary file beside the target, renamed over it only once it is complete.

A reader never sees half a file, and a failed write leaves the previous file (or no file) in place.
"""
from __future__ import annotations

import contextlib
import os
import uuid
from pathlib import Path

from .errors import Deep4DError


@contextlib.contextmanager
def atomic_open(path, mode: str = "wb", *, fsync: bool = False, **kwargs):
    """``with atomic_open(path, "w", encoding="utf-8") as f: ...`` writes ``path`` atomically.

    The temporary file (``.<name>.<pid>.<random>.tmp`` in the same folder, so the rename stays on one file
    system) is removed when the block raises; an OSError becomes a Deep4DError naming ``path``.
    ``fsync`` flushes the data to disk before the rename (for small files that describe others).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, mode, **kwargs) as f:
            yield f
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(e, OSError):
            raise Deep4DError(f"{path}: cannot write ({e.strerror or e})") from None
        raise
