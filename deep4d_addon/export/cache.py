"""Writing an export: per-frame world vertices (and textures) -> an Alembic or USD file by Blender's own
exporters, run in a child process (``blender_child/export_cache.py`` through :mod:`deep4d_addon.core.blender`).

Files (what a user gets, beside each other)::

    OUT.abc | OUT.usd | OUT.usdc | OUT.usda     the mesh, one sample a frame, with point velocities
    OUT_texture/                                 only with textures: 0001.png, 0002.png, ... (8-bit RGB, one a
      texture.json                               frame, 0001 at the first exported frame) and a small manifest
                                                 ({"format": "deep4d-texture-sequence", ...}) that marks the
                                                 folder as one an export may replace with ``overwrite``

The output rule (issue 23, :mod:`deep4d_addon.core.fileio`): both outputs are checked before any work
(:func:`check_outputs`: never an input, never inside a model or capture folder read, an existing file or
folder replaced only with ``overwrite``, and the folder only when an export wrote it); everything is built under
hidden temporary names beside OUT (a scratch folder for the point cache and the child's job, the texture
sequence, the exporter's file) and renamed into place only when the child has finished; a failure or a cancel
removes them, so nothing partial is left and a previous export stays as it was.
"""
from __future__ import annotations

import contextlib
import os
import struct
import uuid
from pathlib import Path

import numpy as np

from ..core import blender, cancel as cancelling
from ..core.errors import Deep4DError
from ..core.fileio import (Output, atomic_open, build_dir_beside, check_output_files, check_output_folder,
                           check_writable, read_json, remove_tree, replace_folder, write_json_atomic)

FORMATS = {".abc": "alembic", ".usd": "usd", ".usdc": "usd", ".usda": "usd"}
TEXTURE_FORMAT = "deep4d-texture-sequence"
TEXTURE_JSON = "texture.json"
SCRIPT = "export_cache.py"
PC2_MAGIC = b"POINTCACHE2\0"


def export_format(out) -> str:
    """"alembic" or "usd", from OUT's suffix; anything else is refused in one line."""
    fmt = FORMATS.get(Path(out).suffix.lower())
    if fmt is None:
        raise Deep4DError(f"{out}: the export's file name ends in .abc (Alembic) or .usd, .usdc, .usda (USD)")
    return fmt


def texture_folder(out) -> Path:
    """Where an export's texture sequence goes: ``OUT_texture/`` beside OUT (``walk.abc`` -> ``walk_texture``)."""
    out = Path(out)
    return out.with_name(f"{out.stem}_texture")


def texture_name(index: int) -> str:
    """The PNG of the ``index``-th exported frame (0-based): ``0001.png`` first."""
    return f"{index + 1:04d}.png"


def check_outputs(out, *, texture: bool, input_files=(), input_folders=(), overwrite: bool = False,
                  overwrite_hint: str = "--overwrite") -> tuple[Path, Path | None]:
    """The export's outputs checked by the one rule before anything is written: (OUT, its texture folder or
    None).  Refused in one line: another suffix, an input, inside an input folder, an existing OUT or texture
    folder without ``overwrite``, a texture folder an export did not write, a folder OUT cannot be written in."""
    out = Path(os.fspath(out))
    export_format(out)
    check_output_files([Output(out, "performance export")], input_files=input_files, input_folders=input_folders,
                       overwrite=overwrite, overwrite_hint=overwrite_hint)
    tex = None
    if texture:
        tex = texture_folder(out)
        for given in input_files:
            if given and os.path.realpath(os.fspath(given)).startswith(os.path.realpath(tex) + os.sep):
                raise Deep4DError(f"{tex}: holds the input {given}; choose another name for the export")
        check_output_folder(tex, [*input_files, *input_folders], adding=True)      # the overlaps only
        if os.path.lexists(tex):
            if not overwrite:
                raise Deep4DError(f"{tex}: exists (the texture sequence of {out.name} goes there); give another "
                                  f"name or {overwrite_hint}")
            if not is_texture_folder(tex):
                raise Deep4DError(f"{tex}: not a texture sequence an export wrote (no {TEXTURE_JSON}); it would be "
                                  "replaced (move its files away or give the export another name)")
    check_writable(out.parent)
    return out, tex


def is_texture_folder(path) -> bool:
    """Whether ``path`` is a folder an export wrote (its ``texture.json`` says so): what ``overwrite`` replaces."""
    manifest = Path(path) / TEXTURE_JSON
    if os.path.islink(path) or not Path(path).is_dir() or not manifest.is_file():
        return False
    try:
        return read_json(manifest, what="texture sequence manifest").get("format") == TEXTURE_FORMAT
    except Deep4DError:
        return False


def write_pc2(path, vertices: np.ndarray) -> None:
    """A PC2 point cache: 'POINTCACHE2\\0', version 1, points, start 0, sample rate 1, samples, then float32
    xyz of every point of every sample."""
    v = np.ascontiguousarray(vertices, dtype="<f4")
    F, V = v.shape[:2]
    with atomic_open(path, "wb") as f:
        f.write(PC2_MAGIC + struct.pack("<iiffi", 1, V, 0.0, 1.0, F))
        f.write(memoryview(v).cast("B"))


def _check_arrays(vertices, faces, uv) -> None:
    v = np.asarray(vertices)
    if v.ndim != 3 or v.shape[2] != 3 or len(v) == 0:
        raise Deep4DError(f"export: vertices of shape {v.shape}, expected (frames, vertices, 3)")
    if not np.isfinite(v).all():
        raise Deep4DError("export: the vertices hold NaN or infinite values")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or (len(f) and (f.min() < 0 or f.max() >= v.shape[1])):
        raise Deep4DError(f"export: faces of shape {f.shape} do not index the {v.shape[1]:,} vertices")
    if np.asarray(uv).shape != (len(f), 3, 2):
        raise Deep4DError(f"export: uv of shape {np.asarray(uv).shape}, expected ({len(f)}, 3, 2)")


def _write_textures(folder: Path, textures, frames: int, start: int, progress) -> int:
    from ..io.pngio import write_png
    n = size = 0
    for n, pixels in enumerate(textures, 1):
        if n > frames:
            raise Deep4DError(f"export: more textures than the {frames} frames")
        size = int(np.asarray(pixels).shape[0])
        write_png(folder / texture_name(n - 1), pixels, compress_level=1)
        if progress is not None:
            progress("texture", n, frames)
    if n != frames:
        raise Deep4DError(f"export: {n} textures for {frames} frames")
    write_json_atomic(folder / TEXTURE_JSON, {"format": TEXTURE_FORMAT, "version": 1, "frames": frames,
                                              "start_frame": start, "size": size, "files": "0001.png ..."})
    return size


def write_export(vertices, faces, uv, out, *, fps: float, start: int = 1, name: str = "Deep4D", textures=None,
                 blender_binary: str | None = None, overwrite: bool = False, input_files=(), input_folders=(),
                 progress=None, cancel=None, checked=None, velocities: bool = True) -> dict:
    """Write ``vertices`` (F, V, 3) world, float32, of a mesh of ``faces`` (F, 3) and ``uv`` (F, 3, 2) as OUT
    (format from its suffix), scene frames ``start`` .. ``start + F - 1`` at ``fps``; ``textures`` (None, or F
    uint8 (s, s, 3) images top row first, an iterable) as the texture sequence beside it.  ``checked`` is what
    :func:`check_outputs` returned when the caller checked before its own work; else they are checked here.
    ``cancel``: a callable that raises to stop (default: the CLI's cancel request); the child is stopped and
    nothing is left.  ``velocities``: the point velocities (the report's size of an Alembic as pipelines
    deliver it goes without).  Returns a summary (paths, frames, seconds)."""
    import time
    t0 = time.monotonic()
    _check_arrays(vertices, faces, uv)
    fmt = export_format(out)
    out, tex = checked or check_outputs(out, texture=textures is not None, input_files=input_files,
                                        input_folders=input_folders, overwrite=overwrite)
    frames = len(vertices)
    cancel = cancel or cancelling.check_active
    scratch = build_dir_beside(out, "export")
    tmp_out = out.with_name(f".{out.stem}.p{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp{out.suffix}")
    tex_build = None
    try:
        write_pc2(scratch / "points.pc2", vertices)
        with atomic_open(scratch / "mesh.npz", "wb") as f:
            np.savez(f, faces=np.ascontiguousarray(faces, np.int32), uv=np.ascontiguousarray(uv, np.float32))
        size = None
        if tex is not None:
            tex_build = build_dir_beside(tex, "build")
            size = _write_textures(tex_build, textures, frames, start, progress)
        job = {"format": fmt, "out": str(tmp_out), "name": name, "fps": float(fps), "start": int(start),
               "frames": frames, "velocities": bool(velocities),
               "texture": str(tex / texture_name(0)) if tex else None,
               "texture_now": str(tex_build / texture_name(0)) if tex else None}
        write_json_atomic(scratch / "job.json", job)
        if progress is not None:
            progress("blender", 0, 1)
        cancel()
        blender.run_script(SCRIPT, [scratch], blender=blender_binary, cancel=cancel)
        if not tmp_out.is_file():
            raise Deep4DError(f"{out}: Blender's exporter wrote nothing")
        if tex is not None:
            replace_folder(tex_build, tex)
            tex_build = None
        try:
            os.replace(tmp_out, out)
        except OSError as e:
            raise Deep4DError(f"{out}: cannot write ({e.strerror or e})") from None
        if progress is not None:
            progress("blender", 1, 1)
    finally:
        remove_tree(scratch)
        if tex_build is not None:
            remove_tree(tex_build)
        with contextlib.suppress(OSError):
            tmp_out.unlink()
    return {"export": str(out), "format": fmt, "frames": frames, "start_frame": int(start),
            "fps": float(fps), "vertices": int(np.asarray(vertices).shape[1]), "texture": str(tex) if tex else None,
            "texture_size": size, "seconds": round(time.monotonic() - t0, 2)}


def capture_alembic_bytes(capture, *, binary: str | None = None, cancel=None) -> tuple[int | None, str | None]:
    """(bytes, None) of every frame of ``capture``'s sequences, one after another, as one Alembic cache by
    Blender's exporter with its defaults for a deforming mesh (UVs and normals, no velocities): what a
    pipeline that caches a capture holds, for the report's Table 2; or (None, why not) where Blender cannot
    run.  Written to a temporary folder and deleted."""
    import tempfile
    try:
        blender.blender_command(SCRIPT, (), binary)
    except blender.NoBlender as e:
        return None, f"not measured: {e}"
    verts = np.concatenate([np.asarray(capture.vertices(s.name), np.float32) for s in capture.sequences])
    with tempfile.TemporaryDirectory(prefix="deep4d_alembic_size_") as tmp:
        out = Path(tmp) / "capture.abc"
        write_export(verts, np.asarray(capture.faces), np.asarray(capture.uv), out, fps=float(capture.fps),
                     name="capture", blender_binary=binary, cancel=cancel, velocities=False)
        return out.stat().st_size, None
