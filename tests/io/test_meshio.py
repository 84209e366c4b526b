"""OBJ / PLY mesh reading and OBJ writing (deep4d_addon.io.objio, plyio and meshio.read_mesh), on real sequences and on Blender's exporters."""
import struct

import numpy as np
import pytest

from deep4d_addon.io import meshio, objio, plyio
from deep4d_addon.core.errors import Deep4DError


def write_text(path, text):
    path.write_text(text, encoding="utf-8")
    return path


def err(fn, *args):
    with pytest.raises(Deep4DError) as e:
        fn(*args)
    return str(e.value)


# -- real sequences -------------------------------------------------------------------------------------------

def test_crane_parses_with_the_right_counts(shared_data):
    path = shared_data / "meshseq" / "vlasic_crane" / "mesh_0000.obj"
    mesh = objio.read_obj(path)
    assert mesh.vertices.shape == (10002, 3) and mesh.vertices.dtype == np.float64
    assert mesh.faces.shape == (20000, 3) and mesh.faces.dtype == np.int32
    assert mesh.uv is None and mesh.materials is None and not mesh.triangulated and mesh.polygon_count == 20000
    # the file's own first lines: "v 0.993908 0.039777 0.129784" and "f 15 57 9818"
    assert mesh.vertices[0].tolist() == [0.993908, 0.039777, 0.129784]
    assert mesh.faces[0].tolist() == [14, 56, 9817]
    assert mesh.faces.min() == 0 and mesh.faces.max() == 10001
    assert meshio.read_mesh(path).faces.tolist() == mesh.faces.tolist()


def test_crane_frames_share_faces(shared_data):
    folder = shared_data / "meshseq" / "vlasic_crane"
    first = objio.read_obj(folder / "mesh_0000.obj")
    for name in ("mesh_0001.obj", "mesh_0030.obj", "mesh_0059.obj"):
        m = objio.read_obj(folder / name)
        assert np.array_equal(m.faces, first.faces)
        assert not np.array_equal(m.vertices, first.vertices)      # it moves


def test_cat_quads_are_triangulated_with_uv(shared_data):
    path = shared_data / "meshseq" / "lowpoly_cat_run" / "cat_000001.obj"
    mesh = objio.read_obj(path)
    assert mesh.vertices.shape == (398, 3)
    assert mesh.polygon_count == 482 and np.bincount(mesh.polygon_sizes).tolist() == [0, 0, 0, 170, 312]
    assert mesh.faces.shape == (170 + 624, 3) and mesh.triangulated
    assert mesh.uv.shape == (794, 3, 2) and mesh.uv.dtype == np.float32
    assert mesh.materials.libraries == [path.with_suffix(".mtl")]
    assert mesh.materials.used == ["None"] and mesh.texture is None   # its .mtl names no image
    # check the first quad against the file text, by hand
    lines = path.read_text().splitlines()
    vts = [list(map(float, l.split()[1:3])) for l in lines if l.startswith("vt ")]
    flines = [l for l in lines if l.startswith("f ")]
    q = next(i for i, l in enumerate(flines) if len(l.split()) == 5)
    corners = [tuple(int(x) for x in c.split("/")) for c in flines[q].split()[1:]]
    tri = int(np.flatnonzero(mesh.face_polygon == q)[0])
    assert np.array_equal(mesh.face_polygon[tri:tri + 2], [q, q])
    want = [[corners[0], corners[1], corners[2]], [corners[0], corners[2], corners[3]]]
    for k in range(2):
        assert mesh.faces[tri + k].tolist() == [c[0] - 1 for c in want[k]]
        assert np.allclose(mesh.uv[tri + k], [vts[c[1] - 1] for c in want[k]])


def test_every_cat_frame_has_the_same_faces_and_uv(shared_data):
    files = sorted((shared_data / "meshseq" / "lowpoly_cat_run").glob("*.obj"))
    assert len(files) > 10
    first = objio.read_obj(files[0])
    for f in files[1:]:
        m = objio.read_obj(f)
        assert np.array_equal(m.faces, first.faces), f.name
        assert np.allclose(m.uv, first.uv), f.name


def test_horse_parses(shared_data):
    mesh = meshio.read_mesh(shared_data / "meshseq" / "sumner_horse_gallop" / "0001.obj")
    assert mesh.vertices.shape == (8431, 3) and mesh.faces.shape == (16843, 3) and mesh.uv is None


# -- OBJ syntax --------------------------------------------------------------------------------------------------

SQUARE = """# a unit square and a triangle
o thing
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 2 0 0 1.0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vt 0.5 0.5 0
vn 0 0 1
g group
s 1
usemtl a
f 1/1/1 2/2/1 3/3/1 4/4/1
f 2/5/1 5/1/1 3/2/1
"""


def test_obj_corner_forms_agree(tmp_path):
    ref = objio.read_obj(write_text(tmp_path / "a.obj", SQUARE))
    assert ref.faces.tolist() == [[0, 1, 2], [0, 2, 3], [1, 4, 2]]
    assert ref.polygon_sizes.tolist() == [4, 3] and ref.face_polygon.tolist() == [0, 0, 1]
    assert np.allclose(ref.uv[2], [[0.5, 0.5], [0, 0], [1, 0]])
    assert ref.vertices[4].tolist() == [2, 0, 0]
    variants = {
        "vt.obj": SQUARE.replace("f 1/1/1 2/2/1 3/3/1 4/4/1\nf 2/5/1 5/1/1 3/2/1", "f 1/1 2/2 3/3 4/4\nf 2/5 5/1 3/2"),
        "neg.obj": SQUARE.replace("f 1/1/1 2/2/1 3/3/1 4/4/1", "f -5/-5/-1 -4/-4/-1 -3/-3/-1 -2/-2/-1"),
        "crlf.obj": SQUARE.replace("\n", "\r\n").replace(" ", "\t"),
        "cont.obj": SQUARE.replace("f 2/5/1 5/1/1 3/2/1", "f 2/5/1 \\\n 5/1/1 \\\n3/2/1"),
        "mixed.obj": SQUARE.replace("f 1/1/1 2/2/1", "f 1/1 2/2/1"),       # corner forms mixed on a line
        "comment.obj": SQUARE.replace("v 1 1 0\n", "v 1 1 0 # corner\n").replace("3/2/1\n", "3/2/1 # tri\n"),
        "color.obj": SQUARE.replace("v 1 0 0\n", "v 1 0 0 0.5 0.5 0.5\n"),
    }
    for name, text in variants.items():
        m = objio.read_obj(write_text(tmp_path / name, text))
        assert m.faces.tolist() == ref.faces.tolist(), name
        assert np.allclose(m.uv, ref.uv), name
    nouv = objio.read_obj(write_text(tmp_path / "vn.obj", SQUARE.replace("/1/1", "//1").replace("/2/1", "//1")
                                      .replace("/3/1", "//1").replace("/4/1", "//1").replace("/5/1", "//1")))
    assert nouv.faces.tolist() == ref.faces.tolist() and nouv.uv is None
    plain = objio.read_obj(write_text(tmp_path / "p.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf -1 -3 -2\n"))
    assert plain.faces.tolist() == [[0, 1, 2], [3, 1, 2]] and plain.uv is None


def test_obj_negative_indices_are_relative_to_their_line(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 5 5 5\nv 6 6 6\nv 7 7 7\nf -3 -2 -1\nf 1 -1 3\n"
    m = objio.read_obj(write_text(tmp_path / "n.obj", text))
    assert m.faces.tolist() == [[0, 1, 2], [3, 4, 5], [0, 5, 2]]


def test_obj_faces_without_uv_next_to_faces_with_uv_warn(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0.25 0.75\nf 1/1 2/1 3/1\nf 1 2 3\n"
    m = objio.read_obj(write_text(tmp_path / "w.obj", text))
    assert np.allclose(m.uv[0], 0.25 * np.array([[1, 3]] * 3)) and np.allclose(m.uv[1], 0)
    assert any("1 face(s) have no texture coordinates" in w for w in m.warnings)


def test_obj_material_texture_resolved_against_the_mtl(tmp_path):
    (tmp_path / "mat").mkdir()
    write_text(tmp_path / "mat" / "lib one.mtl",
               "newmtl plain\nKd 1 1 1\n\nnewmtl skin\nKd 1 1 1\nmap_Kd -s 1 1 1 -o 0.5 -bm 1 -clamp on tex\\my skin.png\n")
    write_text(tmp_path / "other.mtl", "newmtl x\nmap_Kd x.png\n")
    text = "mtllib mat/lib one.mtl\nmtllib other.mtl missing.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl plain\nusemtl skin\nf 1 2 3\n"
    m = objio.read_obj(write_text(tmp_path / "m.obj", text))
    assert m.texture == tmp_path / "mat" / "tex" / "my skin.png"
    assert m.materials.used == ["plain", "skin"]
    assert m.materials.textures == {"skin": tmp_path / "mat" / "tex" / "my skin.png", "x": tmp_path / "x.png"}
    assert m.materials.libraries == [tmp_path / "mat" / "lib one.mtl", tmp_path / "other.mtl", tmp_path / "missing.mtl"]
    assert any("missing.mtl not found" in w for w in m.warnings)


@pytest.mark.parametrize("text,message", [
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 4\n", "line 5: face refers to vertex 4, file has 3"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\n\nf 1 2 0\n", "line 5: face refers to vertex 0 (OBJ indices start at 1)"),
    ("v 0 0 0\nv 1 0 0\nf 1 2 -3\nv 0 1 0\n", "line 3: face refers to vertex -3, only 2 defined before this line"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/2 3/1\n", "line 5: face refers to texture coordinate 2, file has 1"),
    ("# nothing\nf 1 2 3\n", "no vertices"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nl 1 2\n", "no faces"),
    ("v 0 0 0\nv 1 0 0\nv 0 1,5 0\nf 1 2 3\n", "line 3: malformed number '1,5' in vertex"),
    ("v 0 0 0\nv 1 0\nv 0 1 0\nf 1 2 3\n", "line 2: vertex with 2 value(s), needs 3"),
    ("v 0 0 0\nv 1 0 0\nv 0 nan 0\nf 1 2 3\n", "vertex 3 has a NaN or infinite coordinate (line 3)"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 inf\nf 1 2 3\n", "vertex 3 has a NaN or infinite coordinate"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3\n", "line 5: face has texture coordinates on some corners and not on others"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "line 4: face with 2 corner(s), needs at least 3"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x3\n", "line 4: malformed face corner 'x3'"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1/1/1/1 2 3\n", "line 4: malformed face corner '1/1/1/1'"),
])
def test_obj_errors_name_file_and_line(tmp_path, text, message):
    path = write_text(tmp_path / "frame_0003.obj", text)
    msg = err(objio.read_obj, path)
    assert msg.startswith(str(path)) and message in msg, msg


def test_obj_error_line_numbers_count_continuations(tmp_path):
    text = "v 0 0 0 \\\n\nv 1 0 0\nv 0 1 0\nf 1 2 \\\n 3\nf 1 2 9\n"
    msg = err(objio.read_obj, write_text(tmp_path / "c.obj", text))
    assert "line 7: face refers to vertex 9, file has 3" in msg


def test_unknown_extension_and_missing_file(tmp_path):
    assert "unsupported mesh format '.stl'" in err(meshio.read_mesh, tmp_path / "x.stl")
    assert "cannot read" in err(meshio.read_mesh, tmp_path / "none.obj")


# -- write_obj -------------------------------------------------------------------------------------------------------

def test_write_obj_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    verts = rng.normal(size=(30, 3))
    faces = rng.integers(0, 30, (40, 3))
    uv = rng.random((40, 3, 2)).astype(np.float32)
    uv[5] = uv[4]                                                       # shared values are written once
    path = tmp_path / "w.obj"
    objio.write_obj(path, verts, faces, uv)
    m = objio.read_obj(path)
    assert np.array_equal(m.vertices, verts)                            # exact: shortest round-trip floats
    assert np.array_equal(m.faces, faces) and np.array_equal(m.uv, uv)
    assert path.read_text().count("\nvt ") == 40 * 3 - 3
    assert not list(tmp_path.glob(".*.tmp"))
    # per-vertex uv, quads, material texture
    quads = np.array([[0, 1, 2, 3], [4, 5, 6, 7]])
    vuv = rng.random((30, 2))
    (tmp_path / "tex").mkdir()
    objio.write_obj(tmp_path / "q.obj", verts, quads, vuv, mtl_texture=tmp_path / "tex" / "t 1.png")
    q = objio.read_obj(tmp_path / "q.obj")
    assert q.faces.tolist() == [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]]
    assert np.allclose(q.uv, vuv[q.faces])
    assert q.texture == tmp_path / "tex" / "t 1.png" and (tmp_path / "q.mtl").is_file()
    nouv = tmp_path / "n.obj"
    objio.write_obj(nouv, verts, faces)
    assert objio.read_obj(nouv).uv is None
    with pytest.raises(Deep4DError, match="outside"):
        objio.write_obj(nouv, verts, faces + 30)


# -- PLY ---------------------------------------------------------------------------------------------------------------

def write_ply(path, fmt, verts, polys, *, vertex_uv=None, uv_names=("s", "t"), face_uv=None,
              count_type="uchar", index_type="int", extra=True):
    """A PLY writer for the tests, with extra properties (normals, colours, a face flag) to be skipped."""
    order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
    codes = {"uchar": "B", "ushort": "H", "uint": "I", "int": "i", "float": "f", "double": "d", "short": "h"}
    vprops = [("x", "float"), ("y", "float"), ("z", "float")]
    if extra:
        vprops[1:1] = [("confidence", "double")]
        vprops += [("nx", "float"), ("ny", "float"), ("nz", "float"), ("red", "uchar"), ("green", "uchar"),
                   ("blue", "uchar")]
    if vertex_uv is not None:
        vprops += [(uv_names[0], "float"), (uv_names[1], "float")]
    head = [f"ply", f"format {fmt} 1.0", "comment made by the test", f"element vertex {len(verts)}"]
    head += [f"property {t} {n}" for n, t in vprops]
    head += [f"element face {len(polys)}", f"property list {count_type} {index_type} vertex_indices"]
    if face_uv is not None:
        head.append("property list uchar float texcoord")
    if extra:
        head.append("property short flags")
    head += ["element edge 1", "property int vertex1", "property int vertex2", "end_header"]
    rows = []
    for i, v in enumerate(verts):
        vals = {"x": v[0], "y": v[1], "z": v[2], "confidence": 0.5, "nx": 0.0, "ny": 0.0, "nz": 1.0,
                "red": 200, "green": 100, "blue": 7}
        if vertex_uv is not None:
            vals[uv_names[0]], vals[uv_names[1]] = vertex_uv[i]
        rows.append([(vals[n], t) for n, t in vprops])
    frows = []
    for k, p in enumerate(polys):
        r = [(len(p), count_type)] + [(int(i), index_type) for i in p]
        if face_uv is not None:
            r += [(2 * len(p), "uchar")] + [(float(x), "float") for x in np.asarray(face_uv[k]).reshape(-1)]
        if extra:
            r.append((-3, "short"))
        frows.append(r)
    edge = [[(0, "int"), (1, "int")]]
    body = bytearray()
    for r in rows + frows + edge:
        if order is None:
            body += (" ".join(repr(float(v)) if t in ("float", "double") else str(v) for v, t in r) + "\n").encode()
        else:
            for v, t in r:
                body += struct.pack(order + codes[t], v)
    path.write_bytes(("\n".join(head) + "\n").encode() + bytes(body))
    return path


MESH_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0.5], [2, 1, 0.25]], dtype=np.float64)
FMTS = ["ascii", "binary_little_endian", "binary_big_endian"]


@pytest.mark.parametrize("fmt", FMTS)
@pytest.mark.parametrize("count_type,index_type", [("uchar", "int"), ("ushort", "uint"), ("uint", "int")])
def test_ply_triangles_with_vertex_uv(tmp_path, fmt, count_type, index_type):
    tris = np.array([[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])
    vuv = np.arange(12, dtype=np.float64).reshape(6, 2) / 16
    path = write_ply(tmp_path / "t.ply", fmt, MESH_V, tris, vertex_uv=vuv, count_type=count_type, index_type=index_type)
    m = plyio.read_ply(path)
    assert np.array_equal(m.vertices, MESH_V.astype(np.float32))
    assert m.faces.tolist() == tris.tolist() and m.faces.dtype == np.int32
    assert np.array_equal(m.uv, vuv[tris].astype(np.float32))
    assert not m.triangulated


@pytest.mark.parametrize("fmt", FMTS)
@pytest.mark.parametrize("uv_kind", ["face", "u v", "texture_u texture_v", None])
def test_ply_mixed_polygons(tmp_path, fmt, uv_kind):
    polys = [[0, 1, 2, 3], [1, 4, 5], [1, 5, 2], [0, 3, 2, 5, 4]]
    rng = np.random.default_rng(1)
    face_uv = [rng.random((len(p), 2)).round(3) for p in polys] if uv_kind == "face" else None
    vuv = rng.random((6, 2)).round(3) if uv_kind not in ("face", None) else None
    path = write_ply(tmp_path / "m.ply", fmt, MESH_V, polys, face_uv=face_uv, vertex_uv=vuv,
                     uv_names=tuple(uv_kind.split()) if vuv is not None else ("s", "t"))
    m = plyio.read_ply(path)
    assert m.polygon_sizes.tolist() == [4, 3, 3, 5] and m.triangulated
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2], [0, 3, 2], [0, 2, 5], [0, 5, 4]]
    if uv_kind is None:
        assert m.uv is None
    elif uv_kind == "face":
        corner = np.concatenate(face_uv)
        starts = np.cumsum([0] + [len(p) for p in polys])
        want = [corner[[s, s + i, s + i + 1]] for k, s in enumerate(starts[:-1]) for i in range(1, len(polys[k]) - 1)]
        assert np.allclose(m.uv, want)
    else:
        assert np.allclose(m.uv, vuv[m.faces])


def test_ply_big_binary_is_read_in_bulk(tmp_path):
    rng = np.random.default_rng(2)
    V, F = 20000, 40000
    verts = rng.normal(size=(V, 3)).astype(np.float32)
    faces = rng.integers(0, V, (F, 3)).astype(np.int32)
    head = f"ply\nformat binary_little_endian 1.0\nelement vertex {V}\nproperty float x\nproperty float y\n" \
           f"property float z\nelement face {F}\nproperty list uchar int vertex_indices\nend_header\n"
    rec = np.zeros(F, dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"], rec["i"] = 3, faces
    path = tmp_path / "big.ply"
    path.write_bytes(head.encode() + verts.tobytes() + rec.tobytes())
    m = meshio.read_mesh(path)
    assert np.array_equal(m.vertices, verts) and np.array_equal(m.faces, faces)


def test_ply_errors(tmp_path):
    tris = [[0, 1, 2]]
    good = write_ply(tmp_path / "g.ply", "binary_little_endian", MESH_V, tris, extra=False).read_bytes()
    bad = tmp_path / "bad.ply"
    bad.write_bytes(good[:-12])
    msg = err(plyio.read_ply, bad)
    assert msg.startswith(str(bad)) and "truncated" in msg
    write_ply(bad, "ascii", MESH_V, [[0, 1, 6]])
    assert "face 0 refers to vertex 6, file has 6" in err(plyio.read_ply, bad)
    write_ply(bad, "binary_big_endian", MESH_V, [[0, 1, 2], [0, 1]])
    assert "face 1 has 2 corner(s)" in err(plyio.read_ply, bad)
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
                    b"end_header\n0 0 0\n")
    assert "no faces" in err(plyio.read_ply, bad)
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                    b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 nan\n0 1 0\n3 0 1 2\n")
    assert "vertex 1 has a NaN or infinite coordinate" in err(plyio.read_ply, bad)
    bad.write_bytes(b"ply\nformat binary_middle_endian 1.0\nend_header\n")
    assert "unknown PLY format" in err(plyio.read_ply, bad)
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n")
    assert "line 4: malformed PLY header line 'property quad x'" in err(plyio.read_ply, bad)
    bad.write_bytes(b"solid x\n")
    assert "not a PLY file" in err(plyio.read_ply, bad)
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                    b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n4 0 1 2\n")
    assert "truncated" in err(plyio.read_ply, bad)


# -- Blender's exporters as real clients ------------------------------------------------------------------------------

def _blender_mesh():
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    verts = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (1.0, 1.0, 0.5), (0.0, 1.0, 0.25), (2.0, 0.5, 1.0), (2.0, 1.5, -0.5)]
    polys = [(0, 1, 2, 3), (1, 4, 2), (4, 5, 2)]
    me = bpy.data.meshes.new("sample")
    me.from_pydata(verts, [], polys)
    uv_layer = me.uv_layers.new(name="UVMap")
    for loop in me.loops:
        uv_layer.data[loop.index].uv = (0.125 * loop.index, 1.0 - 0.0625 * loop.index)
    ob = bpy.data.objects.new("sample", me)
    bpy.context.scene.collection.objects.link(ob)
    # expected per-corner data after fan triangulation, in Blender's polygon/loop order
    corners, uvs = [], []
    for p in me.polygons:
        loops = list(p.loop_indices)
        for i in range(1, len(loops) - 1):
            tri = [loops[0], loops[i], loops[i + 1]]
            corners.append([me.loops[l].vertex_index for l in tri])
            uvs.append([tuple(uv_layer.data[l].uv) for l in tri])
    z_up = np.array([tuple(v.co) for v in me.vertices])
    y_up = np.stack([z_up[:, 0], z_up[:, 2], -z_up[:, 1]], axis=1)   # forward -Z, up Y
    return bpy, y_up, np.array(corners), np.array(uvs)


def test_blender_obj_export_reads_back(tmp_path):
    bpy, y_up, corners, uvs = _blender_mesh()
    path = tmp_path / "blender.obj"
    bpy.ops.wm.obj_export(filepath=str(path), export_selected_objects=False, export_uv=True, export_materials=True,
                          export_triangulated_mesh=False, forward_axis='NEGATIVE_Z', up_axis='Y')
    m = objio.read_obj(path)
    assert np.allclose(m.vertices, y_up, atol=1e-6)
    assert m.polygon_sizes.tolist() == [4, 3, 3] and m.triangulated
    assert m.faces.tolist() == corners.tolist()
    assert np.allclose(m.uv, uvs, atol=1e-6)


def test_blender_ply_export_reads_back(tmp_path):
    bpy, y_up, corners, uvs = _blender_mesh()
    if not hasattr(bpy.ops.wm, "ply_export"):
        pytest.skip("this Blender has no PLY exporter")
    for ascii_format in (True, False):
        path = tmp_path / f"blender_{ascii_format}.ply"
        bpy.ops.wm.ply_export(filepath=str(path), export_selected_objects=False, export_uv=True,
                              export_normals=False, export_triangulated_mesh=False, ascii_format=ascii_format,
                              forward_axis='NEGATIVE_Z', up_axis='Y')
        m = plyio.read_ply(path)
        # Blender splits vertices where UVs differ, so compare corner positions rather than indices
        assert m.faces.shape == corners.shape and m.polygon_sizes.tolist() == [4, 3, 3]
        assert np.allclose(m.vertices[m.faces], y_up[corners], atol=1e-6)
        assert np.allclose(m.uv, uvs, atol=1e-6)


def test_blender_obj_export_with_image_texture(tmp_path):
    bpy, *_ = _blender_mesh()
    from deep4d_addon.io import pngio
    (tmp_path / "tex").mkdir()
    tex = tmp_path / "tex" / "skin 01.png"
    pngio.write_png(tex, np.zeros((4, 4, 3), np.uint8))
    mat = bpy.data.materials.new("skin")
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True
    node = mat.node_tree.nodes.new("ShaderNodeTexImage")
    node.image = bpy.data.images.load(str(tex))
    mat.node_tree.links.new(node.outputs["Color"], mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"])
    bpy.data.objects["sample"].data.materials.append(mat)
    path = tmp_path / "textured.obj"
    bpy.ops.wm.obj_export(filepath=str(path), export_selected_objects=False, export_uv=True, export_materials=True,
                          export_triangulated_mesh=False, forward_axis='NEGATIVE_Z', up_axis='Y')
    m = objio.read_obj(path)
    assert m.materials.used == ["skin"]
    assert m.texture.resolve() == tex.resolve()
