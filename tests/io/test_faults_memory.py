"""Fault corpus, memory bombs: files whose headers claim more than they hold, or more than anyone captures.

Every case is generated here, imported through the command line as a user would (``python -m deep4d_addon
import SRC OUT``), and must end with exit status 2, one line on stderr naming the file and the reason, a peak
memory far below what the header claims, nothing written, and the inputs byte-identical.  Regression cases
for issue 9, item 6 (a 1.1 MB PNG claiming 20000x20000 took 7 GB and 62 s; a PLY claiming 10^12 faces raised
a numpy MemoryError).
"""
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from _support import ROOT, tree_digest
from deep4d_addon.io import pngio, plyio

# A Python with numpy and the engine imported stays far below this; every bomb claims gigabytes.
PEAK_LIMIT_MB = 400


def _chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(payload, zlib.crc32(kind)))


def png_claiming(path: Path, w: int, h: int, zeros: int) -> Path:
    """A valid-looking 8-bit RGB PNG whose header says w x h and whose IDAT inflates to ``zeros`` zero bytes."""
    comp = zlib.compressobj(9)
    chunk = b"\0" * (1 << 20)
    data = b"".join(comp.compress(chunk) for _ in range(zeros >> 20)) + comp.flush()
    path.write_bytes(pngio.PNG_SIGNATURE + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                     + _chunk(b"IDAT", data) + _chunk(b"IEND", b""))
    return path


def ply_claiming(path: Path, faces: int, real_faces: int = 1) -> Path:
    """A binary PLY with 3 vertices and ``real_faces`` triangles whose header claims ``faces``."""
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {faces}\nproperty list uchar int vertex_indices\nend_header\n")
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "<f4").tobytes()
    tri = struct.pack("<Biii", 3, 0, 1, 2) * real_faces
    path.write_bytes(head.encode() + verts + tri)
    return path


def obj_with_texture(folder: Path, png: Path) -> None:
    (folder / "frame_0000.mtl").write_text(f"newmtl skin\nmap_Kd {png.name}\n")
    (folder / "frame_0000.obj").write_text("mtllib frame_0000.mtl\nusemtl skin\nv 0 0 0\nv 1 0 0\nv 0 1 0\n"
                                           "vt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n")


def import_measured(src: Path, out: Path):
    """``import SRC OUT`` in a child that reports its own peak resident memory (MiB) on its last stderr line."""
    # VmHWM, not getrusage's ru_maxrss: Linux carries the forking parent's peak (pytest with bpy and torch
    # loaded) over exec into ru_maxrss, while VmHWM belongs to the new process's own memory.
    code = ("import re, sys\nfrom deep4d_addon.cli import main\nrc = main(sys.argv[1:])\n"
            "kb = int(re.search(r'VmHWM:\\s*(\\d+)', open('/proc/self/status').read()).group(1))\n"
            "print('PEAK_MB', kb / 1024, file=sys.stderr)\nsys.exit(rc)\n")
    r = subprocess.run([sys.executable, "-c", code, "import", str(src), str(out)], capture_output=True, text=True,
                       cwd=ROOT, timeout=300)
    lines = r.stderr.strip().splitlines()
    peak = float(lines[-1].split()[1])
    return r.returncode, lines[:-1], peak


def _png_bomb(src):
    return obj_with_texture(src, png_claiming(src / "frame_0000.png", 20000, 20000, 100 << 20))


def _png_short_data(src):
    return obj_with_texture(src, png_claiming(src / "frame_0000.png", 16000, 16000, 8 << 20))


CASES = [
    ("png_header_20000", _png_bomb,
     r"frame_0000.png: PNG header claims 20000x20000 pixels; images larger than 16384 pixels a side are not read"),
    ("png_data_too_short", _png_short_data,
     r"compressed bytes cannot hold the 16000x16000 image the header claims)"),
    ("ply_10e12_faces", lambda src: ply_claiming(src / "frame_0000.ply", 10 ** 12),
     r"frame_0000.ply: PLY header claims 1,000,000,000,000 'face' elements; at most 100,000,000 are read"),
    ("ply_3e8_faces", lambda src: ply_claiming(src / "frame_0000.ply", 3 * 10 ** 8),
     r"frame_0000.ply: PLY header claims 300,000,000 'face' elements; at most 100,000,000 are read"),
    ("ply_5e7_faces_short", lambda src: ply_claiming(src / "frame_0000.ply", 5 * 10 ** 7, real_faces=4),
     r"frame_0000.ply: truncated PLY file (the header claims 50,000,000 'face' elements, the 88 bytes after it "
     r"cannot hold them)"),
]


@pytest.mark.parametrize("name, make, message", CASES, ids=[c[0] for c in CASES])
def test_memory_bomb_is_refused_from_its_header(tmp_path, name, make, message):
    src = tmp_path / "src"
    src.mkdir()
    make(src)
    before = tree_digest(src)
    out = tmp_path / "capture"
    status, lines, peak = import_measured(src, out)
    assert status == 2, lines
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert message in lines[0], lines[0]
    print(f"{name}: peak {peak:.0f} MiB")
    assert peak < PEAK_LIMIT_MB, f"{name}: peak {peak:.0f} MiB"
    assert tree_digest(src) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src"]


def test_limits_are_what_the_docs_say():
    assert pngio.MAX_IMAGE_SIDE == 16384 and plyio.MAX_PLY_ELEMENTS == 100_000_000
    assert "MAX_IMAGE_SIDE" in pngio.__doc__ and "MAX_PLY_ELEMENTS" in plyio.__doc__
