"""A triangle mesh as read from one file (:class:`MeshData`, with the :class:`MaterialInfo` of an OBJ), and
what the OBJ and PLY readers share: fan triangulation and the finite-coordinates check.

Polygons are fan-triangulated in file order, ``(c0, c1, c2), (c0, c2, c3), ...``, and
:attr:`MeshData.polygon_sizes` keeps what the file had so a caller can say "quads were triangulated".
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import Deep4DError


@dataclass
class MaterialInfo:
    """The materials an OBJ refers to.

    ``libraries``: the ``mtllib`` files, resolved against the OBJ's folder (missing ones are listed in
    :attr:`MeshData.warnings`).  ``used``: the ``usemtl`` names in order of first use.  ``textures``: each
    material's ``map_Kd`` image, resolved against its .mtl's folder (it may not exist; the caller checks).
    ``texture``: the ``map_Kd`` of the first used material that has one (or of the only textured material
    when the file has no ``usemtl``), else None.
    """
    libraries: list[Path] = field(default_factory=list)
    used: list[str] = field(default_factory=list)
    textures: dict[str, Path] = field(default_factory=dict)
    texture: Path | None = None


@dataclass
class MeshData:
    """A triangle mesh as read from one file.

    ``vertices`` (V, 3) float64 as in the file; ``faces`` (F, 3) int32 0-based triangles; ``uv`` (F, 3, 2)
    float32 per triangle corner, or None when the file has none; ``polygon_sizes`` (P,) int32 corner count of
    each polygon of the file, in order; ``face_polygon`` (F,) int32 the polygon each triangle came from;
    ``materials`` (OBJ with ``mtllib``) or None; ``warnings``: things the caller may want to report.
    """
    path: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None
    polygon_sizes: np.ndarray
    face_polygon: np.ndarray
    materials: MaterialInfo | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def num_vertices(self) -> int:
        return len(self.vertices)

    @property
    def num_faces(self) -> int:
        return len(self.faces)

    @property
    def polygon_count(self) -> int:
        return len(self.polygon_sizes)

    @property
    def triangulated(self) -> bool:
        """True when the file had polygons with more than three corners (they were split)."""
        return bool(len(self.polygon_sizes)) and int(self.polygon_sizes.max()) > 3

    @property
    def texture(self) -> Path | None:
        """The texture image the file's material names (``map_Kd``), or None."""
        return self.materials.texture if self.materials is not None else None


def fan_triangulate(sizes: np.ndarray):
    """Fan triangulation of polygons stored corner after corner: (F, 3) corner indices and (F,) polygons."""
    if len(sizes) and int(sizes.min()) == int(sizes.max()) == 3:
        return np.arange(3 * len(sizes), dtype=np.int64).reshape(-1, 3), np.arange(len(sizes), dtype=np.int32)
    starts = np.cumsum(sizes) - sizes
    ntri = sizes - 2
    poly = np.repeat(np.arange(len(sizes)), ntri)
    first = np.cumsum(ntri) - ntri
    i = np.arange(int(ntri.sum())) - first[poly] + 1
    s = starts[poly]
    return np.stack((s, s + i, s + i + 1), axis=1), poly.astype(np.int32)


def check_finite_rows(arr: np.ndarray, path, what: str, base: int, where=None) -> None:
    """Every row of ``arr`` finite, else one line naming the first bad one (``base``: 0 or 1, as the file
    numbers them; ``where(k)`` its line, when known)."""
    ok = np.isfinite(arr).all(axis=1)
    if not ok.all():
        k = int(np.argmin(ok))
        extra = f" (line {where(k)})" if where is not None else ""
        raise Deep4DError(f"{path}: {what} {k + base} has a NaN or infinite coordinate{extra}")
