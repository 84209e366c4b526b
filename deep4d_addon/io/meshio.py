"""Per-frame mesh files read by their extension (:func:`read_mesh`): Wavefront OBJ (:mod:`.objio`, which also
writes them) and PLY (:mod:`.plyio`), into a :class:`.meshdata.MeshData` of plain arrays.

Mesh-sequence importers read one file per frame, so parsing is done in bulk.  Polygons are fan-triangulated
in file order, and :attr:`MeshData.polygon_sizes` keeps what the file had so a caller can say "quads were
triangulated".  Coordinates are returned exactly as stored (no axis change, no scaling); the caller converts.
Indices are 0-based in the returned arrays.  Messages name OBJ vertices 1-based and OBJ lines by number, as a
text editor shows them; PLY vertices and faces 0-based, as the file numbers them.
"""
from __future__ import annotations

from pathlib import Path

from ..core.errors import Deep4DError
from .meshdata import MeshData
from .objio import read_obj
from .plyio import read_ply


def read_mesh(path) -> MeshData:
    """:func:`read_obj` or :func:`read_ply` by the file's extension."""
    ext = Path(path).suffix.lower()
    if ext == ".obj":
        return read_obj(path)
    if ext == ".ply":
        return read_ply(path)
    raise Deep4DError(f"{path}: unsupported mesh format {ext or '(no extension)'!r}; use .obj or .ply")
