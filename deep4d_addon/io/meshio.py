"""Reading per-frame mesh files (Wavefront OBJ and PLY) into plain arrays, and a small OBJ writer.

Mesh-sequence importers read one file per frame, so parsing is done in bulk: the lines of an OBJ are sorted
by their first word, and each kind (``v``, ``vt``, ``f``) is converted with one pass over all its numbers;
binary PLY elements are read as numpy structured arrays.  Polygons are fan-triangulated in file order,
``(c0, c1, c2), (c0, c2, c3), ...``, and :attr:`MeshData.polygon_sizes` keeps what the file had so a caller
can say "quads were triangulated".

Coordinates are returned exactly as stored (no axis change, no scaling); the caller converts.  Indices are
0-based in the returned arrays.  Messages name OBJ vertices 1-based and OBJ lines by number, as a text editor
shows them; PLY vertices and faces 0-based, as the file numbers them.

A PLY header's element counts are checked before anything is allocated: at most :data:`MAX_PLY_ELEMENTS`
(100 million) instances of an element, and no more than the rest of the file can hold (each instance takes
at least its fixed-size fields in a binary file, at least two bytes a value in an ascii one).
"""
from __future__ import annotations

import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core import checks
from ..core.fileio import atomic_open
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


# -- shared helpers ------------------------------------------------------------------------------------------

def _read_bytes(path) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError as e:
        raise Deep4DError(f"{path}: cannot read ({e.strerror or e})") from None


def _fan(sizes: np.ndarray):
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


def _finite_check(arr: np.ndarray, path, what: str, base: int, where=None) -> None:
    ok = np.isfinite(arr).all(axis=1)
    if not ok.all():
        k = int(np.argmin(ok))
        extra = f" (line {where(k)})" if where is not None else ""
        raise Deep4DError(f"{path}: {what} {k + base} has a NaN or infinite coordinate{extra}")


# -- OBJ ---------------------------------------------------------------------------------------------------

_INT = rb"[-+]?\d+"
_CORNER_FORMS = (   # (regex of one corner, separator to blank out, numbers per corner, has vt)
    (_INT + rb"/" + _INT + rb"/" + _INT, b"/", 3, True),
    (_INT + rb"/" + _INT, b"/", 2, True),
    (_INT + rb"//" + _INT, b"//", 2, False),
)
_CORNER_RES = [(re.compile(rb"\s*" + c + rb"(?:\s+" + c + rb")*\s*"), sep, k, vt) for c, sep, k, vt in _CORNER_FORMS]

# map_Kd options and how many arguments each takes (-o/-s/-t take 1 to 3 numbers)
_MTL_OPTIONS = {"-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1, "-imfchan": 1,
                "-mm": 2, "-texres": 1, "-type": 1, "-o": 3, "-s": 3, "-t": 3}


def _decode(b: bytes) -> str:
    return b.decode("utf-8", errors="surrogateescape").strip()


def _logical_lines(data: bytes):
    """Lines with ``\\`` continuations joined; and the 1-based file line of each (None: line i+1)."""
    lines = data.split(b"\n")
    if b"\\\n" not in data and b"\\\r\n" not in data:
        return lines, None
    out, numbers = [], []
    pending, start = None, 0
    for i, line in enumerate(lines):
        stripped = line.rstrip(b"\r")
        if pending is None:
            start = i + 1
            pending = b""
        if stripped.endswith(b"\\"):
            pending += stripped[:-1] + b" "
            continue
        out.append(pending + line)
        numbers.append(start)
        pending = None
    if pending is not None:
        out.append(pending)
        numbers.append(start)
    return out, numbers


def _parse_rows(rests: list, lnos: list, path, what: str, min_count: int) -> tuple:
    """Float rows of ``v``/``vt`` lines: (N, min_count) array, padded with 0 where a line has fewer optional
    values.  Returns (array, counts)."""
    n = len(rests)
    if n == 0:
        return np.zeros((0, min_count)), np.zeros(0, np.int64)
    text = b" ".join(rests)
    if b"#" in text:                       # comments after the values
        rests = [r.split(b"#", 1)[0] for r in rests]
        text = b" ".join(rests)
    counts = np.fromiter(map(len, map(bytes.split, rests)), dtype=np.int64, count=n)
    try:
        flat = np.array(list(map(float, text.split())), dtype=np.float64)
    except ValueError:
        for r, ln in zip(rests, lnos):
            for tok in r.split():
                try:
                    float(tok)
                except ValueError:
                    raise Deep4DError(f"{path} line {ln}: malformed number {_decode(tok)!r} in {what}") from None
        raise  # pragma: no cover  (the loop above finds it)
    need = 3 if what == "vertex" else 1
    if int(counts.min()) < need:
        k = int(np.argmax(counts < need))
        raise Deep4DError(f"{path} line {lnos[k]}: {what} with {int(counts[k])} value(s), needs {need}")
    if int(counts.min()) == int(counts.max()):
        rows = flat.reshape(n, int(counts[0]))
        if rows.shape[1] >= min_count:
            return rows[:, :min_count], counts
        out = np.zeros((n, min_count))
        out[:, :rows.shape[1]] = rows
        return out, counts
    starts = np.cumsum(counts) - counts
    out = np.zeros((n, min_count))
    for j in range(min_count):
        has = counts > j
        out[has, j] = flat[starts[has] + j]
    return out, counts


def _parse_face_corners(rests: list, lnos: list, path):
    """Corner indices of all ``f`` lines as in the file (1-based or negative):
    (sizes, v, vt or None, mask of corners without vt or None)."""
    n = len(rests)
    text = b" ".join(rests)
    if b"#" in text:                       # comments after the corners
        rests = [r.split(b"#", 1)[0] for r in rests]
        text = b" ".join(rests)
    sizes = np.fromiter(map(len, map(bytes.split, rests)), dtype=np.int64, count=n)
    if int(sizes.min()) < 3:
        k = int(np.argmax(sizes < 3))
        raise Deep4DError(f"{path} line {lnos[k]}: face with {int(sizes[k])} corner(s), needs at least 3")
    ncorner = int(sizes.sum())
    if b"/" not in text:                   # plain "f 1 2 3": int() itself rejects anything malformed
        try:
            nums = np.array(list(map(int, text.split())), dtype=np.int64)
        except ValueError:
            return _parse_face_corners_slow(rests, lnos, path, sizes)
        return sizes, nums, None, None
    for rx, sep, k, has_vt in _CORNER_RES:
        if rx.fullmatch(text):
            text = text.replace(sep, b" ")
            nums = np.array(list(map(int, text.split())), dtype=np.int64).reshape(ncorner, k)
            return sizes, nums[:, 0], (nums[:, 1] if has_vt else None), None
    return _parse_face_corners_slow(rests, lnos, path, sizes)


def _parse_face_corners_slow(rests, lnos, path, sizes):
    """Corner by corner, for files mixing corner forms; names the line of anything malformed."""
    ncorner = int(sizes.sum())
    v = np.empty(ncorner, dtype=np.int64)
    vt = np.ones(ncorner, dtype=np.int64)
    no_vt = np.zeros(ncorner, dtype=bool)
    pos = 0
    any_vt = False
    for rest, ln in zip(rests, lnos):
        with_vt = 0
        toks = rest.split()
        for tok in toks:
            parts = tok.split(b"/")
            try:
                if len(parts) > 3 or not parts[0]:
                    raise ValueError
                v[pos] = int(parts[0])
                if len(parts) > 1 and parts[1]:
                    vt[pos] = int(parts[1])
                    with_vt += 1
                else:
                    no_vt[pos] = True
                if len(parts) > 2 and parts[2]:
                    int(parts[2])
            except ValueError:
                raise Deep4DError(f"{path} line {ln}: malformed face corner {_decode(tok)!r}") from None
            pos += 1
        if 0 < with_vt < len(toks):
            raise Deep4DError(f"{path} line {ln}: face has texture coordinates on some corners and not on others")
        any_vt |= with_vt > 0
    return sizes, v, (vt if any_vt else None), (no_vt if any_vt and no_vt.any() else None)


def _resolve_indices(idx: np.ndarray, defined_before, total: int, sizes, lnos, path, what: str, skip=None):
    """1-based / negative OBJ indices -> 0-based, checked against ``total``.  ``defined_before()`` gives per
    corner how many elements were defined before its line (only called when negative indices occur)."""
    out = idx - 1
    neg = idx < 0
    if neg.any():
        out = np.where(neg, idx + defined_before(), out)
    if skip is None:
        c = checks.first_outside(out, total)
    else:
        kept = np.flatnonzero(~skip)
        c = checks.first_outside(out[kept], total)
        c = None if c is None else int(kept[c])
    if c is not None:
        face = int(np.searchsorted(np.cumsum(sizes), c, side="right"))
        i = int(idx[c])
        if i == 0:
            reason = f"face refers to {what} 0 (OBJ indices start at 1)"
        elif i < 0:
            reason = f"face refers to {what} {i}, only {int(out[c] - i)} defined before this line"
        else:
            reason = f"face refers to {what} {i}, file has {total}"
        raise Deep4DError(f"{path} line {lnos[face]}: {reason}")
    return out


def _mtl_texture_path(rest: str, mtl_dir: Path) -> Path | None:
    """The file name of a ``map_Kd`` statement, after its options; spaces inside the name are kept."""
    s = rest.strip()
    while s.startswith("-"):
        parts = s.split(None, 1)
        opt = parts[0].lower()
        s = parts[1].lstrip() if len(parts) > 1 else ""
        nargs = _MTL_OPTIONS.get(opt, 1)
        for j in range(nargs):
            parts = s.split(None, 1)
            if not parts:
                break
            if opt in ("-o", "-s", "-t") and j > 0:
                try:
                    float(parts[0])
                except ValueError:
                    break
            s = parts[1].lstrip() if len(parts) > 1 else ""
    if not s:
        return None
    name = s.replace("\\", "/")
    if len(name) >= 2 and name[0] == name[-1] == '"':
        name = name[1:-1]
    p = Path(name)
    return p if p.is_absolute() else mtl_dir / p


def _read_mtl(path: Path, textures: dict) -> None:
    current = None
    for raw in _read_bytes(path).split(b"\n"):
        parts = raw.split(None, 1)
        if not parts:
            continue
        key = parts[0].lower()
        if key == b"newmtl":
            current = _decode(parts[1]) if len(parts) > 1 else ""
        elif key == b"map_kd" and current is not None and len(parts) > 1:
            tex = _mtl_texture_path(_decode(parts[1]), path.parent)
            if tex is not None and current not in textures:
                textures[current] = tex


def _obj_materials(path: Path, mtllibs: list, used: list, warnings: list) -> MaterialInfo | None:
    if not mtllibs:
        return None
    info = MaterialInfo(used=used)
    for rest in mtllibs:
        whole = path.parent / rest.replace("\\", "/")
        names = [whole] if whole.is_file() else [path.parent / r.replace("\\", "/") for r in rest.split()]
        for lib in names:
            info.libraries.append(lib)
            if lib.is_file():
                _read_mtl(lib, info.textures)
            else:
                warnings.append(f"{path}: material library {lib.name} not found")
    for name in used:
        if name in info.textures:
            info.texture = info.textures[name]
            break
    if info.texture is None and not used and len(info.textures) == 1:
        info.texture = next(iter(info.textures.values()))
    textured = [n for n in used if n in info.textures]
    if len({info.textures[n] for n in textured}) > 1:
        warnings.append(f"{path}: materials use {len(textured)} different textures; only "
                        f"{info.texture.name} is used")
    return info


def read_obj(path) -> MeshData:
    """Read a Wavefront OBJ: ``v`` (x y z [w] or x y z r g b), ``vt``, ``f`` with ``v``, ``v/vt``,
    ``v/vt/vn`` or ``v//vn`` corners (negative indices count back), ``mtllib``/``usemtl``; ``vn``, ``o``,
    ``g``, ``s``, ``l``, comments and anything else are skipped.  Raises :class:`Deep4DError` naming the line
    for malformed numbers, bad face indices or mixed corner texture coordinates, and for files without
    vertices or faces.
    """
    path_s = str(path)
    data = _read_bytes(path)
    lines, numbers = _logical_lines(data)
    groups = {b"v": ([], []), b"vt": ([], []), b"f": ([], [])}
    get = groups.get
    mtllibs, used = [], []
    for i, line in enumerate(lines):
        parts = line.split(None, 1)
        if not parts:
            continue
        g = get(parts[0])
        if g is not None:
            g[0].append(parts[1] if len(parts) > 1 else b"")
            g[1].append(i)
        elif parts[0] == b"usemtl" and len(parts) > 1:
            name = _decode(parts[1])
            if name not in used:
                used.append(name)
        elif parts[0] == b"mtllib" and len(parts) > 1:
            mtllibs.append(_decode(parts[1]))
    lineno = (lambda i: i + 1) if numbers is None else (lambda i: numbers[i])
    (v_rest, v_idx), (vt_rest, vt_idx), (f_rest, f_idx) = groups[b"v"], groups[b"vt"], groups[b"f"]
    v_ln = [lineno(i) for i in v_idx]
    if not v_rest:
        raise Deep4DError(f"{path_s}: no vertices")
    if not f_rest:
        raise Deep4DError(f"{path_s}: no faces")
    f_ln = [lineno(i) for i in f_idx]
    vt_ln = [lineno(i) for i in vt_idx]

    verts, _ = _parse_rows(v_rest, v_ln, path_s, "vertex", 3)
    _finite_check(verts, path_s, "vertex", 1, lambda k: v_ln[k])
    sizes, cv, cvt, no_vt = _parse_face_corners(f_rest, f_ln, path_s)
    corner_face = None

    def before(kind_idx):
        def f():
            nonlocal corner_face
            if corner_face is None:
                corner_face = np.repeat(np.arange(len(sizes)), sizes)
            per_face = np.searchsorted(np.asarray(kind_idx), np.asarray(f_idx))
            return per_face[corner_face]
        return f

    warnings: list[str] = []
    cv = _resolve_indices(cv, before(v_idx), len(verts), sizes, f_ln, path_s, "vertex")
    tri, face_poly = _fan(sizes)
    faces = cv[tri].astype(np.int32)
    uv = None
    if cvt is not None:
        tex, _ = _parse_rows(vt_rest, vt_ln, path_s, "texture coordinate", 2)
        _finite_check(tex, path_s, "texture coordinate", 1, lambda k: vt_ln[k])
        cvt = _resolve_indices(cvt, before(vt_idx), len(tex), sizes, f_ln, path_s, "texture coordinate", no_vt)
        if no_vt is None:
            corner_uv = tex[cvt]
        else:
            corner_uv = tex[np.where(no_vt, 0, cvt)] if len(tex) else np.zeros((len(cvt), 2))
            corner_uv[no_vt] = 0.0
            nmiss = int(np.count_nonzero(np.add.reduceat(no_vt, np.cumsum(sizes) - sizes)))
            warnings.append(f"{path_s}: {nmiss} face(s) have no texture coordinates (set to 0, 0)")
        uv = corner_uv[tri].astype(np.float32)
    materials = _obj_materials(Path(path), mtllibs, used, warnings)
    return MeshData(path_s, verts, faces, uv, sizes.astype(np.int32), face_poly, materials, warnings)


# -- PLY ---------------------------------------------------------------------------------------------------

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_UV_NAMES = (("u", "v"), ("s", "t"), ("texture_u", "texture_v"), ("texture_s", "texture_t"))


MAX_PLY_ELEMENTS = 100_000_000


@dataclass
class _PlyProp:
    name: str
    type: str                 # numpy type code without byte order
    count_type: str | None    # list properties: the type of the count


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list


def _ply_header(data: bytes, path):
    if not data.startswith(b"ply"):
        raise Deep4DError(f"{path}: not a PLY file")
    end = data.find(b"end_header")
    if end < 0:
        raise Deep4DError(f"{path}: PLY header has no end_header line")
    nl = data.find(b"\n", end)
    body_start = len(data) if nl < 0 else nl + 1
    fmt = None
    elements: list[_PlyElement] = []
    for ln, raw in enumerate(data[:end].split(b"\n")[1:], start=2):
        words = raw.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
                if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
                    raise Deep4DError(f"{path}: unknown PLY format {fmt!r}")
            elif words[0] == "element":
                elements.append(_PlyElement(words[1], int(words[2]), []))
            elif words[0] == "property":
                if not elements:
                    raise ValueError
                if words[1] == "list":
                    elements[-1].props.append(_PlyProp(words[4], _PLY_TYPES[words[3]], _PLY_TYPES[words[2]]))
                else:
                    elements[-1].props.append(_PlyProp(words[2], _PLY_TYPES[words[1]], None))
            else:
                raise ValueError
        except (ValueError, IndexError, KeyError):
            raise Deep4DError(f"{path} line {ln}: malformed PLY header line {raw.decode('ascii', 'replace').strip()!r}") from None
    if fmt is None:
        raise Deep4DError(f"{path}: PLY header has no format line")
    _check_ply_counts(elements, fmt, len(data) - body_start, path)
    return fmt, elements, body_start


def _ply_min_bytes(el: _PlyElement, fmt: str) -> int:
    """The fewest bytes one instance of ``el`` can take in the file (lists counted as empty)."""
    if fmt == "ascii":
        return 2 * len(el.props)              # a digit and a separator per value (a list: its count)
    return sum(np.dtype(p.count_type if p.count_type else p.type).itemsize for p in el.props)


def _check_ply_counts(elements, fmt: str, body_bytes: int, path) -> None:
    """Every element count of the header is possible for this file, before any array is sized from it."""
    need = 0
    for el in elements:
        if el.count < 0 or el.count > MAX_PLY_ELEMENTS:
            raise Deep4DError(f"{path}: PLY header claims {el.count:,} {el.name!r} elements; at most "
                              f"{MAX_PLY_ELEMENTS:,} are read")
        need += el.count * _ply_min_bytes(el, fmt)
        if need > body_bytes + 1:
            raise Deep4DError(f"{path}: truncated PLY file (the header claims {el.count:,} {el.name!r} elements, "
                              f"the {body_bytes:,} bytes after it cannot hold them)")


def _ply_read_binary(data: bytes, pos: int, el: _PlyElement, order: str, path):
    """Columns of one binary element: scalars as arrays, lists as (counts, flat values).  Returns (cols, pos)."""
    n = el.count
    props = el.props
    lists = [p for p in props if p.count_type is not None]
    remaining = len(data) - pos

    def truncated():
        return Deep4DError(f"{path}: truncated PLY file (ends inside element {el.name!r}, {n} expected)")

    if not lists:
        dt = np.dtype([(f"p{i}", order + p.type) for i, p in enumerate(props)])
        if dt.itemsize * n > remaining:
            raise truncated()
        arr = np.frombuffer(data, dtype=dt, count=n, offset=pos)
        return {p.name: arr[f"p{i}"] for i, p in enumerate(props)}, pos + dt.itemsize * n
    if n == 0:
        return {p.name: (np.zeros(0, np.int64), np.zeros(0)) if p.count_type else np.zeros(0) for p in props}, pos
    # fast path: every instance has the same list lengths as the first
    first_counts = []
    off = pos
    for p in props:
        if p.count_type is None:
            off += np.dtype(p.type).itemsize
            continue
        csize = np.dtype(p.count_type).itemsize
        if off + csize > len(data):
            raise truncated()
        c = int(np.frombuffer(data, dtype=order + p.count_type, count=1, offset=off)[0])
        if c < 0:
            raise Deep4DError(f"{path}: corrupt PLY file (negative list length in element {el.name!r})")
        first_counts.append(c)
        off += csize + c * np.dtype(p.type).itemsize
    fields, k = [], 0
    for i, p in enumerate(props):
        if p.count_type is None:
            fields.append((f"p{i}", order + p.type))
        else:
            fields.append((f"n{i}", order + p.count_type))
            if first_counts[k]:
                fields.append((f"p{i}", order + p.type, (first_counts[k],)))
            k += 1
    dt = np.dtype(fields)
    if dt.itemsize * n <= remaining:
        arr = np.frombuffer(data, dtype=dt, count=n, offset=pos)
        k, same = 0, True
        for i, p in enumerate(props):
            if p.count_type is not None:
                same = same and bool((arr[f"n{i}"] == first_counts[k]).all())
                k += 1
        if same:
            cols, k = {}, 0
            for i, p in enumerate(props):
                if p.count_type is None:
                    cols[p.name] = arr[f"p{i}"]
                else:
                    c = first_counts[k]
                    flat = arr[f"p{i}"].reshape(-1) if c else np.zeros(0)
                    cols[p.name] = (np.full(n, c, dtype=np.int64), flat)
                    k += 1
            return cols, pos + dt.itemsize * n
    # general case: walk the instances, noting where each value or list starts
    layout = []
    for p in props:
        isize = np.dtype(p.type).itemsize
        cst = None if p.count_type is None else struct.Struct(order + np.dtype(p.count_type).char)
        layout.append((cst, isize, np.empty(n, np.int64), np.ones(n, np.int64)))
    off = pos
    try:
        for i in range(n):
            for cst, isize, offs, cnts in layout:
                if cst is None:
                    offs[i] = off
                    off += isize
                else:
                    c = cst.unpack_from(data, off)[0]
                    off += cst.size
                    offs[i] = off
                    cnts[i] = c
                    off += c * isize
            if off > len(data):
                raise struct.error
    except struct.error:
        raise truncated() from None
    raw = np.frombuffer(data, dtype=np.uint8)
    cols = {}
    for p, (cst, isize, offs, cnts) in zip(props, layout):
        total = int(cnts.sum())
        rel = np.arange(total) - np.repeat(np.cumsum(cnts) - cnts, cnts)
        item_off = np.repeat(offs, cnts) + rel * isize
        vals = raw[(item_off[:, None] + np.arange(isize)).reshape(-1)].view(order + p.type).astype(p.type)
        cols[p.name] = vals if cst is None else (cnts, vals)
    return cols, off


def _ply_read_ascii(tokens: list, pos: int, el: _PlyElement, path):
    n = el.count
    props = el.props

    def nums(seq, what):
        try:
            return np.array(list(map(float, seq)), dtype=np.float64)
        except ValueError:
            raise Deep4DError(f"{path}: malformed number in PLY element {el.name!r} ({what})") from None

    def truncated():
        return Deep4DError(f"{path}: truncated PLY file (ends inside element {el.name!r}, {n} expected)")

    if not any(p.count_type for p in props):
        k = len(props)
        if pos + n * k > len(tokens):
            raise truncated()
        arr = nums(tokens[pos:pos + n * k], "values").reshape(n, k)
        return {p.name: arr[:, i] for i, p in enumerate(props)}, pos + n * k
    if n == 0:
        return {p.name: (np.zeros(0, np.int64), np.zeros(0)) if p.count_type else np.zeros(0) for p in props}, pos
    # fast path: all instances shaped like the first
    first, off = [], pos
    try:
        for p in props:
            if p.count_type is None:
                off += 1
            else:
                c = int(tokens[off])
                first.append(c)
                off += 1 + c
    except (ValueError, IndexError):
        raise truncated() from None
    width = off - pos
    if pos + n * width <= len(tokens):
        block = nums(tokens[pos:pos + n * width], "values").reshape(n, width)
        col, k, same, cols = 0, 0, True, {}
        for p in props:
            if p.count_type is None:
                cols[p.name] = block[:, col]
                col += 1
            else:
                c = first[k]
                same = same and bool((block[:, col] == c).all())
                cols[p.name] = (np.full(n, c, dtype=np.int64), block[:, col + 1:col + 1 + c].reshape(-1))
                col += 1 + c
                k += 1
        if same:
            return cols, pos + n * width
    # general case: walk
    cols = {p.name: ([], []) for p in props}
    off = pos
    try:
        for _ in range(n):
            for p in props:
                if p.count_type is None:
                    cols[p.name][1].append(tokens[off])
                    off += 1
                else:
                    c = int(tokens[off])
                    cols[p.name][0].append(c)
                    cols[p.name][1].extend(tokens[off + 1:off + 1 + c])
                    off += 1 + c
        if off > len(tokens):
            raise IndexError
    except (ValueError, IndexError):
        raise truncated() from None
    out = {}
    for p in props:
        cnt, vals = cols[p.name]
        out[p.name] = (np.array(cnt, dtype=np.int64), nums(vals, p.name)) if p.count_type else nums(vals, p.name)
    return out, off


def read_ply(path) -> MeshData:
    """Read a PLY mesh (ascii, binary little or big endian): vertex ``x y z`` plus optional per-vertex
    ``u v`` / ``s t`` / ``texture_u texture_v``, faces ``vertex_indices`` (or ``vertex_index``) lists and an
    optional per-face ``texcoord`` list (2 numbers per corner).  Other elements and properties are skipped.
    """
    path_s = str(path)
    data = _read_bytes(path)
    fmt, elements, pos = _ply_header(data, path_s)
    cols_by_el = {}
    if fmt == "ascii":
        tokens = data[pos:].split()
        tpos = 0
        for el in elements:
            cols_by_el[el.name], tpos = _ply_read_ascii(tokens, tpos, el, path_s)
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        for el in elements:
            cols_by_el[el.name], pos = _ply_read_binary(data, pos, el, order, path_s)
    vert = cols_by_el.get("vertex")
    if vert is None or not all(k in vert for k in "xyz"):
        raise Deep4DError(f"{path_s}: PLY file has no vertex element with x, y, z")
    verts = np.stack([np.asarray(vert[k], dtype=np.float64) for k in "xyz"], axis=1)
    if len(verts) == 0:
        raise Deep4DError(f"{path_s}: no vertices")
    _finite_check(verts, path_s, "vertex", 0)
    face = cols_by_el.get("face")
    key = None if face is None else next((k for k in ("vertex_indices", "vertex_index") if k in face), None)
    if face is None or key is None or not isinstance(face[key], tuple) or len(face[key][0]) == 0:
        raise Deep4DError(f"{path_s}: no faces")
    sizes, flat = face[key]
    if int(sizes.min()) < 3:
        k = int(np.argmax(sizes < 3))
        raise Deep4DError(f"{path_s}: face {k} has {int(sizes[k])} corner(s), needs at least 3")
    cv = flat.astype(np.int64)
    c = checks.first_outside(cv, len(verts))
    if c is not None:
        k = int(np.searchsorted(np.cumsum(sizes), c, side="right"))
        raise Deep4DError(f"{path_s}: face {k} refers to vertex {int(cv[c])}, file has {len(verts)} "
                          f"(numbered from 0)")
    corner_uv = None
    tc = face.get("texcoord")
    if isinstance(tc, tuple):
        tcounts, tvals = tc
        if not np.array_equal(tcounts, 2 * sizes):
            k = int(np.argmax(tcounts != 2 * sizes))
            raise Deep4DError(f"{path_s}: face {k} has {int(tcounts[k])} texcoord values for "
                              f"{int(sizes[k])} corners (needs 2 per corner)")
        corner_uv = np.asarray(tvals, dtype=np.float64).reshape(-1, 2)
    else:
        for un, vn in _UV_NAMES:
            if un in vert and vn in vert:
                per_vertex = np.stack([np.asarray(vert[un], np.float64), np.asarray(vert[vn], np.float64)], 1)
                corner_uv = per_vertex[cv]
                break
    if corner_uv is not None:
        _finite_check(corner_uv, path_s, "texture coordinate (corner)", 0)
    tri, face_poly = _fan(sizes)
    faces = cv[tri].astype(np.int32)
    uv = None if corner_uv is None else corner_uv[tri].astype(np.float32)
    return MeshData(path_s, verts, faces, uv, sizes.astype(np.int32), face_poly, None, [])


def read_mesh(path) -> MeshData:
    """:func:`read_obj` or :func:`read_ply` by the file's extension."""
    ext = Path(path).suffix.lower()
    if ext == ".obj":
        return read_obj(path)
    if ext == ".ply":
        return read_ply(path)
    raise Deep4DError(f"{path}: unsupported mesh format {ext or '(no extension)'!r}; use .obj or .ply")


# -- writing OBJ -------------------------------------------------------------------------------------------

def _fmt_rows(prefix: str, arr: np.ndarray) -> str:
    if len(arr) == 0:
        return ""
    k = arr.shape[1]
    line = prefix + " " + " ".join(["%r"] * k) + "\n"
    return (line * len(arr)) % tuple(arr.reshape(-1).tolist())


def _atomic_write_text(path: Path, text: str) -> None:
    with atomic_open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(text)


def write_obj(path, vertices, faces, uv=None, *, mtl_texture=None) -> None:
    """Write a plain OBJ (atomically).

    ``vertices`` (V, 3); ``faces`` (F, k) 0-based, all polygons with k corners; ``uv`` None, (F, k, 2) per
    corner (equal values are shared) or (V, 2) per vertex.  ``mtl_texture``: an image path; a ``<stem>.mtl``
    with one material whose ``map_Kd`` is that image (relative to the OBJ's folder when possible) is written
    beside the OBJ and used.
    """
    path = Path(path)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise Deep4DError(f"{path}: vertices must be (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] < 3:
        raise Deep4DError(f"{path}: faces must be (F, k>=3), got {faces.shape}")
    checks.check_index_range(faces, len(vertices), f"{path}")
    parts = ["# written by Deep4D\n"]
    if mtl_texture is not None:
        mtl_path = path.with_suffix(".mtl")
        tex = Path(mtl_texture)
        try:
            tex_ref = os.path.relpath(tex.absolute(), path.parent.absolute())
        except ValueError:          # another drive on Windows
            tex_ref = str(tex.absolute())
        tex_ref = tex_ref.replace(os.sep, "/")
        _atomic_write_text(mtl_path, f"# written by Deep4D\nnewmtl material\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\n"
                                     f"d 1\nillum 1\nmap_Kd {tex_ref}\n")
        parts.append(f"mtllib {mtl_path.name}\n")
    parts.append(_fmt_rows("v", vertices))
    k = faces.shape[1]
    f1 = faces + 1
    if uv is None:
        idx = f1
        parts.append("usemtl material\n" if mtl_texture is not None else "")
        parts.append(_fmt_rows("f", idx))
    else:
        uv = np.asarray(uv, dtype=np.float64)
        if uv.shape == (len(faces), k, 2):
            table, inv = np.unique(uv.reshape(-1, 2), axis=0, return_inverse=True)
            tidx = inv.reshape(len(faces), k) + 1
        elif uv.shape == (len(vertices), 2):
            table, tidx = uv, f1
        else:
            raise Deep4DError(f"{path}: uv must be (F, {k}, 2) or (V, 2), got {uv.shape}")
        parts.append(_fmt_rows("vt", table))
        if mtl_texture is not None:
            parts.append("usemtl material\n")
        pair = np.stack((f1, tidx), axis=2).reshape(len(faces), 2 * k)
        line = "f " + " ".join(["%d/%d"] * k) + "\n"
        parts.append((line * len(faces)) % tuple(pair.reshape(-1).tolist()))
    _atomic_write_text(path, "".join(parts))
