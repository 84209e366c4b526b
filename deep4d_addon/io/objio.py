"""Wavefront OBJ files: the reader (:func:`read_obj`, with its materials' ``map_Kd`` textures) and a small
writer (:func:`write_obj`).

Mesh-sequence importers read one file per frame, so parsing is done in bulk: the lines of an OBJ are sorted
by their first word, and each kind (``v``, ``vt``, ``f``) is converted with one pass over all its numbers.
Coordinates are returned exactly as stored (no axis change, no scaling); indices are 0-based in the returned
arrays.  Messages name OBJ vertices 1-based and OBJ lines by number, as a text editor shows them.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from ..core import checks
from ..core.fileio import atomic_open, read_bytes
from ..core.errors import Deep4DError
from .meshdata import MaterialInfo, MeshData, check_finite_rows, fan_triangulate

# -- reading OBJ -------------------------------------------------------------------------------------------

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
    for raw in read_bytes(path).split(b"\n"):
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
    data = read_bytes(path)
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
    check_finite_rows(verts, path_s, "vertex", 1, lambda k: v_ln[k])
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
    tri, face_poly = fan_triangulate(sizes)
    faces = cv[tri].astype(np.int32)
    uv = None
    if cvt is not None:
        tex, _ = _parse_rows(vt_rest, vt_ln, path_s, "texture coordinate", 2)
        check_finite_rows(tex, path_s, "texture coordinate", 1, lambda k: vt_ln[k])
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


# -- writing OBJ -------------------------------------------------------------------------------------------

def format_rows(prefix: str, arr: np.ndarray, fmt: str = "%r") -> str:
    """OBJ lines ``<prefix> a b c`` of each row of ``arr``, each value by ``fmt`` (``%r``: exact floats)."""
    if len(arr) == 0:
        return ""
    k = arr.shape[1]
    line = prefix + " " + " ".join([fmt] * k) + "\n"
    return (line * len(arr)) % tuple(arr.reshape(-1).tolist())


def corner_uv_table(uv: np.ndarray, shape: tuple) -> tuple[np.ndarray, np.ndarray]:
    """(the distinct UVs (T, 2), each corner's 1-based index into them, ``shape`` (F, k)) of per-corner UVs."""
    table, inv = np.unique(np.asarray(uv, dtype=np.float64).reshape(-1, 2), axis=0, return_inverse=True)
    return table, inv.reshape(shape) + 1


def face_uv_lines(f1: np.ndarray, tidx: np.ndarray) -> str:
    """``f v/vt ...`` lines of 1-based vertex and UV indices (F, k) each."""
    k = f1.shape[1]
    pair = np.stack((f1, tidx), axis=2).reshape(len(f1), 2 * k)
    line = "f " + " ".join(["%d/%d"] * k) + "\n"
    return (line * len(f1)) % tuple(pair.reshape(-1).tolist())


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
    parts.append(format_rows("v", vertices))
    k = faces.shape[1]
    f1 = faces + 1
    if uv is None:
        idx = f1
        parts.append("usemtl material\n" if mtl_texture is not None else "")
        parts.append(format_rows("f", idx))
    else:
        uv = np.asarray(uv, dtype=np.float64)
        if uv.shape == (len(faces), k, 2):
            table, tidx = corner_uv_table(uv, (len(faces), k))
        elif uv.shape == (len(vertices), 2):
            table, tidx = uv, f1
        else:
            raise Deep4DError(f"{path}: uv must be (F, {k}, 2) or (V, 2), got {uv.shape}")
        parts.append(format_rows("vt", table))
        if mtl_texture is not None:
            parts.append("usemtl material\n")
        parts.append(face_uv_lines(f1, tidx))
    _atomic_write_text(path, "".join(parts))
