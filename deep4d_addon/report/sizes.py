"""The report's Table 2: the capture's size as pipelines hold it, against the model's, every figure measured.

The capture three ways, every frame of every sequence:

* **OBJ + PNG**, as pipelines deliver a 4D capture: one OBJ a frame written as Blender's OBJ exporter writes
  it (``v`` and ``vt`` with 6 decimals, ``f v/vt``; the bytes counted, not written to disk), and the
  capture's own PNG textures (their files' sizes);
* **Alembic + PNG**: the meshes as one Alembic cache written by Blender's exporter (measured by the caller,
  which runs Blender: :func:`alembic_row`), and the same PNGs;
* **Draco + JPEG**: each frame's mesh through Google's Draco (``DracoPy``: 14-bit positions, compression
  level 7, UVs as a per-point attribute after splitting the seams), each texture as a JPEG at quality 90
  (Pillow).  Lossy: the positions' quantisation step is given beside it.

The model: each file of the model folder, the whole folder (what is delivered), and the parts: playback
(the decoders, the baked latents, ``model.json``: what plays captured and planned performances) and the
encoder (what the mocap drive adds).  Ratios are original / model.  Where a library is missing the row says
so instead of a figure.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..core.progress import null_progress
from ..io import objio

DRACO_BITS, DRACO_LEVEL, JPEG_QUALITY = 14, 7, 90
# Model folder files by part (names as model.json's "files" defaults; anything else counts in "other").
PLAYBACK = ("shape_decoder.onnx", "latents.npz", "appearance_decoder.onnx", "appearance_space.npz", "model.json")
ENCODER = ("shape_encoder.onnx",)


class ObjSizer:
    """Bytes of each frame's OBJ as Blender's OBJ exporter writes it (the UV and face lines are the same for
    every frame of a topology: counted once)."""

    def __init__(self, faces: np.ndarray, uv: np.ndarray | None, name: str = "frame"):
        faces = np.asarray(faces, dtype=np.int64)
        head = f"# Blender 5.0.1\n# www.blender.org\nmtllib {name}.mtl\no {name}\n"
        tail = ""
        if uv is not None and len(uv):
            table, tidx = objio.corner_uv_table(uv, faces.shape)
            tail += objio.format_rows("vt", table, "%.6f")
            tail += "s 0\nusemtl material\n" + objio.face_uv_lines(faces + 1, tidx)
        else:
            tail += "s 0\n" + objio.format_rows("f", faces + 1, "%d")
        self.head, self.tail = head, tail
        self.fixed = len(head.encode()) + len(tail.encode())

    def frame_text(self, vertices) -> str:
        """The whole OBJ of one frame (what :meth:`frame_bytes` counts)."""
        return self.head + objio.format_rows("v", np.asarray(vertices, np.float64), "%.6f") + self.tail

    def frame_bytes(self, vertices) -> int:
        return self.fixed + len(objio.format_rows("v", np.asarray(vertices, np.float64), "%.6f").encode())


class DracoSizer:
    """Bytes of each frame's mesh through Draco, UVs as a per-point attribute (seams split, as a glTF/Draco
    pipeline does); None when DracoPy is missing (:attr:`missing` says so)."""

    def __init__(self, faces: np.ndarray, uv: np.ndarray | None):
        try:
            import DracoPy
        except ImportError:
            self.draco, self.missing = None, "DracoPy is not installed in this Python (pip install DracoPy)"
            return
        self.draco, self.missing = DracoPy, None
        faces = np.asarray(faces, dtype=np.int64)
        if uv is not None and len(uv):
            key = np.concatenate([faces.reshape(-1, 1).astype(np.float64),
                                  np.asarray(uv, np.float64).reshape(-1, 2)], axis=1)
            table, inv = np.unique(key, axis=0, return_inverse=True)
            self.point_of = table[:, 0].astype(np.int64)
            self.tex = np.ascontiguousarray(table[:, 1:], dtype=np.float64)
            self.faces = inv.reshape(faces.shape).astype(np.int64)
        else:
            self.point_of, self.tex, self.faces = None, None, faces

    def encode(self, vertices) -> bytes:
        """One frame as a Draco file's bytes."""
        v = np.asarray(vertices, dtype=np.float64)
        if self.point_of is not None:
            v = v[self.point_of]
        kw = {"tex_coord": self.tex} if self.tex is not None else {}
        return self.draco.encode(np.ascontiguousarray(v), self.faces, quantization_bits=DRACO_BITS,
                                 compression_level=DRACO_LEVEL, **kw)

    def frame_bytes(self, vertices) -> int:
        return len(self.encode(vertices))


def _jpeg_encoder():
    try:
        from PIL import Image
    except ImportError:
        return None

    def jpeg_bytes(rgb: np.ndarray) -> int:
        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(rgb[..., :3], dtype=np.uint8)).save(buf, "JPEG", quality=JPEG_QUALITY)
        return buf.tell()
    return jpeg_bytes


def capture_sizes(capture, progress=null_progress) -> dict:
    """The capture three ways but Alembic (module docstring): bytes per format, frames, and what was used."""
    faces, uv = np.asarray(capture.faces), getattr(capture, "uv", None)
    obj, draco, jpeg = ObjSizer(faces, uv), DracoSizer(faces, uv), _jpeg_encoder()
    total = sum(s.frames for s in capture.sequences)
    sums = {"obj": 0, "png": 0, "draco": 0, "jpeg": 0}
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    done = 0
    for seq in capture.sequences:
        verts = capture.vertices(seq.name)
        for f in range(seq.frames):
            v = np.asarray(verts[f])
            lo, hi = np.minimum(lo, v.min(axis=0)), np.maximum(hi, v.max(axis=0))
            sums["obj"] += obj.frame_bytes(v)
            if draco.draco is not None:
                sums["draco"] += draco.frame_bytes(v)
            if capture.has_textures:
                path = capture.texture_path(seq.name, f)
                sums["png"] += path.stat().st_size
                if jpeg is not None:
                    sums["jpeg"] += jpeg(capture.texture(seq.name, f))
            done += 1
            progress("sizes", done, total)
    span = float(np.max(hi - lo)) if total else 0.0
    out = {"frames": total, "vertices": int(capture.num_vertices), "faces": int(len(faces)),
           "texture_size": list(capture.texture_size) if capture.has_textures else None,
           "obj_bytes": sums["obj"], "png_bytes": sums["png"] if capture.has_textures else None,
           "draco_bytes": sums["draco"] if draco.draco is not None else None,
           "jpeg_bytes": sums["jpeg"] if capture.has_textures and jpeg is not None else None,
           "draco": {"quantization_bits": DRACO_BITS, "compression_level": DRACO_LEVEL,
                     "position_step_m": span / (2 ** DRACO_BITS - 1) if span else None,
                     "missing": draco.missing},
           "jpeg": {"quality": JPEG_QUALITY,
                    "missing": None if jpeg is not None else "Pillow is not installed in this Python"}}
    return out


def model_sizes(model_dir) -> dict:
    """Bytes of each file of the model folder, the whole folder, and its parts (module docstring)."""
    files = {p.name: p.stat().st_size for p in sorted(Path(model_dir).iterdir()) if p.is_file()}
    playback = sum(b for n, b in files.items() if n in PLAYBACK)
    encoder = sum(b for n, b in files.items() if n in ENCODER)
    return {"files": files, "folder_bytes": sum(files.values()), "playback_bytes": playback,
            "encoder_bytes": encoder, "other_bytes": sum(files.values()) - playback - encoder,
            "playback_files": [n for n in files if n in PLAYBACK]}


def table2(cap: dict, model: dict, alembic_bytes: int | None = None, alembic_missing: str | None = None) -> dict:
    """Table 2: the originals (OBJ + PNG, Alembic + PNG, Draco + JPEG), the model, and each ratio."""
    def original(name, mesh, texture, note=None):
        total = None if mesh is None or (cap["png_bytes"] is not None and texture is None) else mesh + (texture or 0)
        row = {"name": name, "mesh_bytes": mesh, "texture_bytes": texture, "bytes": total, "note": note}
        row["ratio_folder"] = total / model["folder_bytes"] if total else None
        row["ratio_playback"] = total / model["playback_bytes"] if total and model["playback_bytes"] else None
        return row

    d = cap["draco"]
    draco_note = d["missing"] or cap["jpeg"]["missing"] or (
        f"lossy: {d['quantization_bits']}-bit positions (step {1000 * d['position_step_m']:.3f} mm), level "
        f"{d['compression_level']}; JPEG quality {cap['jpeg']['quality']}" if d["position_step_m"] else None)
    rows = [original("OBJ + PNG", cap["obj_bytes"], cap["png_bytes"], "OBJ as Blender's exporter writes it"),
            original("Alembic + PNG", alembic_bytes, cap["png_bytes"],
                     alembic_missing or "Blender's Alembic exporter, one cache for all frames"),
            original("Draco + JPEG", cap["draco_bytes"], cap["jpeg_bytes"] if cap["png_bytes"] is not None else None,
                     draco_note)]
    return {"frames": cap["frames"], "vertices": cap["vertices"], "faces": cap["faces"],
            "texture_size": cap["texture_size"], "originals": rows, "model": model}
