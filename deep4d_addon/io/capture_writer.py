"""Writing a Deep4D capture folder, new or appended to, atomically (:class:`CaptureWriter`), a sequence
frame by frame (:class:`SequenceWriter`).

Writers write the arrays with ordinary writes, so a full disk is an error naming the file (a memory map's
writes to a full disk end the process with SIGBUS); they build the folder under a temporary name beside the
target and rename it into place when everything is written, so a failed import leaves nothing behind.  The
writer runs the reader's own checks (:mod:`.capture_format`: :func:`check_meta`, :func:`check_topology`, and
the index and number rules of :mod:`deep4d_addon.core.checks`) on what it is about to write, so it never
writes a capture the reader refuses.
"""
from __future__ import annotations

import io
import json
import math
import os
from pathlib import Path

import numpy as np

from ..core import checks
from .capture import Capture
from .capture_format import (
    CAPTURE_JSON, FORMAT, TEXTURE_DIR, TOPOLOGY, VERSION, SequenceInfo, case_clash, check_landmarks, check_meta,
    check_sequence_name, check_texture_pixels, check_topology, same_name_but_case, texture_name,
)
from ..core.fileio import (
    _reason, build_dir_beside, check_output_folder, first_nonfinite_field, merge_into, remove_tree,
    replace_folder, write_json_atomic,
)
from ..core.errors import Deep4DError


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
            from . import pngio
            texture = np.asarray(texture)
            check_texture_pixels(texture, source or shown, size)
            _write_file(out, pngio.encode_png(np.ascontiguousarray(texture)), shown)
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

    What it is given is checked when it is made, with the reader's checks (:func:`check_meta` on the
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
        check_meta(meta, manifest, partial=partial)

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
        check_landmarks(meta, V, given / CAPTURE_JSON)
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
