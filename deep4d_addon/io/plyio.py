"""PLY mesh files (ascii, binary little or big endian) read into a :class:`.meshdata.MeshData`
(:func:`read_ply`).

Binary PLY elements are read as numpy structured arrays.  Coordinates are returned exactly as stored;
messages name PLY vertices and faces 0-based, as the file numbers them.

A PLY header's element counts are checked before anything is allocated: at most :data:`MAX_PLY_ELEMENTS`
(100 million) instances of an element, and no more than the rest of the file can hold (each instance takes
at least its fixed-size fields in a binary file, at least two bytes a value in an ascii one).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from ..core import checks
from ..core.fileio import read_bytes
from ..core.errors import Deep4DError
from .meshdata import MeshData, check_finite_rows, fan_triangulate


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
    data = read_bytes(path)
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
    check_finite_rows(verts, path_s, "vertex", 0)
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
        check_finite_rows(corner_uv, path_s, "texture coordinate (corner)", 0)
    tri, face_poly = fan_triangulate(sizes)
    faces = cv[tri].astype(np.int32)
    uv = None if corner_uv is None else corner_uv[tri].astype(np.float32)
    return MeshData(path_s, verts, faces, uv, sizes.astype(np.int32), face_poly, None, [])
