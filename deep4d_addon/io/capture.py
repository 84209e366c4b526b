"""The Deep4D capture folder: reading, validating and (atomically) writing it.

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

Arrays are read a frame (or a run of frames) at a time with ordinary reads (:class:`FrameArray`) and
textures one at a time, so a paper-scale capture never has to fit in memory.  No file is memory-mapped: a
memory map of a file that shrinks under it (truncated, or a full disk while writing) kills the process with
SIGBUS, unsaved Blender work with it.  Each read checks the file's size against its header instead and raises
a Deep4DError naming the file ("changed on disk since the capture was opened").  Writers write the arrays with
ordinary writes (:class:`SequenceWriter`), so a full disk is an error naming the file; they build the folder
under a temporary name beside the target and rename it into place when everything is written, so a failed
import leaves nothing behind.

Every file of a capture is inside its folder: a file that resolves, links followed, outside it is refused
(:func:`fileio.inside_folder`).  The writer runs the reader's own checks on what it is about to write
(:func:`_check_meta`, :func:`check_topology`, the index and number rules of :mod:`deep4d_addon.core.checks`), so
it never writes a capture the reader refuses.
"""
from __future__ import annotations

import io
import json
import math
import os
import re
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core import checks
from . import describe
from ..core.fileio import (
    atomic_open, build_dir_beside, check_output_folder, first_nonfinite_field, inside_folder, merge_into,
    read_json, remove_tree, replace_folder, save_npy_atomic, write_json_atomic,
)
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


def _reason(e: OSError) -> str:
    return e.strerror or str(e) or type(e).__name__


class FrameArray:
    """A (T, ...) array in a ``.npy`` file, read with ordinary reads, a frame or a run of frames at a time.

    It stands where a read-only memory map stood and answers what callers ask of one: ``a[i]`` (a new array
    holding frame ``i``), ``a[i:j]`` and ``a[i:j:k]``, ``a[index_array]`` or ``a[bool_mask]`` (frames in that
    order), a tuple ``a[frames, rest...]`` (the first index picks the frames, the rest applies to them),
    ``len(a)``, ``a.shape``, ``a.dtype``, ``a.ndim``, iteration, and ``np.asarray(a)``, which reads every frame
    (as do numpy functions given ``a`` itself).

    The file is opened once and its header read and checked against its size.  Every read then checks the
    file's size again: a file truncated (or grown) since it was opened raises a Deep4DError naming it, where a
    memory map would have killed the process with SIGBUS.
    """

    def __init__(self, path):
        self.path = Path(path)
        try:
            f = open(path, "rb", buffering=0)
        except OSError as e:
            raise Deep4DError(f"{path}: unreadable ({_reason(e)})") from None
        try:
            try:
                version = np.lib.format.read_magic(f)
                if version == (1, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
                elif version == (2, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
                else:
                    raise ValueError(f"unsupported .npy format version {version[0]}.{version[1]}")
                offset = f.tell()
                size = os.fstat(f.fileno()).st_size
            except OSError as e:
                raise Deep4DError(f"{path}: unreadable ({_reason(e)})") from None
            except (ValueError, SyntaxError, EOFError) as e:
                raise Deep4DError(f"{path}: unreadable ({e})") from None
            if dtype.hasobject:
                raise Deep4DError(f"{path}: holds Python objects, not numbers")
            if not shape:
                raise Deep4DError(f"{path}: holds a single value, not an array of frames")
            if fortran and len(shape) > 1:
                raise Deep4DError(f"{path}: stored in Fortran order; a capture's arrays are in C order")
            self.shape = tuple(int(n) for n in shape)
            self.dtype = dtype
            self._offset = offset
            self._frame_bytes = math.prod(self.shape[1:]) * dtype.itemsize
            expected = offset + self.shape[0] * self._frame_bytes
            if size != expected:
                raise Deep4DError(f"{path}: {size:,} bytes, its header describes {expected:,} (shape {self.shape} "
                                  f"{dtype}); the file is truncated or damaged")
        except BaseException:
            f.close()
            raise
        self._file = f
        self._size = size
        self._lock = threading.Lock()

    # -- what an ndarray answers ------------------------------------------------------------------------
    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        return math.prod(self.shape)

    @property
    def nbytes(self) -> int:
        return self.shape[0] * self._frame_bytes

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return f"FrameArray({str(self.path)!r}, shape={self.shape}, dtype={self.dtype})"

    def __iter__(self):
        for t in range(self.shape[0]):
            yield self[t]

    def __array__(self, dtype=None, copy=None):
        out = self._run(0, self.shape[0])
        return out if dtype is None else out.astype(dtype, copy=False)

    def __getitem__(self, key):
        if isinstance(key, tuple):
            if not key:
                return self[:]
            first, rest = key[0], key[1:]
            if first is Ellipsis or first is None:
                return np.asarray(self)[key]
            block = self[first]
            if not rest:
                return block
            return block[rest] if _is_int(first) else block[(slice(None),) + rest]
        T = self.shape[0]
        if _is_int(key):
            t = int(key)
            if not -T <= t < T:
                raise IndexError(f"index {t} is out of bounds for axis 0 with size {T}")
            return self._run(t % T, 1)[0]
        if isinstance(key, slice):
            start, stop, step = key.indices(T)
            if step == 1:
                return self._run(start, max(stop - start, 0))
            return self._frames(np.arange(start, stop, step))
        if key is Ellipsis:
            return self[:]
        if key is None:
            return np.asarray(self)[None]
        idx = np.asarray(key)
        if idx.dtype == bool:
            if idx.shape != (T,):
                raise IndexError(f"boolean index did not match axis 0 of size {T}")
            return self._frames(np.flatnonzero(idx))
        if idx.size == 0:
            idx = idx.astype(np.int64)
        if idx.dtype.kind not in "iu":
            raise IndexError("only integers, slices, ellipsis and integer or boolean arrays are valid indices")
        flat = idx.reshape(-1).astype(np.int64)
        bad = (flat < -T) | (flat >= T)
        if bad.any():
            raise IndexError(f"index {int(flat[np.argmax(bad)])} is out of bounds for axis 0 with size {T}")
        return self._frames(flat % max(T, 1)).reshape(idx.shape + self.shape[1:])

    # -- reading --------------------------------------------------------------------------------------------
    def read_into(self, t: int, out: np.ndarray) -> np.ndarray:
        """Frame ``t`` read straight into ``out`` (C-contiguous, the frame's shape and dtype): no new array."""
        if not (_is_int(t) and 0 <= int(t) < self.shape[0]):
            raise IndexError(f"index {t} is out of bounds for axis 0 with size {self.shape[0]}")
        if out.shape != self.shape[1:] or out.dtype != self.dtype or not out.flags.c_contiguous:
            raise ValueError(f"read_into: out must be C-contiguous {self.shape[1:]} {self.dtype}")
        self._read_into(int(t), out)
        return out

    def close(self) -> None:
        self._file.close()

    def _frames(self, indices: np.ndarray) -> np.ndarray:
        """Frames ``indices`` (in range, in that order): one read per run of consecutive frames."""
        out = np.empty((len(indices),) + self.shape[1:], dtype=self.dtype)
        if len(indices):
            breaks = np.flatnonzero(np.diff(indices) != 1) + 1
            for a, b in zip(np.concatenate([[0], breaks]), np.concatenate([breaks, [len(indices)]])):
                self._read_into(int(indices[a]), out[a:b])
        return out

    def _run(self, start: int, count: int) -> np.ndarray:
        out = np.empty((count,) + self.shape[1:], dtype=self.dtype)
        if count:
            self._read_into(start, out)
        return out

    def _changed(self, now: int) -> Deep4DError:
        return Deep4DError(f"{self.path}: changed on disk since the capture was opened ({self._size:,} bytes then, "
                           f"{now:,} now); open the capture again")

    def _read_into(self, start: int, out: np.ndarray) -> None:
        view = memoryview(out.reshape(-1).view(np.uint8))
        pos = self._offset + start * self._frame_bytes
        with self._lock:
            try:
                fd = self._file.fileno()
                now = os.fstat(fd).st_size
                if now != self._size:
                    raise self._changed(now)
                done = 0
                while done < len(view):
                    if hasattr(os, "preadv"):
                        n = os.preadv(fd, [view[done:]], pos + done)
                    else:
                        self._file.seek(pos + done)
                        n = self._file.readinto(view[done:])
                    if not n:                       # shorter since the check above
                        raise self._changed(os.fstat(fd).st_size)
                    done += n
            except OSError as e:
                raise Deep4DError(f"{self.path}: unreadable ({_reason(e)})") from None
            except ValueError:                      # closed
                raise Deep4DError(f"{self.path}: the capture was closed") from None


def _is_int(key) -> bool:
    return (isinstance(key, (int, np.integer)) and not isinstance(key, (bool, np.bool_))) or (
        isinstance(key, np.ndarray) and key.ndim == 0 and key.dtype.kind in "iu")


class Capture:
    """A capture folder opened for reading.  Use :meth:`open`."""

    def __init__(self, root: Path, meta: dict, faces: np.ndarray, uv: np.ndarray):
        self.root = Path(root)
        self.meta = meta
        self.faces = faces
        self.uv = uv
        self.fps = float(meta["fps"])
        self.joint_names = list(meta["joints"])
        self.parents = [int(p) for p in meta["parents"]]
        self.texture_size = (int(meta["texture_size"][0]), int(meta["texture_size"][1]))
        self.sequences = [SequenceInfo(s["name"], int(s["frames"])) for s in meta["sequences"]]
        self._arrays: dict = {}
        self._real_root = os.path.realpath(self.root)

    # -- opening ------------------------------------------------------------------------------------
    @classmethod
    def open(cls, path, *, check_arrays: bool = True) -> "Capture":
        """Open and check the structure of a capture folder (fast: no texture is decoded)."""
        root = Path(path)
        meta_path = root / CAPTURE_JSON
        if not root.is_dir():
            raise Deep4DError(f"{root}: capture folder not found")
        if not meta_path.is_file():
            raise Deep4DError(f"{root}: not a Deep4D capture (no {CAPTURE_JSON})")
        real_root = os.path.realpath(root)
        inside_folder(meta_path, root, "capture", real_folder=real_root)
        meta = read_json(meta_path, what="Deep4D capture manifest", kind="capture")
        _check_meta(meta, meta_path)
        faces, uv = read_topology(inside_folder(root / TOPOLOGY, root, "capture", real_folder=real_root))
        cap = cls(root, meta, faces, uv)
        if check_arrays:
            cap.check_arrays()
        return cap

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def num_vertices(self) -> int:
        return int(self.vertices(self.sequences[0].name).shape[1])

    @property
    def total_frames(self) -> int:
        return sum(s.frames for s in self.sequences)

    @property
    def has_textures(self) -> bool:
        """False for a shape-only capture (``texture_size`` [0, 0], no textures folders)."""
        return self.texture_size != (0, 0)

    @property
    def has_skeleton(self) -> bool:
        """False when the pose input is landmarks (mesh vertices) rather than skeletal joints."""
        return not self.meta.get("landmarks")

    def sequence(self, name: str) -> SequenceInfo:
        for s in self.sequences:
            if s.name == name:
                return s
        raise Deep4DError(f"{self.root}: no sequence named {name!r} (has {', '.join(self.sequence_names)})")

    @property
    def sequence_names(self) -> list[str]:
        return [s.name for s in self.sequences]

    # -- arrays ------------------------------------------------------------------------------------
    def _load(self, name: str, kind: str, required: bool = True):
        key = (name, kind)
        if key not in self._arrays:
            self.sequence(name)
            path = self._member(self.root / name / f"{kind}.npy")
            if not path.is_file():
                if required:
                    raise Deep4DError(f"{path}: missing")
                self._arrays[key] = None
            else:
                self._arrays[key] = FrameArray(path)
        return self._arrays[key]

    def _member(self, path: Path) -> Path:
        """``path``, refused where it resolves (links followed) outside the capture folder."""
        return inside_folder(path, self.root, "capture", real_folder=self._real_root)

    def vertices(self, name: str) -> "FrameArray":
        """(T, V, 3) float32, read a frame or a run of frames at a time (see :class:`FrameArray`)."""
        return self._load(name, "vertices")

    def joints(self, name: str) -> "FrameArray":
        return self._load(name, "joints")

    def rotations(self, name: str):
        return self._load(name, "rotations", required=False)

    def close(self) -> None:
        """Close the array files (reading again opens them again)."""
        for arr in self._arrays.values():
            if arr is not None:
                arr.close()
        self._arrays.clear()

    def texture_path(self, name: str, frame: int) -> Path:
        return self._member(self.root / name / TEXTURE_DIR / texture_name(frame))

    def texture(self, name: str, frame: int) -> np.ndarray:
        """The frame's texture, uint8 (H, W, 3), row 0 at the top of the image."""
        from . import imageio
        path = self.texture_path(name, frame)
        if not path.is_file():
            raise Deep4DError(f"{path}: texture missing (sequence {name!r}, frame {frame})")
        pixels = imageio.read_png(path)
        _check_texture_pixels(pixels, path, self.texture_size)
        return pixels

    def check_arrays(self) -> None:
        """Shapes and dtypes of every sequence's arrays agree with each other and with the topology."""
        V = None
        J = self.num_joints
        for s in self.sequences:
            verts = self.vertices(s.name)
            joints = self.joints(s.name)
            rots = self.rotations(s.name)
            where = self.root / s.name
            if verts.ndim != 3 or verts.shape[2] != 3 or verts.dtype != np.float32:
                raise Deep4DError(f"{where / 'vertices.npy'}: shape {verts.shape} {verts.dtype}, expected (T, V, 3) float32")
            if verts.shape[0] != s.frames:
                raise Deep4DError(f"{where / 'vertices.npy'}: {verts.shape[0]} frames, capture.json says {s.frames}")
            if V is None:
                V = verts.shape[1]
                checks.check_index_range(self.faces, V, f"{self.root / TOPOLOGY}")
                _check_landmarks(self.meta, V, self.root / CAPTURE_JSON)
            elif verts.shape[1] != V:
                raise Deep4DError(f"{where / 'vertices.npy'}: {verts.shape[1]} vertices, other sequences have {V}")
            if joints.shape != (s.frames, J, 3) or joints.dtype != np.float32:
                raise Deep4DError(f"{where / 'joints.npy'}: shape {joints.shape} {joints.dtype}, expected "
                                  f"({s.frames}, {J}, 3) float32")
            if rots is not None and (rots.shape != (s.frames, J, 4) or rots.dtype != np.float32):
                raise Deep4DError(f"{where / 'rotations.npy'}: shape {rots.shape}, expected ({s.frames}, {J}, 4) float32")

    def validate(self, *, decode_textures: bool = False, progress=None) -> None:
        """Deep check: finite values in every frame and a readable texture of the right size per frame.

        Texture headers are always read; ``decode_textures`` decodes every image as well.
        """
        from . import imageio
        self.check_arrays()
        total = self.total_frames
        done = 0
        for s in self.sequences:
            for kind in ("vertices", "joints", "rotations"):
                arr = self._load(s.name, kind, required=kind != "rotations")
                if arr is None:
                    continue
                bad = first_nonfinite_frame(arr)
                if bad is not None:
                    raise Deep4DError(f"{self.root / s.name / (kind + '.npy')}: NaN or infinite value in frame {bad}")
            for t in range(s.frames if self.has_textures else 0):
                path = self.texture_path(s.name, t)
                if not path.is_file():
                    raise Deep4DError(f"{path}: texture missing (sequence {s.name!r}, frame {t})")
                if decode_textures:
                    self.texture(s.name, t)
                else:
                    info = imageio.png_info(path)
                    if (info.width, info.height) != self.texture_size:
                        raise Deep4DError(f"{path}: texture is {info.width}x{info.height}, capture.json says "
                                          f"{self.texture_size[0]}x{self.texture_size[1]}")
                done += 1
                if progress is not None:
                    progress("validate", done, total)
        if progress is not None:
            progress("validate", total, total)

    def bytes_on_disk(self) -> int:
        total = 0
        for dirpath, _dirs, files in os.walk(self.root):
            for f in files:
                try:
                    total += os.path.getsize(os.path.join(dirpath, f))
                except OSError:
                    pass
        return total

    def summary(self) -> dict:
        """What ``python -m deep4d_addon inspect`` prints; ``pose_input`` says whether mocap can drive a model
        trained on it (see :mod:`deep4d_addon.io.describe`)."""
        return {
            "path": str(self.root),
            "format": FORMAT,
            "version": int(self.meta["version"]),
            "fps": self.fps,
            "sequences": [{"name": s.name, "frames": s.frames, "rotations": self.rotations(s.name) is not None}
                          for s in self.sequences],
            "frames": self.total_frames,
            "vertices": self.num_vertices,
            "faces": int(len(self.faces)),
            "joints": self.num_joints,
            "skeleton": "landmarks" if not self.has_skeleton else "joints",
            "pose_input": describe.capture_pose_input(self),
            "texture_size": list(self.texture_size),
            "bytes_on_disk": self.bytes_on_disk(),
        }


def first_nonfinite_frame(arr: np.ndarray, chunk: int = 256):
    """Index of the first frame holding NaN/inf, or None; reads ``arr`` (a :class:`FrameArray`) in chunks."""
    for start in range(0, arr.shape[0], chunk):
        block = np.asarray(arr[start:start + chunk])
        ok = np.isfinite(block).reshape(block.shape[0], -1).all(axis=1)
        if not ok.all():
            return start + int(np.argmin(ok))
    return None


def _check_texture_pixels(pixels: np.ndarray, path, size) -> None:
    if pixels.dtype != np.uint8:
        raise Deep4DError(f"{path}: {pixels.dtype.itemsize * 8}-bit texture; textures must be 8-bit RGB")
    if pixels.ndim != 3 or pixels.shape[2] != 3:
        chans = 1 if pixels.ndim == 2 else pixels.shape[2]
        raise Deep4DError(f"{path}: texture has {chans} channel(s); textures must be 8-bit RGB")
    if (pixels.shape[1], pixels.shape[0]) != tuple(size):
        raise Deep4DError(f"{path}: texture is {pixels.shape[1]}x{pixels.shape[0]}, capture.json says "
                          f"{size[0]}x{size[1]}")


def _check_landmarks(meta, num_vertices: int, path) -> None:
    """A landmark capture's ``landmarks``: one vertex index per joint, each in 0..V-1."""
    lm = meta.get("landmarks")
    if not lm:
        return
    if (not isinstance(lm, list) or len(lm) != len(meta["joints"])
            or not all(isinstance(i, int) and not isinstance(i, bool) for i in lm)):
        raise Deep4DError(f"{path}: field 'landmarks' must list one vertex index per joint")
    checks.check_index_range(np.asarray(lm), num_vertices, f"{path}", item="landmark")


def _check_meta(meta, path, *, partial: bool = False) -> None:
    """What the reader refuses in ``capture.json``; ``partial`` (a writer, before any sequence is added)
    leaves out the sequences."""
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise Deep4DError(f"{path}: not a Deep4D capture (format is {meta.get('format') if isinstance(meta, dict) else None!r})")
    version = meta.get("version")
    if not isinstance(version, int):
        raise Deep4DError(f"{path}: 'version' missing or not an integer")
    if version > VERSION:
        raise Deep4DError(f"{path}: capture schema version {version} is newer than this Deep4D understands "
                          f"({VERSION}); update the add-on")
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


def read_topology(path: Path) -> tuple[np.ndarray, np.ndarray]:
    path = Path(path)
    if not path.is_file():
        raise Deep4DError(f"{path}: missing")
    try:
        with np.load(path, allow_pickle=False) as z:
            faces = np.asarray(z["faces"])
            uv = np.asarray(z["uv"])
    except KeyError as e:
        raise Deep4DError(f"{path}: array {e} missing") from None
    except (OSError, ValueError) as e:
        raise Deep4DError(f"{path}: unreadable ({e})") from None
    check_topology(faces, uv, path)
    return faces, uv


def check_topology(faces, uv, where) -> None:
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype != np.int32:
        raise Deep4DError(f"{where}: faces have shape {faces.shape} {faces.dtype}, expected (F, 3) int32")
    if len(faces) == 0:
        raise Deep4DError(f"{where}: no faces")
    if uv.shape != (len(faces), 3, 2) or uv.dtype != np.float32:
        raise Deep4DError(f"{where}: uv has shape {uv.shape} {uv.dtype}, expected ({len(faces)}, 3, 2) float32")
    if not np.isfinite(uv).all():
        raise Deep4DError(f"{where}: uv holds NaN or infinite values")


# -- writing --------------------------------------------------------------------------------------

def _write_at(f, pos: int, data, shown) -> None:
    """Write all of ``data`` at offset ``pos`` of the open file ``f`` with ordinary writes (``os.pwrite``,
    else a seek and a write): a full disk is an OSError here, turned into a Deep4DError naming ``shown``."""
    view = memoryview(data).cast("B")
    try:
        while len(view):
            if hasattr(os, "pwrite"):
                n = os.pwrite(f.fileno(), view, pos)
            else:
                f.seek(pos)
                n = f.write(view)
            if not n:
                raise OSError(0, "nothing was written")
            view = view[n:]
            pos += n
    except OSError as e:
        raise Deep4DError(f"{shown}: cannot write ({_reason(e)})") from None


def _create(path: Path, shown):
    try:
        return open(path, "xb", buffering=0)
    except OSError as e:
        raise Deep4DError(f"{shown}: cannot write ({_reason(e)})") from None


def _close(f, shown) -> None:
    try:
        f.close()
    except OSError as e:
        raise Deep4DError(f"{shown}: cannot write ({_reason(e)})") from None


def _write_file(path: Path, data: bytes, shown, *, fsync: bool = False) -> None:
    """A new file of the folder being built, written whole (its folder is what is swapped in atomically)."""
    f = _create(path, shown)
    try:
        _write_at(f, 0, data, shown)
        if fsync:
            try:
                os.fsync(f.fileno())
            except OSError as e:
                raise Deep4DError(f"{shown}: cannot write ({_reason(e)})") from None
    finally:
        _close(f, shown)


def _json_bytes(meta: dict) -> bytes:
    """capture.json as :func:`fileio.write_json_atomic` writes it (NaN was refused before)."""
    return (json.dumps(meta, indent=1, allow_nan=False) + "\n").encode("utf-8")


class _ArrayFile:
    """A (T, ...) float32 ``.npy`` file being written: its header first, then each frame at its offset, with
    ordinary writes (no memory map, whose writes to a full disk end the process with SIGBUS)."""

    def __init__(self, path: Path, shape, shown):
        self.shape = tuple(int(n) for n in shape)
        self.shown = shown
        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, {"descr": np.lib.format.dtype_to_descr(np.dtype(np.float32)),
                                                   "fortran_order": False, "shape": self.shape})
        header = buf.getvalue()
        self._offset = len(header)
        self._frame_bytes = math.prod(self.shape[1:]) * 4
        self._f = _create(path, shown)
        _write_at(self._f, 0, header, shown)

    def write(self, t: int, frame: np.ndarray) -> None:
        data = np.ascontiguousarray(frame, dtype=np.float32).reshape(-1).view(np.uint8)
        _write_at(self._f, self._offset + t * self._frame_bytes, data, self.shown)

    def close(self) -> None:
        if self._f is not None:
            f, self._f = self._f, None
            _close(f, self.shown)

    def discard(self) -> None:
        if self._f is not None:
            f, self._f = self._f, None
            try:
                f.close()
            except OSError:
                pass


def _float32_rows(values, where: str, what: str, item: str) -> np.ndarray:
    """``values`` (rows of coordinates) as float32: real numbers only, every row finite and within float32."""
    arr = checks.check_real_array(values, where, what)
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.asarray(arr, dtype=np.float32)
    if out.ndim >= 1 and out.size and not np.isfinite(out).all():
        ok = np.isfinite(out).reshape(len(out), -1).all(axis=1)
        k = int(np.argmin(ok))
        src_ok = np.isfinite(np.asarray(arr[k], dtype=np.float64)).all()
        raise Deep4DError(f"{where}: {item} {k} is {'too large for float32' if src_ok else 'NaN or infinite'}")
    return out


class SequenceWriter:
    """Fills one sequence of a capture being written, frame by frame (ordinary writes at each frame's offset)."""

    def __init__(self, writer: "CaptureWriter", name: str, num_frames: int, with_rotations: bool,
                 num_vertices: int | None):
        self.writer = writer
        self.name = name
        self.frames = int(num_frames)
        self.dir = writer.build_dir / name
        self.shown_dir = Path(writer.given) / name       # where the files end up, as messages name them
        try:
            self.dir.mkdir()
            if writer.texture_size != (0, 0):
                (self.dir / TEXTURE_DIR).mkdir()
        except OSError as e:
            raise Deep4DError(f"{self.shown_dir}: cannot write ({_reason(e)})") from None
        self._num_vertices = num_vertices
        self._verts = None
        J = len(writer.joints)
        self._rots = None
        self._joints = _ArrayFile(self.dir / "joints.npy", (self.frames, J, 3), self.shown_dir / "joints.npy")
        if with_rotations:
            self._rots = _ArrayFile(self.dir / "rotations.npy", (self.frames, J, 4),
                                    self.shown_dir / "rotations.npy")
        self._written = np.zeros(self.frames, dtype=bool)

    def _vertex_array(self, V: int):
        if self._verts is None:
            if self._num_vertices is not None and V != self._num_vertices:
                raise Deep4DError(f"sequence {self.name!r}: {V} vertices, the capture's meshes have "
                                  f"{self._num_vertices}")
            self._verts = _ArrayFile(self.dir / "vertices.npy", (self.frames, V, 3), self.shown_dir / "vertices.npy")
        return self._verts

    def write_frame(self, t: int, *, vertices, joints, texture=None, texture_file=None, rotations=None,
                    source: str | None = None) -> None:
        """Store frame ``t``.  ``texture`` is uint8 (H, W, 3), row 0 at the top; ``texture_file`` instead
        copies an already valid PNG.  ``source`` names the input (file) in error messages."""
        where = source or f"sequence {self.name!r} frame {t}"
        if not 0 <= t < self.frames:
            raise Deep4DError(f"{where}: frame {t} outside 0..{self.frames - 1}")
        vertices = _float32_rows(vertices, where, "vertices", "vertex")
        joints = _float32_rows(joints, where, "joints", "joint")
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise Deep4DError(f"{where}: vertices have shape {vertices.shape}, expected (V, 3)")
        arr = self._vertex_array(vertices.shape[0])
        if vertices.shape[0] != arr.shape[1]:
            raise Deep4DError(f"{where}: {vertices.shape[0]} vertices, expected {arr.shape[1]}")
        if joints.shape != self._joints.shape[1:]:
            raise Deep4DError(f"{where}: joints have shape {joints.shape}, expected {self._joints.shape[1:]}")
        if self._rots is not None:
            if rotations is None:
                raise Deep4DError(f"{where}: rotations missing")
            rotations = _float32_rows(rotations, where, "rotations", "joint rotation")
            if rotations.shape != self._rots.shape[1:]:
                raise Deep4DError(f"{where}: rotations have shape {rotations.shape}, expected {self._rots.shape[1:]}")
        arr.write(t, vertices)
        self._joints.write(t, joints)
        if self._rots is not None:
            self._rots.write(t, rotations)
        out = self.dir / TEXTURE_DIR / texture_name(t)
        shown = self.shown_dir / TEXTURE_DIR / texture_name(t)
        size = self.writer.texture_size
        if size == (0, 0):
            if texture is not None or texture_file is not None:
                raise Deep4DError(f"{where}: a texture for a capture without textures")
        elif texture is not None:
            from . import imageio
            texture = np.asarray(texture)
            _check_texture_pixels(texture, source or shown, size)
            _write_file(out, imageio.encode_png(np.ascontiguousarray(texture)), shown)
        elif texture_file is not None:
            try:
                data = Path(texture_file).read_bytes()
            except OSError as e:
                raise Deep4DError(f"{texture_file}: unreadable ({_reason(e)})") from None
            _write_file(out, data, shown)
        else:
            raise Deep4DError(f"{where}: no texture")
        self._written[t] = True

    def close(self) -> None:
        if not self._written.all():
            missing = int(np.argmin(self._written))
            raise Deep4DError(f"sequence {self.name!r}: frame {missing} was never written")
        for a in (self._verts, self._joints, self._rots):
            if a is not None:
                a.close()

    def discard(self) -> None:
        for a in (self._verts, self._joints, self._rots):
            if a is not None:
                a.discard()


def _writable_faces(faces, where: str) -> np.ndarray:
    """Triangles as int32, refused when they are not integers or an index is negative or beyond int32."""
    arr = checks.check_real_array(faces, where, "faces", integer=True)
    checks.check_index_range(arr, None, where)
    checks.check_index_range(arr, 2 ** 31, where)
    return np.ascontiguousarray(arr, dtype=np.int32)


def _json_int(v):
    """numpy integers as Python ints for capture.json; anything else as it is (for the reader's check)."""
    return int(v) if isinstance(v, np.integer) else v


class CaptureWriter:
    """Writes a new capture folder, or appends sequences to an existing one, atomically.

    Use as a context manager: on a clean exit every sequence is checked complete, ``capture.json`` is
    written and the result is moved into place; on an exception nothing of the new data remains and an
    existing capture is left exactly as it was.  ``inputs`` are the files and folders the caller reads
    (source folder, skeleton file, texture folder, ...): on entering, :func:`fileio.check_output_folder`
    refuses an output that overlaps one of them, and an ``overwrite`` of anything but a Deep4D capture or
    model folder, before anything is written.

    What it is given is checked when it is made, with the reader's checks (:func:`_check_meta` on the
    capture.json it will write, :func:`check_topology`, the number and index rules of :mod:`checks`):
    a writer never writes what :meth:`Capture.open` would refuse.  Messages name the files where they end
    up (``CAPTURE_DIR/walk/vertices.npy``), not the temporary folder they are built in.
    """

    def __init__(self, out_dir, *, fps, joints, parents, faces, uv, texture_size, overwrite: bool = False,
                 append: bool = False, extra: dict | None = None, inputs=()):
        self.given = out_dir
        self.out_dir = Path(os.path.realpath(os.fspath(out_dir)))
        self.inputs = [p for p in inputs if p is not None]
        manifest = Path(out_dir) / CAPTURE_JSON
        topology = f"{Path(out_dir) / TOPOLOGY}"
        self.fps = checks.positive_number(fps, f"{manifest}: field 'fps'")
        self.joints = list(joints)
        self.parents = [_json_int(p) for p in parents]
        self.faces = _writable_faces(faces, topology)
        self.uv = np.ascontiguousarray(checks.check_real_array(uv, topology, "uv"), dtype=np.float32)
        self.texture_size = tuple(_json_int(v) for v in texture_size)
        self.extra = dict(extra or {})
        self.overwrite = overwrite
        self.append = append
        self.existing: Capture | None = None
        self.sequences: list[SequenceWriter] = []
        self.build_dir: Path | None = None
        check_topology(self.faces, self.uv, topology)
        self._check_meta(self._meta(), partial=True)

    def _check_meta(self, meta: dict, partial: bool = False) -> None:
        """What the reader would refuse in the capture.json about to be written (NaN and infinity included)."""
        manifest = Path(self.given) / CAPTURE_JSON
        bad = first_nonfinite_field(meta)
        if bad:
            raise Deep4DError(f"{manifest}: field {bad!r} is not a finite number")
        _check_meta(meta, manifest, partial=partial)

    # The folder where extra files (e.g. bvh/) go; it ends up inside the capture.
    @property
    def extra_dir(self) -> Path:
        return self.build_dir

    @staticmethod
    def check_target(out_dir, inputs=(), *, overwrite: bool = False, append: bool = False) -> Path:
        """What entering a writer checks first (:func:`fileio.check_output_folder`), for an importer to call
        before it reads much: refuses the output folder or returns its real path."""
        adding = append and (Path(os.path.realpath(os.fspath(out_dir))) / CAPTURE_JSON).is_file()
        return check_output_folder(out_dir, inputs, overwrite=overwrite, adding=adding)

    def __enter__(self):
        # Nothing is touched before the rule is passed (no overlap with an input; overwrite only a Deep4D
        # folder); the build and the swap happen at the real path, links and '..' resolved.
        self.out_dir = self.check_target(self.given, self.inputs, overwrite=self.overwrite, append=self.append)
        if self.append and (self.out_dir / CAPTURE_JSON).is_file():
            self.existing = Capture.open(self.out_dir)
            self._check_compatible(self.existing)
            # New sequences are built inside the capture (hidden), then renamed into it: one file system.
            self.build_dir = build_dir_beside(self.out_dir / "deep4d", "append")
        else:
            self.build_dir = build_dir_beside(self.out_dir, "deep4d")
        return self

    def _check_compatible(self, cap: Capture) -> None:
        where = cap.root
        if cap.faces.shape != self.faces.shape or not np.array_equal(cap.faces, self.faces):
            raise Deep4DError(f"{where}: the new sequence's triangles differ from the capture's "
                              f"({len(self.faces)} vs {len(cap.faces)} faces or a different face list)")
        if not np.allclose(cap.uv, self.uv, atol=1e-5):
            raise Deep4DError(f"{where}: the new sequence's UV layout differs from the capture's")
        if cap.joint_names != self.joints or cap.parents != self.parents:
            raise Deep4DError(f"{where}: the new sequence's skeleton differs from the capture's "
                              f"({len(self.joints)} joints vs {cap.num_joints})")
        if cap.texture_size != self.texture_size:
            raise Deep4DError(f"{where}: new textures are {self.texture_size[0]}x{self.texture_size[1]}, the "
                              f"capture's are {cap.texture_size[0]}x{cap.texture_size[1]}")
        if abs(cap.fps - self.fps) > 1e-6:
            raise Deep4DError(f"{where}: new sequence is {self.fps:g} fps, the capture is {cap.fps:g} fps")

    def add_sequence(self, name: str, num_frames: int, with_rotations: bool = False) -> SequenceWriter:
        check_sequence_name(name)
        if num_frames < 1:
            raise Deep4DError(f"sequence {name!r}: no frames")
        taken = {s.name for s in self.sequences}
        if self.existing is not None:
            taken |= set(self.existing.sequence_names)
        if name in taken:
            raise Deep4DError(f"sequence {name!r} already exists in {self.out_dir}; choose another name")
        other = same_name_but_case(name, taken)
        if other is not None:
            raise Deep4DError(f"{self.out_dir}: {case_clash(name, other)}")
        if self.existing is not None and (self.out_dir / name).exists():
            raise Deep4DError(f"{self.out_dir / name}: in the way of sequence {name!r} (not a sequence of the "
                              "capture); move it or choose another name")
        V = self.existing.num_vertices if self.existing is not None else None
        if V is None and self.sequences:
            first = self.sequences[0]._verts
            V = None if first is None else first.shape[1]
        seq = SequenceWriter(self, name, num_frames, with_rotations, V)
        self.sequences.append(seq)
        return seq

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            try:
                self._commit()
            except BaseException:
                self._discard()
                raise
        else:
            self._discard()
        return False

    def _meta(self) -> dict:
        meta = {}
        if self.existing is not None:
            meta.update(self.existing.meta)
        meta.update({k: v for k, v in self.extra.items() if k not in ("sequences",)})
        meta.update({
            "format": FORMAT,
            "version": VERSION,
            "fps": self.fps,
            "units": "m",
            "joints": self.joints,
            "parents": self.parents,
            "texture_size": list(self.texture_size),
        })
        old = self.existing.meta["sequences"] if self.existing is not None else []
        meta["sequences"] = list(old) + [s_.to_json() for s_ in
                                         (SequenceInfo(s.name, s.frames) for s in self.sequences)]
        return meta

    def _commit(self) -> None:
        if not self.sequences:
            raise Deep4DError(f"{self.out_dir}: nothing to write (no sequences)")
        V = None
        for s in self.sequences:
            if s._verts is None and not s._written.any():
                raise Deep4DError(f"sequence {s.name!r}: no frame was written")
            V = s._verts.shape[1] if V is None else V
            if s._verts.shape[1] != V:
                raise Deep4DError(f"sequence {s.name!r}: {s._verts.shape[1]} vertices, other sequences have {V}")
            s.close()
        given = Path(self.given)
        checks.check_index_range(self.faces, V, f"{given / TOPOLOGY}")
        meta = self._meta()
        _check_landmarks(meta, V, given / CAPTURE_JSON)
        self._check_meta(meta)
        if self.existing is None:
            topology = io.BytesIO()
            np.savez(topology, faces=self.faces, uv=self.uv)
            _write_file(self.build_dir / TOPOLOGY, topology.getvalue(), given / TOPOLOGY)
            _write_file(self.build_dir / CAPTURE_JSON, _json_bytes(meta), given / CAPTURE_JSON, fsync=True)
            replace_folder(self.build_dir, self.out_dir)
        else:
            # The new sequences and extra files (e.g. bvh/) move in; the capture.json naming them comes last.
            merge_into(self.build_dir, self.out_dir)
            write_json_atomic(self.out_dir / CAPTURE_JSON, meta)
            remove_tree(self.build_dir)
        self.build_dir = None

    def _discard(self) -> None:
        for s in self.sequences:
            s.discard()
        if self.build_dir is not None:
            remove_tree(self.build_dir)
            self.build_dir = None

