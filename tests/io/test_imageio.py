"""PNG reading/writing without Pillow, image info, conversions and sizes (deep4d_addon.io.pngio and imageio).

Test PNGs are made here by a small independent encoder (filters applied per row exactly as the PNG spec
writes them), so the decoder is checked against data it did not produce.
"""
import struct
import subprocess
import sys
import types
import zlib
from pathlib import Path

import numpy as np
import pytest

from deep4d_addon.io import imageio, pngio
from deep4d_addon.core.errors import Deep4DError

ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))
SPP = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}


# -- an independent little PNG encoder ------------------------------------------------------------------------

def chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def pack_rows(samples: np.ndarray, depth: int) -> np.ndarray:
    """(h, w, spp) integer samples -> (h, rowbytes) uint8 as PNG stores them."""
    h, w, spp = samples.shape
    if depth == 8:
        return samples.astype(np.uint8).reshape(h, w * spp)
    if depth == 16:
        return samples.astype(">u2").view(np.uint8).reshape(h, w * spp * 2)
    per = 8 // depth
    flat = samples.reshape(h, w * spp).astype(np.int64)
    pad = (-flat.shape[1]) % per
    flat = np.concatenate([flat, np.zeros((h, pad), np.int64)], axis=1).reshape(h, -1, per)
    shifts = 8 - depth * (np.arange(per) + 1)
    return (flat << shifts).sum(axis=2).astype(np.uint8)


def filter_rows(raw: np.ndarray, bpp: int, kinds) -> np.ndarray:
    """Apply PNG filter ``kinds[y]`` to row y (using the original bytes, as an encoder does)."""
    r = raw.astype(np.int64)
    a = np.zeros_like(r)
    a[:, bpp:] = r[:, :-bpp]
    b = np.zeros_like(r)
    b[1:] = r[:-1]
    c = np.zeros_like(r)
    c[1:, bpp:] = r[:-1, :-bpp]
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    paeth = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))
    preds = [np.zeros_like(r), a, b, (a + b) // 2, paeth]
    kinds = np.asarray(kinds, dtype=np.int64)
    pred = np.choose(kinds[:, None], preds)
    out = np.empty((r.shape[0], r.shape[1] + 1), np.uint8)
    out[:, 0] = kinds
    out[:, 1:] = (r - pred) % 256
    return out


def make_png(samples, ctype, depth, kinds=None, *, palette=None, trns=None, interlace=False, idat_pieces=1,
             extra=b"", seed=0):
    """PNG bytes.  ``kinds``: per-row filter list, or None for random filters per row."""
    samples = np.asarray(samples)
    h, w, spp = samples.shape
    bpp = max(1, spp * depth // 8)
    rng = np.random.default_rng(seed)

    def encode(sub, kinds_for):
        raw = pack_rows(sub, depth)
        ks = kinds_for(sub.shape[0])
        return filter_rows(raw, bpp, ks).tobytes()

    def kinds_for(n):
        if kinds is None:
            return rng.integers(0, 5, n)
        return [kinds[i % len(kinds)] for i in range(n)]

    if interlace:
        stream = b""
        for x0, y0, dx, dy in ADAM7:
            sub = samples[y0::dy, x0::dx]
            if sub.shape[0] and sub.shape[1]:
                stream += encode(sub, kinds_for)
    else:
        stream = encode(samples, kinds_for)
    comp = zlib.compress(stream, 6)
    step = max(1, -(-len(comp) // idat_pieces))
    idats = b"".join(chunk(b"IDAT", comp[i:i + step]) for i in range(0, len(comp), step))
    out = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, ctype, 0, 0, int(interlace)))
    out += extra
    if palette is not None:
        out += chunk(b"PLTE", np.asarray(palette, np.uint8).tobytes())
    if trns is not None:
        out += chunk(b"tRNS", bytes(trns))
    return out + idats + chunk(b"IEND", b"")


def reference_decode(data: bytes):
    """A slow, obviously-correct decoder for small 8-bit non-interlaced files (checks write_png)."""
    pos, idat, ihdr = 8, b"", None
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    kinds_seen = []
    while True:
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        payload = data[pos + 8:pos + 8 + length]
        crc = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])[0]
        assert crc == zlib.crc32(kind + payload), kind
        kinds_seen.append(kind)
        if kind == b"IHDR":
            ihdr = struct.unpack(">IIBBBBB", payload)
        elif kind == b"IDAT":
            idat += payload
        pos += 12 + length
        if kind == b"IEND":
            break
    assert kinds_seen[0] == b"IHDR" and kinds_seen[-1] == b"IEND"
    w, h, depth, ctype, _, _, lace = ihdr
    assert depth == 8 and lace == 0
    spp = SPP[ctype]
    raw = zlib.decompress(idat)
    rb = w * spp
    out = [[0] * rb for _ in range(h)]
    for y in range(h):
        ft = raw[y * (rb + 1)]
        row = raw[y * (rb + 1) + 1:(y + 1) * (rb + 1)]
        for i in range(rb):
            a = out[y][i - spp] if i >= spp else 0
            b = out[y - 1][i] if y else 0
            c = out[y - 1][i - spp] if y and i >= spp else 0
            p = a + b - c
            pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
            pred = [0, a, b, (a + b) // 2, a if pa <= pb and pa <= pc else (b if pb <= pc else c)][ft]
            out[y][i] = (row[i] + pred) % 256
    return np.array(out, np.uint8).reshape(h, w, spp), ihdr


def test_image(h, w, c, seed=0, dtype=np.uint8):
    """Smooth gradients plus noise, like a texture (so every filter type has work to do)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    top = 65535 if dtype == np.uint16 else 255
    base = np.stack([(xx * 7 + yy * 3 + 40 * k) % (top + 1) for k in range(c)], axis=-1)
    noise = rng.integers(0, max(2, top // 12), (h, w, c))
    return ((base + noise) % (top + 1)).astype(dtype)


test_image.__test__ = False


# -- write_png ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("shape", [(9, 13), (9, 13, 1), (5, 7, 2), (11, 6, 3), (4, 10, 4), (1, 1, 3), (1, 17, 3),
                                   (23, 1, 3)])
def test_write_png_is_valid_and_round_trips(tmp_path, shape):
    img = test_image(shape[0], shape[1], shape[2] if len(shape) == 3 else 1, seed=len(shape))
    if len(shape) == 2:
        img = img[:, :, 0]
    path = tmp_path / "out.png"
    pngio.write_png(path, img)
    ref, ihdr = reference_decode(path.read_bytes())
    expected = img if img.ndim == 3 else img[:, :, None]
    assert np.array_equal(ref, expected)              # an independent decoder agrees
    assert ihdr[:4] == (shape[1], shape[0], 8, {1: 0, 2: 4, 3: 2, 4: 6}[expected.shape[2]])
    assert np.array_equal(pngio.read_png(path), expected)
    assert not list(tmp_path.glob(".*.tmp"))          # the temporary file was renamed


def test_write_png_top_row_first_and_uses_fast_filters(tmp_path):
    img = np.zeros((4, 3, 3), np.uint8)
    img[0] = [255, 0, 0]                                # top row red
    path = tmp_path / "top.png"
    pngio.write_png(path, img)
    raw = zlib.decompress(path.read_bytes()[8 + 25 + 8:-12 - 4])
    assert set(raw[i * 10] for i in range(4)) <= {0, 1, 2}   # only None/Sub/Up rows
    ref, _ = reference_decode(path.read_bytes())
    assert ref[0, 0].tolist() == [255, 0, 0] and ref[3, 0].tolist() == [0, 0, 0]


def test_write_png_16_bit_and_levels(tmp_path):
    img = test_image(12, 9, 3, dtype=np.uint16)
    for level in (0, 1, 9):
        pngio.write_png(tmp_path / f"l{level}.png", img, compress_level=level)
        back = pngio.read_png(tmp_path / f"l{level}.png")
        assert back.dtype == np.uint16 and np.array_equal(back, img)
    info = pngio.png_info(tmp_path / "l1.png")
    assert (info.bit_depth, info.color_type, info.channels) == (16, 2, 3)


def test_write_png_rejects_bad_input(tmp_path):
    with pytest.raises(Deep4DError, match="uint8 or uint16"):
        pngio.write_png(tmp_path / "x.png", np.zeros((2, 2, 3), np.float32))
    with pytest.raises(Deep4DError, match="shape"):
        pngio.write_png(tmp_path / "x.png", np.zeros((2, 2, 5), np.uint8))
    with pytest.raises(Deep4DError, match="compress_level"):
        pngio.write_png(tmp_path / "x.png", np.zeros((2, 2, 3), np.uint8), compress_level=12)


# -- read_png on files from another encoder --------------------------------------------------------------------

@pytest.mark.parametrize("ctype,depth,shape", [(2, 8, (17, 23)), (6, 8, (9, 31)), (0, 8, (13, 5)), (4, 8, (8, 8)),
                                               (2, 16, (7, 11)), (6, 16, (5, 6)), (0, 16, (10, 3)),
                                               (4, 16, (3, 9))])
@pytest.mark.parametrize("kinds", [[0], [1], [2], [3], [4], [0, 1, 2, 3, 4], None, [4, 4, 1, 3]])
def test_read_png_all_filters(tmp_path, ctype, depth, shape, kinds):
    spp = SPP[ctype]
    img = test_image(shape[0], shape[1], spp, seed=ctype + depth, dtype=np.uint16 if depth == 16 else np.uint8)
    path = tmp_path / "f.png"
    path.write_bytes(make_png(img, ctype, depth, kinds))
    out = pngio.read_png(path)
    assert out.dtype == img.dtype and out.shape == img.shape
    assert np.array_equal(out, img)


def test_read_png_fast_rows_then_paeth_rows(tmp_path):
    img = test_image(40, 33, 3, seed=3)
    kinds = [1, 2, 2, 0, 1] * 4 + [4, 3, 1, 2, 4] * 4         # a fast prefix, then anything
    path = tmp_path / "p.png"
    path.write_bytes(make_png(img, 2, 8, kinds))
    assert np.array_equal(pngio.read_png(path), img)


def test_read_png_wavefront_in_bands(tmp_path, monkeypatch):
    monkeypatch.setattr(pngio, "_WAVEFRONT_BUDGET", 1)     # force the smallest bands (16 rows)
    img = test_image(70, 21, 4, seed=5)
    path = tmp_path / "b.png"
    path.write_bytes(make_png(img, 6, 8, None))
    assert np.array_equal(pngio.read_png(path), img)


@pytest.mark.parametrize("depth", [1, 2, 4])
@pytest.mark.parametrize("width", [1, 7, 8, 13])
def test_read_png_low_bit_depth_grey(tmp_path, depth, width):
    rng = np.random.default_rng(depth * 10 + width)
    vals = rng.integers(0, 1 << depth, (6, width, 1))
    path = tmp_path / "g.png"
    path.write_bytes(make_png(vals, 0, depth, None))
    out = pngio.read_png(path)
    assert out.dtype == np.uint8
    assert np.array_equal(out, vals * (255 // ((1 << depth) - 1)))


@pytest.mark.parametrize("depth", [1, 2, 4, 8])
@pytest.mark.parametrize("with_trns", [False, True])
def test_read_png_palette(tmp_path, depth, with_trns):
    rng = np.random.default_rng(depth)
    n = 1 << depth
    palette = rng.integers(0, 256, (n, 3))
    idx = rng.integers(0, n, (9, 11, 1))
    trns = [0, 128, 7][: min(3, n)] if with_trns else None
    path = tmp_path / "p.png"
    path.write_bytes(make_png(idx, 3, depth, None, palette=palette, trns=trns))
    out = pngio.read_png(path)
    expected = palette[idx[:, :, 0]]
    if with_trns:
        alpha = np.full(n, 255)
        alpha[:len(trns)] = trns
        expected = np.concatenate([expected, alpha[idx[:, :, 0]][:, :, None]], axis=2)
    assert np.array_equal(out, expected)
    assert pngio.png_info(path).channels == (4 if with_trns else 3)


@pytest.mark.parametrize("ctype,depth,size", [(2, 8, (1, 1)), (2, 8, (3, 2)), (6, 8, (9, 11)), (2, 16, (17, 8)),
                                              (0, 1, (10, 13)), (0, 4, (5, 5)), (3, 2, (12, 7)),
                                              (2, 8, (33, 40))])
def test_read_png_adam7_interlaced(tmp_path, ctype, depth, size):
    h, w = size
    rng = np.random.default_rng(h * w)
    if depth < 8 or ctype == 3:
        img = rng.integers(0, 1 << depth, (h, w, 1))
    else:
        img = test_image(h, w, SPP[ctype], seed=h, dtype=np.uint16 if depth == 16 else np.uint8)
    palette = rng.integers(0, 256, (1 << depth, 3)) if ctype == 3 else None
    path = tmp_path / "i.png"
    path.write_bytes(make_png(img, ctype, depth, None, palette=palette, interlace=True))
    out = pngio.read_png(path)
    if ctype == 3:
        expected = palette[img[:, :, 0]]
    elif depth < 8:
        expected = img * (255 // ((1 << depth) - 1))
    else:
        expected = img
    assert np.array_equal(out, expected)
    assert pngio.png_info(path).interlaced


def test_read_png_chunked_idat_and_ancillary_chunks(tmp_path):
    img = test_image(30, 20, 3, seed=9)
    extra = chunk(b"tEXt", b"Software\x00test") + chunk(b"gAMA", struct.pack(">I", 45455))
    path = tmp_path / "c.png"
    path.write_bytes(make_png(img, 2, 8, None, idat_pieces=17, extra=extra))
    assert np.array_equal(pngio.read_png(path), img)


# -- corrupt files ---------------------------------------------------------------------------------------------

def _good_png(tmp_path):
    data = make_png(test_image(16, 16, 3), 2, 8, [4])
    return data


def test_corrupt_files_raise_naming_the_file(tmp_path):
    good = _good_png(tmp_path)
    cases = {
        "notpng.png": (b"GIF89a" + good[6:], "not a PNG file"),
        "trunc_header.png": (good[:20], "truncated"),
        "trunc.png": (good[:len(good) // 2], "truncated"),
        "noiend.png": (good[:-12], "truncated"),
    }
    bad_crc = bytearray(good)
    bad_crc[20] ^= 0x01                                      # inside IHDR's width
    cases["crc.png"] = (bytes(bad_crc), "CRC")
    ihdr_end = 8 + 25
    comp = b"\x78\x9c" + b"\xff" * 40
    cases["zlib.png"] = (good[:ihdr_end] + chunk(b"IDAT", comp) + chunk(b"IEND", b""), "zlib")
    short = zlib.compress(b"\x00" * 10)
    cases["short.png"] = (good[:ihdr_end] + chunk(b"IDAT", short) + chunk(b"IEND", b""), "truncated PNG image data")
    rows = b"".join(b"\x05" + b"\x00" * 48 for _ in range(16))
    cases["filter.png"] = (good[:ihdr_end] + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""),
                           "unknown filter type 5")
    cases["noidat.png"] = (good[:ihdr_end] + chunk(b"IEND", b""), "no image data")
    for name, (data, msg) in cases.items():
        path = tmp_path / name
        path.write_bytes(data)
        with pytest.raises(Deep4DError) as e:
            pngio.read_png(path)
        assert str(path) in str(e.value) and msg in str(e.value), (name, str(e.value))
    with pytest.raises(Deep4DError, match="not a PNG file"):
        pngio.png_info(tmp_path / "notpng.png")
    with pytest.raises(Deep4DError, match="CRC"):
        pngio.png_info(tmp_path / "crc.png")
    with pytest.raises(Deep4DError, match="cannot read"):
        pngio.read_png(tmp_path / "missing.png")


def test_bad_header_and_palette_index(tmp_path):
    path = tmp_path / "h.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 4, 4, 3, 2, 0, 0, 0))
                     + chunk(b"IEND", b""))
    with pytest.raises(Deep4DError, match="bit depth 3"):
        pngio.read_png(path)
    idx = np.full((3, 3, 1), 5)
    path.write_bytes(make_png(idx, 3, 8, [0], palette=np.zeros((4, 3))))
    with pytest.raises(Deep4DError, match="palette entry 5"):
        pngio.read_png(path)


# -- png_info, sizes --------------------------------------------------------------------------------------------

def test_png_info_reads_only_the_header(tmp_path):
    img = test_image(48, 64, 4)
    full = tmp_path / "full.png"
    pngio.write_png(full, img)
    cut = tmp_path / "cut.png"
    cut.write_bytes(full.read_bytes()[:33])                 # the header alone
    info = pngio.png_info(cut)
    assert info == pngio.PngInfo(width=64, height=48, channels=4, bit_depth=8, color_type=6, interlaced=False)
    assert imageio.image_size(cut) == (64, 48)


def jpeg_header(w, h, *, app_size=100, fill=False):
    app1 = b"\xff\xe1" + struct.pack(">H", app_size + 2) + b"E" * app_size
    dqt = b"\xff\xdb" + struct.pack(">H", 67) + b"\x00" + bytes(64)
    sof = b"\xff\xc0" + struct.pack(">HBHHB", 17, 8, h, w, 3) + b"\x01\x22\x00\x02\x11\x01\x03\x11\x01"
    sos = b"\xff\xda" + struct.pack(">H", 12) + bytes(10)
    return b"\xff\xd8" + app1 + dqt + (b"\xff\xff" if fill else b"") + sof + sos + b"\x00" * 20 + b"\xff\xd9"


def test_image_size_jpeg_without_decoding(tmp_path):
    path = tmp_path / "a.jpg"
    path.write_bytes(jpeg_header(640, 480, app_size=30000, fill=True))
    assert imageio.image_size(path) == (640, 480)
    path.write_bytes(jpeg_header(640, 480)[:60])
    with pytest.raises(Deep4DError, match="truncated JPEG"):
        imageio.image_size(path)
    path.write_bytes(b"\xff\xd8\xff\xda\x00\x04\x00\x00")
    with pytest.raises(Deep4DError, match="no frame header"):
        imageio.image_size(path)


# -- read_image / to_rgb8 --------------------------------------------------------------------------------------

def test_read_image_rgb_is_returned_unchanged(tmp_path):
    img = test_image(10, 12, 3)
    path = tmp_path / "rgb.png"
    pngio.write_png(path, img)
    pixels, info = imageio.read_image(path)
    assert info.is_rgb8 and info.conversion is None and info.format == "PNG"
    assert (info.width, info.height, info.channels, info.bit_depth) == (12, 10, 3, 8)
    assert np.array_equal(imageio.to_rgb8(pixels, info), img)
    assert np.array_equal(imageio.read_image_rgb8(path), img)


def test_palette_without_alpha_counts_as_rgb8(tmp_path):
    palette = np.array([[255, 0, 0], [0, 0, 255]])
    idx = np.array([[[0], [1]]])
    path = tmp_path / "pal.png"
    path.write_bytes(make_png(idx, 3, 1, [0], palette=palette))
    assert imageio.read_image_rgb8(path).tolist() == [[[255, 0, 0], [0, 0, 255]]]


@pytest.mark.parametrize("img,words", [
    (np.full((3, 4), 77, np.uint8), "8-bit grey image"),
    (np.full((3, 4, 3), 257 * 200, np.uint16), "16-bit RGB image"),
    (np.full((3, 4, 4), 90, np.uint8), "8-bit RGBA image"),
    (np.full((3, 4, 2), 65535, np.uint16), "16-bit grey+alpha image"),
])
def test_conversions_are_refused_unless_allowed(tmp_path, img, words):
    path = tmp_path / "x.png"
    pngio.write_png(path, img)
    pixels, info = imageio.read_image(path)
    with pytest.raises(Deep4DError) as e:
        imageio.to_rgb8(pixels, info)
    assert str(e.value) == f"{path}: {words}; textures must be 8-bit RGB"
    with pytest.raises(Deep4DError):
        imageio.read_image_rgb8(path)
    rgb = imageio.to_rgb8(pixels, info, allow_conversion=True)
    assert rgb.dtype == np.uint8 and rgb.shape == (3, 4, 3)
    first = img.reshape(-1)[0]
    expected = first if img.dtype == np.uint8 else round(first / 257)
    assert (rgb == expected).all()
    assert info.conversion == f"{words} converted to 8-bit RGB"


def test_16_to_8_bit_rounding():
    px = np.array([0, 128, 129, 257, 32767, 65535], np.uint16).reshape(1, 6, 1)
    info = imageio.ImageInfo("x.png", "PNG", 6, 1, 1, 16, 16)
    out = imageio.to_rgb8(px, info, allow_conversion=True)[0, :, 0]
    assert out.tolist() == [round(v * 255 / 65535) for v in [0, 128, 129, 257, 32767, 65535]]


def test_jpeg_without_pillow_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setattr(imageio, "_pillow", lambda: None)
    path = tmp_path / "t.jpg"
    path.write_bytes(jpeg_header(8, 4))
    with pytest.raises(Deep4DError) as e:
        imageio.read_image(path)
    assert str(path) in str(e.value) and "Pillow" in str(e.value) and "PNG" in str(e.value)
    assert imageio.image_size(path) == (8, 4)                 # no Pillow needed for the size
    tif = tmp_path / "t.tif"
    tif.write_bytes(b"II*\x00" + bytes(20))
    with pytest.raises(Deep4DError, match="TIF images need Pillow"):
        imageio.image_size(tif)


def test_other_formats_go_through_pillow_when_present(tmp_path, monkeypatch):
    rgb = test_image(5, 6, 3)

    class FakeImage:
        def __init__(self, mode, arr):
            self.mode, self._arr, self.format, self.info, self.size = mode, arr, "JPEG", {}, (6, 5)

        def __enter__(self):
            return self

        def __exit__(self, *a):
            return False

        def load(self):
            pass

        def convert(self, mode):
            assert mode == "RGB"
            return FakeImage("RGB", rgb)

        def __array__(self, dtype=None):
            return self._arr

    modes = {"a.jpg": ("RGB", rgb), "b.jpg": ("CMYK", np.zeros((5, 6, 4), np.uint8)), "c.jpg": ("L", rgb[:, :, 0])}
    fake = types.SimpleNamespace(open=lambda p: FakeImage(*modes[p.name]))
    monkeypatch.setattr(imageio, "_pillow", lambda: fake)
    for name in modes:
        (tmp_path / name).write_bytes(jpeg_header(6, 5))
    pixels, info = imageio.read_image(tmp_path / "a.jpg")
    assert info.is_rgb8 and info.format == "JPEG" and np.array_equal(pixels, rgb)
    pixels, info = imageio.read_image(tmp_path / "b.jpg")
    assert not info.is_rgb8 and "CMYK" in info.describe()
    with pytest.raises(Deep4DError, match="CMYK"):
        imageio.to_rgb8(pixels, info)
    assert np.array_equal(imageio.to_rgb8(pixels, info, allow_conversion=True), rgb)
    pixels, info = imageio.read_image(tmp_path / "c.jpg")
    assert info.is_grey and pixels.shape == (5, 6, 1)


def test_importing_imageio_does_not_load_pillow():
    code = "import sys, deep4d_addon.io.imageio; assert 'PIL' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[2])


# -- large images (speed is measured in bench/bench_io.py) -----------------------------------------------------

def test_1024_rgb_round_trip_and_all_paeth(tmp_path):
    img = test_image(1024, 1024, 3, seed=1)
    path = tmp_path / "big.png"
    pngio.write_png(path, img)
    assert np.array_equal(pngio.read_png(path), img)
    paeth = tmp_path / "paeth.png"
    paeth.write_bytes(make_png(img, 2, 8, [4]))
    assert np.array_equal(pngio.read_png(paeth), img)


def test_png_written_by_blender_reads_back(tmp_path):
    """Blender's own PNG writer (libpng, which picks Average/Paeth rows) is a real client."""
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    img = test_image(96, 160, 3, seed=4)
    rgba = np.concatenate([img, np.full((96, 160, 1), 255, np.uint8)], axis=2)
    im = bpy.data.images.new("tex", 160, 96, alpha=False)
    im.pixels.foreach_set((rgba[::-1].astype(np.float32) / 255).ravel())   # Blender's rows start at the bottom
    path = tmp_path / "blender.png"
    im.filepath_raw = str(path)
    im.file_format = "PNG"
    im.save()
    info = pngio.png_info(path)
    assert (info.width, info.height) == (160, 96)
    pixels, info = imageio.read_image(path)
    assert np.array_equal(imageio.to_rgb8(pixels, info, allow_conversion=True), img)
