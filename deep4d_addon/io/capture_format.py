"""The Deep4D capture folder's layout and the rules that make one valid: what the reader refuses and the
writer never writes.

Layout (schema version 1; readers ignore keys they don't know, writers keep the ones listed here)::

    CAPTURE/
      capture.json            {"format": "deep4d-capture", "version": 1, "fps": 30.0, "units": "m",
                               "joints": [names], "parents": [index or -1], "texture_size": [w, h],
                               "sequences": [{"name": "walk", "frames": 120}, ...], ...}
      topology.npz            faces (F, 3) int32 triangles; uv (F, 3, 2) float32 per face corner
      <sequence>/vertices.npy (T, V, 3) float32, world space, metres, Z up
      <sequence>/joints.npy   (T, J, 3) float32, world space
      <sequence>/rotations.npy  optional (T, J, 4) float32 world joint rotations (w, x, y, z)
      <sequence>/textures/000000.png ...   one 8-bit RGB image per frame

The checks here (:func:`check_meta` for capture.json, :func:`check_topology`, :func:`check_landmarks`,
:func:`check_texture_pixels`, the sequence-name rules) are the ones :mod:`.capture` applies when it reads and
:mod:`.capture_writer` applies to what it is about to write, so a writer never writes a capture the reader
refuses.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from ..core import checks
from ..core.errors import Deep4DError

FORMAT = "deep4d-capture"
VERSION = 1
CAPTURE_JSON = "capture.json"
TOPOLOGY = "topology.npz"
TEXTURE_DIR = "textures"
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")


def texture_name(frame: int) -> str:
    return f"{frame:06d}.png"


def check_sequence_name(name: str) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name) or name.lower() in (TEXTURE_DIR.lower(),):
        raise Deep4DError(f"sequence name {name!r}: use letters, digits, '_', '-' or '.', starting with a "
                          "letter or digit (at most 64 characters)")
    return name


def same_name_but_case(name: str, taken) -> str | None:
    """The name in ``taken`` that ``name`` equals ignoring case, or None.  A sequence is a folder, and on the
    case-insensitive disks of Windows and macOS ``walk`` and ``WALK`` are one folder: such names are refused
    wherever they meet, whatever this disk does (the check never asks the disk)."""
    key = name.casefold()
    return next((t for t in taken if t.casefold() == key), None)


def case_clash(name: str, other: str) -> str:
    return (f"sequence {name!r} differs from {other!r} only in case (one folder on Windows and macOS disks); "
            "choose another name")


@dataclass
class SequenceInfo:
    name: str
    frames: int

    def to_json(self) -> dict:
        return {"name": self.name, "frames": int(self.frames)}


def first_nonfinite_frame(arr: np.ndarray, chunk: int = 256):
    """Index of the first frame holding NaN/inf, or None; reads ``arr`` (a :class:`.frame_array.FrameArray`) in
    chunks."""
    for start in range(0, arr.shape[0], chunk):
        block = np.asarray(arr[start:start + chunk])
        ok = np.isfinite(block).reshape(block.shape[0], -1).all(axis=1)
        if not ok.all():
            return start + int(np.argmin(ok))
    return None


def check_texture_pixels(pixels: np.ndarray, path, size) -> None:
    if pixels.dtype != np.uint8:
        raise Deep4DError(f"{path}: {pixels.dtype.itemsize * 8}-bit texture; textures must be 8-bit RGB")
    if pixels.ndim != 3 or pixels.shape[2] != 3:
        chans = 1 if pixels.ndim == 2 else pixels.shape[2]
        raise Deep4DError(f"{path}: texture has {chans} channel(s); textures must be 8-bit RGB")
    if (pixels.shape[1], pixels.shape[0]) != tuple(size):
        raise Deep4DError(f"{path}: texture is {pixels.shape[1]}x{pixels.shape[0]}, capture.json says "
                          f"{size[0]}x{size[1]}")


def check_landmarks(meta, num_vertices: int, path) -> None:
    """A landmark capture's ``landmarks``: one vertex index per joint, each in 0..V-1."""
    lm = meta.get("landmarks")
    if not lm:
        return
    if (not isinstance(lm, list) or len(lm) != len(meta["joints"])
            or not all(isinstance(i, int) and not isinstance(i, bool) for i in lm)):
        raise Deep4DError(f"{path}: field 'landmarks' must list one vertex index per joint")
    checks.check_index_range(np.asarray(lm), num_vertices, f"{path}", item="landmark")


def check_meta(meta, path, *, partial: bool = False) -> None:
    """What the reader refuses in ``capture.json``; ``partial`` (a writer, before any sequence is added)
    leaves out the sequences."""
    checks.check_format(meta, path, format=FORMAT, version=VERSION, what="capture")
    for key in ("fps", "joints", "parents", "texture_size", "sequences"):
        if key not in meta:
            raise Deep4DError(f"{path}: field {key!r} missing")
    if not isinstance(meta["fps"], (int, float)) or not math.isfinite(meta["fps"]) or not meta["fps"] > 0:
        raise Deep4DError(f"{path}: field 'fps' must be a finite positive number")
    if meta.get("units", "m") != "m":
        raise Deep4DError(f"{path}: field 'units' is {meta.get('units')!r}; only 'm' is supported")
    joints, parents = meta["joints"], meta["parents"]
    if not isinstance(joints, list) or not all(isinstance(j, str) for j in joints) or not joints:
        raise Deep4DError(f"{path}: field 'joints' must be a non-empty list of names")
    if not isinstance(parents, list) or len(parents) != len(joints):
        raise Deep4DError(f"{path}: field 'parents' must list one index per joint")
    for i, p in enumerate(parents):
        if not isinstance(p, int) or p < -1 or p >= i:
            raise Deep4DError(f"{path}: parents[{i}] = {p!r}; must be -1 or the index of an earlier joint")
    ts = meta["texture_size"]
    if not (isinstance(ts, list) and len(ts) == 2 and all(isinstance(v, int) and v >= 0 for v in ts)
            and (ts[0] > 0) == (ts[1] > 0)):
        raise Deep4DError(f"{path}: field 'texture_size' must be [width, height] ([0, 0] for a capture "
                          "without textures)")
    if partial:
        return
    seqs = meta["sequences"]
    if not isinstance(seqs, list) or not seqs:
        raise Deep4DError(f"{path}: field 'sequences' must be a non-empty list")
    seen = set()
    for i, s in enumerate(seqs):
        if not isinstance(s, dict) or "name" not in s or "frames" not in s:
            raise Deep4DError(f"{path}: sequences[{i}] needs 'name' and 'frames'")
        check_sequence_name(s["name"])
        if s["name"] in seen:
            raise Deep4DError(f"{path}: sequence {s['name']!r} listed twice")
        other = same_name_but_case(s["name"], seen)
        if other is not None:
            raise Deep4DError(f"{path}: {case_clash(s['name'], other)}")
        seen.add(s["name"])
        if not isinstance(s["frames"], int) or s["frames"] < 1:
            raise Deep4DError(f"{path}: sequences[{i}].frames must be a positive integer")


def check_topology(faces, uv, where) -> None:
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype != np.int32:
        raise Deep4DError(f"{where}: faces have shape {faces.shape} {faces.dtype}, expected (F, 3) int32")
    if len(faces) == 0:
        raise Deep4DError(f"{where}: no faces")
    if uv.shape != (len(faces), 3, 2) or uv.dtype != np.float32:
        raise Deep4DError(f"{where}: uv has shape {uv.shape} {uv.dtype}, expected ({len(faces)}, 3, 2) float32")
    if not np.isfinite(uv).all():
        raise Deep4DError(f"{where}: uv holds NaN or infinite values")
