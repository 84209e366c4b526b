"""The Deep4D capture folder opened for reading (:class:`Capture`): its manifest, topology, per-frame arrays
and textures, and the deep check of every frame (:meth:`Capture.validate`).

The layout and the rules a capture must follow are in :mod:`.capture_format`; the writer is
:mod:`.capture_writer`.  Arrays are read a frame (or a run of frames) at a time with ordinary reads
(:class:`.frame_array.FrameArray`) and textures one at a time, so a paper-scale capture never has to fit in
memory, and nothing is memory-mapped.

Every file of a capture is inside its folder: a file that resolves, links followed, outside it is refused
(:func:`fileio.inside_folder`).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..core import checks
from . import describe
from .capture_format import (
    CAPTURE_JSON, FORMAT, TEXTURE_DIR, TOPOLOGY, SequenceInfo, check_landmarks, check_meta, check_texture_pixels,
    check_topology, first_nonfinite_frame, texture_name,
)
from .frame_array import FrameArray
from ..core.fileio import inside_folder, read_json
from ..core.errors import Deep4DError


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
        check_meta(meta, meta_path)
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
        from . import pngio
        path = self.texture_path(name, frame)
        if not path.is_file():
            raise Deep4DError(f"{path}: texture missing (sequence {name!r}, frame {frame})")
        pixels = pngio.read_png(path)
        check_texture_pixels(pixels, path, self.texture_size)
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
                check_landmarks(self.meta, V, self.root / CAPTURE_JSON)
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
        from . import pngio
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
                    info = pngio.png_info(path)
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
