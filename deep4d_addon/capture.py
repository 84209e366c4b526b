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

Arrays are opened memory-mapped and textures are read one at a time, so a paper-scale capture never has to
fit in memory.  Writers build the folder under a temporary name beside the target and rename it into place
when everything is written, so a failed import leaves nothing behind.
"""
from __future__ import annotations

import math
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .fileio import (atomic_open, build_dir_beside, check_output_folder, merge_into, read_json,  # noqa: F401
                     remove_tree, replace_folder, save_npy_atomic, write_json_atomic)
from .errors import Deep4DError

FORMAT = "deep4d-capture"
VERSION = 1
CAPTURE_JSON = "capture.json"
TOPOLOGY = "topology.npz"
TEXTURE_DIR = "textures"
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")


def texture_name(frame: int) -> str:
    return f"{frame:06d}.png"


def check_sequence_name(name: str) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name) or name in (TEXTURE_DIR,):
        raise Deep4DError(f"sequence name {name!r}: use letters, digits, '_', '-' or '.', starting with a "
                          "letter or digit (at most 64 characters)")
    return name


@dataclass
class SequenceInfo:
    name: str
    frames: int

    def to_json(self) -> dict:
        return {"name": self.name, "frames": int(self.frames)}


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
        meta = read_json(meta_path, what="Deep4D capture manifest")
        _check_meta(meta, meta_path)
        faces, uv = read_topology(root / TOPOLOGY)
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
            path = self.root / name / f"{kind}.npy"
            if not path.is_file():
                if required:
                    raise Deep4DError(f"{path}: missing")
                self._arrays[key] = None
            else:
                try:
                    self._arrays[key] = np.load(path, mmap_mode="r", allow_pickle=False)
                except (OSError, ValueError) as e:
                    raise Deep4DError(f"{path}: unreadable ({e})") from None
        return self._arrays[key]

    def vertices(self, name: str) -> np.ndarray:
        return self._load(name, "vertices")

    def joints(self, name: str) -> np.ndarray:
        return self._load(name, "joints")

    def rotations(self, name: str):
        return self._load(name, "rotations", required=False)

    def texture_path(self, name: str, frame: int) -> Path:
        return self.root / name / TEXTURE_DIR / texture_name(frame)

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
        F = len(self.faces)
        if F and int(self.faces.max()) < 0:
            raise Deep4DError(f"{self.root / TOPOLOGY}: negative face index")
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
                if F and int(self.faces.max()) >= V:
                    raise Deep4DError(f"{self.root / TOPOLOGY}: faces refer to vertex {int(self.faces.max())}, "
                                      f"sequence {s.name!r} has {V} vertices")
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
        """What ``python -m deep4d_addon inspect`` prints."""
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
            "texture_size": list(self.texture_size),
            "bytes_on_disk": self.bytes_on_disk(),
        }


def first_nonfinite_frame(arr: np.ndarray, chunk: int = 256):
    """Index of the first frame holding NaN/inf, or None; reads a memmap in chunks."""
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


def _check_meta(meta, path) -> None:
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

class SequenceWriter:
    """Fills one sequence of a capture being written, frame by frame (memory-mapped)."""

    def __init__(self, writer: "CaptureWriter", name: str, num_frames: int, with_rotations: bool,
                 num_vertices: int | None):
        self.writer = writer
        self.name = name
        self.frames = int(num_frames)
        self.dir = writer.build_dir / name
        self.dir.mkdir()
        if writer.texture_size != (0, 0):
            (self.dir / TEXTURE_DIR).mkdir()
        self._num_vertices = num_vertices
        self._verts = None
        J = len(writer.joints)
        self._joints = np.lib.format.open_memmap(self.dir / "joints.npy", mode="w+", dtype=np.float32,
                                                 shape=(self.frames, J, 3))
        self._rots = None
        if with_rotations:
            self._rots = np.lib.format.open_memmap(self.dir / "rotations.npy", mode="w+", dtype=np.float32,
                                                   shape=(self.frames, J, 4))
        self._written = np.zeros(self.frames, dtype=bool)

    def _vertex_array(self, V: int):
        if self._verts is None:
            if self._num_vertices is not None and V != self._num_vertices:
                raise Deep4DError(f"sequence {self.name!r}: {V} vertices, the capture's meshes have "
                                  f"{self._num_vertices}")
            self._verts = np.lib.format.open_memmap(self.dir / "vertices.npy", mode="w+", dtype=np.float32,
                                                    shape=(self.frames, V, 3))
        return self._verts

    def write_frame(self, t: int, *, vertices, joints, texture=None, texture_file=None, rotations=None,
                    source: str | None = None) -> None:
        """Store frame ``t``.  ``texture`` is uint8 (H, W, 3), row 0 at the top; ``texture_file`` instead
        copies an already valid PNG.  ``source`` names the input (file) in error messages."""
        where = source or f"sequence {self.name!r} frame {t}"
        if not 0 <= t < self.frames:
            raise Deep4DError(f"{where}: frame {t} outside 0..{self.frames - 1}")
        vertices = np.asarray(vertices, dtype=np.float32)
        joints = np.asarray(joints, dtype=np.float32)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise Deep4DError(f"{where}: vertices have shape {vertices.shape}, expected (V, 3)")
        arr = self._vertex_array(vertices.shape[0])
        if vertices.shape[0] != arr.shape[1]:
            raise Deep4DError(f"{where}: {vertices.shape[0]} vertices, expected {arr.shape[1]}")
        if not np.isfinite(vertices).all():
            bad = int(np.argmin(np.isfinite(vertices).all(axis=1)))
            raise Deep4DError(f"{where}: vertex {bad} is NaN or infinite")
        if joints.shape != self._joints.shape[1:]:
            raise Deep4DError(f"{where}: joints have shape {joints.shape}, expected {self._joints.shape[1:]}")
        if not np.isfinite(joints).all():
            raise Deep4DError(f"{where}: joint positions hold NaN or infinite values")
        arr[t] = vertices
        self._joints[t] = joints
        if self._rots is not None:
            if rotations is None:
                raise Deep4DError(f"{where}: rotations missing")
            rotations = np.asarray(rotations, dtype=np.float32)
            if rotations.shape != self._rots.shape[1:] or not np.isfinite(rotations).all():
                raise Deep4DError(f"{where}: rotations must be finite, shape {self._rots.shape[1:]}")
            self._rots[t] = rotations
        out = self.dir / TEXTURE_DIR / texture_name(t)
        size = self.writer.texture_size
        if size == (0, 0):
            if texture is not None or texture_file is not None:
                raise Deep4DError(f"{where}: a texture for a capture without textures")
        elif texture is not None:
            from . import imageio
            texture = np.asarray(texture)
            _check_texture_pixels(texture, source or out, size)
            imageio.write_png(out, np.ascontiguousarray(texture))
        elif texture_file is not None:
            shutil.copyfile(texture_file, out)
        else:
            raise Deep4DError(f"{where}: no texture")
        self._written[t] = True

    def close(self) -> None:
        if not self._written.all():
            missing = int(np.argmin(self._written))
            raise Deep4DError(f"sequence {self.name!r}: frame {missing} was never written")
        for a in (self._verts, self._joints, self._rots):
            if a is not None:
                a.flush()
        self._verts = self._joints = self._rots = None


class CaptureWriter:
    """Writes a new capture folder, or appends sequences to an existing one, atomically.

    Use as a context manager: on a clean exit every sequence is checked complete, ``capture.json`` is
    written and the result is moved into place; on an exception nothing of the new data remains and an
    existing capture is left exactly as it was.  ``inputs`` are the files and folders the caller reads
    (source folder, skeleton file, texture folder, ...): on entering, :func:`fileio.check_output_folder`
    refuses an output that overlaps one of them, and an ``overwrite`` of anything but a Deep4D capture or
    model folder, before anything is written.
    """

    def __init__(self, out_dir, *, fps, joints, parents, faces, uv, texture_size, overwrite: bool = False,
                 append: bool = False, extra: dict | None = None, inputs=()):
        self.given = out_dir
        self.out_dir = Path(os.path.realpath(os.fspath(out_dir)))
        self.inputs = [p for p in inputs if p is not None]
        self.fps = float(fps)
        self.joints = list(joints)
        self.parents = [int(p) for p in parents]
        self.faces = np.ascontiguousarray(faces, dtype=np.int32)
        self.uv = np.ascontiguousarray(uv, dtype=np.float32)
        self.texture_size = (int(texture_size[0]), int(texture_size[1]))
        self.extra = dict(extra or {})
        self.overwrite = overwrite
        self.append = append
        self.existing: Capture | None = None
        self.sequences: list[SequenceWriter] = []
        self.build_dir: Path | None = None
        check_topology(self.faces, self.uv, "new capture")
        if len(self.parents) != len(self.joints):
            raise Deep4DError("new capture: 'parents' must list one index per joint")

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
        if int(self.faces.max()) >= V:
            raise Deep4DError(f"faces refer to vertex {int(self.faces.max())}, the meshes have {V} vertices")
        meta = self._meta()
        if self.existing is None:
            np.savez(self.build_dir / TOPOLOGY, faces=self.faces, uv=self.uv)
            write_json_atomic(self.build_dir / CAPTURE_JSON, meta)
            replace_folder(self.build_dir, self.out_dir)
        else:
            # The new sequences and extra files (e.g. bvh/) move in; the capture.json naming them comes last.
            merge_into(self.build_dir, self.out_dir)
            write_json_atomic(self.out_dir / CAPTURE_JSON, meta)
            remove_tree(self.build_dir)
        self.build_dir = None

    def _discard(self) -> None:
        for s in self.sequences:
            s._verts = s._joints = s._rots = None
        if self.build_dir is not None:
            remove_tree(self.build_dir)
            self.build_dir = None

