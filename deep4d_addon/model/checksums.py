"""Which capture a model was trained on: the checksum of a capture's files, each sequence's digest, the
digest of the triangles, and the check drive and Load Model make (hashed once, then known by the files'
stamps in the user's cache).

numpy only; model.json keeps these as ``capture.checksum``, ``capture.sequences[i].digest`` and
``capture.topology`` (see :mod:`deep4d_addon.model.modelfile`).
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from ..core.errors import Deep4DError


def _hash_file(h, path: Path, chunk: int = 1 << 22) -> None:
    h.update(path.name.encode())
    h.update(str(path.stat().st_size).encode())
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                break
            h.update(block)


def capture_checksum(capture) -> str:
    """sha256 over capture.json, topology.npz and every sequence's vertices/joints/rotations files."""
    h = hashlib.sha256()
    root = Path(capture.root)
    for name in ("capture.json", "topology.npz"):
        _hash_file(h, root / name)
    for s in capture.sequences:
        for kind in ("vertices", "joints", "rotations"):
            p = root / s.name / f"{kind}.npy"
            if p.is_file():
                h.update(s.name.encode())
                _hash_file(h, p)
    return h.hexdigest()


def _checksum_files(capture) -> list:
    """The files :func:`capture_checksum` reads, in its order."""
    root = Path(capture.root)
    files = [root / "capture.json", root / "topology.npz"]
    for s in capture.sequences:
        files += [p for kind in ("vertices", "joints", "rotations") if (p := root / s.name / f"{kind}.npy").is_file()]
    return files


def _stamps(files) -> list:
    """Each file's (name, size, mtime_ns, ctime_ns, inode, device): a rewrite, a copy over it or a restored
    modification time (which sets ctime) changes it."""
    out = []
    for p in files:
        st = os.stat(p)
        out.append([os.path.realpath(p), st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino, st.st_dev])
    return out


_VERIFIED: dict = {}                 # this process: (checksum, capture root) -> stamps hashed as trained
VERIFIED_JSON = "verified_captures.json"
_VERIFIED_KEEP = 64


def _verified_file() -> Path | None:
    from ..core.fileio import cache_dir
    folder = cache_dir()
    return None if folder is None else folder / VERIFIED_JSON


def _recorded_stamps(key: str):
    if key in _VERIFIED:
        return _VERIFIED[key]
    path = _verified_file()
    if path is None or not path.is_file():
        return None
    try:
        from ..core.fileio import read_json
        entry = read_json(path, what="cache of verified captures").get(key)
    except Deep4DError:
        return None
    return entry if isinstance(entry, list) else None


def _record_stamps(key: str, stamps: list) -> None:
    _VERIFIED[key] = stamps
    path = _verified_file()
    if path is None:
        return
    from ..core.fileio import read_json, write_json_atomic
    try:
        data = read_json(path, what="cache of verified captures") if path.is_file() else {}
    except Deep4DError:
        data = {}
    data.pop(key, None)
    data[key] = stamps
    data = dict(list(data.items())[-_VERIFIED_KEEP:])
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, data)
    except (OSError, Deep4DError):
        pass                          # a cache only: the next call hashes again


def check_trained_capture(model, capture) -> None:
    """Raise a Deep4DError when ``capture``'s files are not those ``model`` was trained on (model.json's
    ``capture.checksum``), what Load Model refuses too.  Cheap after the first time: the files are hashed once,
    and their stamps (size, mtime, ctime, inode) recorded in the user's cache (:func:`fileio.cache_dir`);
    while every stamp is the same, nothing is hashed again.  A model recording no checksum (older folders)
    is checked by :meth:`ModelFolder.check_capture` alone."""
    model.check_capture(capture)
    recorded = model.manifest["capture"].get("checksum")
    if not recorded:
        return
    files = _checksum_files(capture)
    key = f"{recorded}:{os.path.realpath(capture.root)}"
    try:
        before = _stamps(files)
    except OSError as e:
        raise Deep4DError(f"{capture.root}: unreadable ({e})") from None
    if _recorded_stamps(key) == before:
        return
    if capture_checksum(capture) != recorded:
        raise Deep4DError(f"{model.path}: model trained on another capture than {capture.root} (the checksum of its "
                          "files differs: another capture of the same body, or this one changed since); train "
                          "it on this capture")
    try:
        if _stamps(files) == before:           # unchanged while hashed
            _record_stamps(key, before)
    except OSError:
        pass


def sequence_digests(capture) -> dict:
    """{sequence: sha256 over its vertices/joints/rotations files}: which sequences of a capture are the ones
    a model was trained on (model.json: ``capture.sequences[i].digest``) when the capture as a whole changed."""
    root = Path(capture.root)
    out = {}
    for s in capture.sequences:
        h = hashlib.sha256()
        for kind in ("vertices", "joints", "rotations"):
            p = root / s.name / f"{kind}.npy"
            if p.is_file():
                _hash_file(h, p)
        out[s.name] = h.hexdigest()
    return out


def topology_digest(faces: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(faces, dtype=np.int32).tobytes()).hexdigest()
