"""Reading and writing images without Pillow (numpy + zlib only).

Blender ships numpy but not Pillow, and a capture holds one texture per frame (8-bit RGB PNG, up to 1024^2,
a couple of thousand frames), so PNG is handled here in full and fast:

* :func:`write_png` writes 8- or 16-bit grey / grey+alpha / RGB / RGBA, choosing per row the cheaper of the
  filters None, Sub and Up (all three decode without a per-pixel loop).
* :func:`read_png` reads every standard PNG: colour types 0, 2, 3, 4, 6, bit depths 1-16, all five row
  filters, Adam7 interlacing, palettes with ``tRNS``.  Rows filtered with None/Sub/Up (what
  :func:`write_png` writes) decode with whole-array numpy operations; images that use Average or Paeth (most
  other encoders) are decoded along anti-diagonal wavefronts, a few thousand numpy steps per image instead of
  one Python step per byte.
* :func:`png_info` and :func:`image_size` read only the header (PNG) or the frame marker (JPEG).
* :func:`read_image` returns the pixels as stored together with an :class:`ImageInfo`; :func:`to_rgb8` turns
  them into the 8-bit RGB a texture must be, refusing (unless asked) to convert grey, 16-bit or alpha images
  silently.  Formats other than PNG go through Pillow when it is importable, else a clear error.

Pixel arrays are ``(H, W, C)`` with row 0 the TOP row of the image (the usual image convention; Blender's
pixel buffers start at the bottom, so the Blender side flips).

Limits, checked from the header before anything is allocated: an image side is at most
:data:`MAX_IMAGE_SIDE` (16,384) pixels, and the compressed image data must be long enough to hold what the
header claims (deflate packs at most :data:`MAX_DEFLATE_RATIO` bytes into one), so a small file claiming a
huge image is refused at once instead of being inflated.
"""
from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.fileio import atomic_open
from ..core.errors import Deep4DError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SIGNATURE = b"\xff\xd8\xff"

# colour type -> samples per pixel (palette images store one index per pixel)
_SAMPLES = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
_DEPTHS = {0: (1, 2, 4, 8, 16), 2: (8, 16), 3: (1, 2, 4, 8), 4: (8, 16), 6: (8, 16)}
_COLOR_TYPE_OF_CHANNELS = {1: 0, 2: 4, 3: 2, 4: 6}
# Adam7 passes: (x0, y0, dx, dy)
_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))
# the wavefront decoder works in bands whose skewed buffers stay below about this many bytes
_WAVEFRONT_BUDGET = 1 << 25
# the largest image side read or written (a 16,384^2 RGB texture is 768 MiB decoded)
MAX_IMAGE_SIDE = 16384
# deflate never expands data by more than this factor (its maximum, 258 bytes from a 2-bit code, is ~1032:1)
MAX_DEFLATE_RATIO = 1032


@dataclass(frozen=True)
class PngInfo:
    """What a PNG header says.  ``channels`` is what :func:`read_png` returns (a palette counts as 3, or 4
    when a ``tRNS`` chunk gives it transparency)."""
    width: int
    height: int
    channels: int
    bit_depth: int
    color_type: int
    interlaced: bool


@dataclass(frozen=True)
class ImageInfo:
    """The original form of an image read by :func:`read_image`.

    ``channels`` and ``bit_depth`` describe the returned pixel array (1 grey, 2 grey+alpha, 3 RGB, 4 RGBA;
    8 or 16); ``source_bit_depth`` is the depth in the file (1, 2 or 4 for low-depth grey PNGs, which are
    scaled to 8 bit when read; 8 for palette images, which are expanded to RGB/RGBA).
    """
    path: str
    format: str             # "PNG", "JPEG", or the Pillow format name
    width: int
    height: int
    channels: int
    bit_depth: int
    source_bit_depth: int
    palette: bool = False
    note: str | None = None  # anything else a conversion changes (e.g. "CMYK image"), from the Pillow path

    @property
    def has_alpha(self) -> bool:
        return self.channels in (2, 4)

    @property
    def is_grey(self) -> bool:
        return self.channels in (1, 2)

    @property
    def is_rgb8(self) -> bool:
        """True when the pixels are already 8-bit RGB (no conversion needed)."""
        return self.channels == 3 and self.bit_depth == 8 and self.note is None

    def describe(self) -> str:
        """A few words for messages, e.g. ``16-bit grey+alpha image``."""
        kind = {1: "grey", 2: "grey+alpha", 3: "RGB", 4: "RGBA"}[self.channels]
        text = f"{self.bit_depth}-bit {kind} image"
        if self.note:
            text = f"{self.note} ({text})"
        return text

    @property
    def conversion(self) -> str | None:
        """What :func:`to_rgb8` changes, for the caller's report; None when nothing."""
        if self.is_rgb8:
            return None
        return f"{self.describe()} converted to 8-bit RGB"


# -- writing ----------------------------------------------------------------------------------------------

def _chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(payload, zlib.crc32(kind)))


def _atomic_write(path, blobs) -> None:
    with atomic_open(path, "wb") as f:
        for b in blobs:
            f.write(b)


def _sad(filtered: np.ndarray) -> np.ndarray:
    """Per-row sum of |byte as signed|: the usual heuristic for picking a row filter."""
    return np.minimum(filtered, 0 - filtered).sum(axis=1, dtype=np.int64)


def encode_png(pixels, *, compress_level: int = 3) -> bytes:
    """The bytes of a PNG file holding ``pixels`` (see :func:`write_png`)."""
    px = np.asarray(pixels)
    if px.dtype not in (np.uint8, np.uint16):
        raise Deep4DError(f"write_png: pixels must be uint8 or uint16, got {px.dtype}")
    if px.ndim == 2:
        px = px[:, :, None]
    if px.ndim != 3 or px.shape[2] not in _COLOR_TYPE_OF_CHANNELS or px.shape[0] == 0 or px.shape[1] == 0:
        raise Deep4DError(f"write_png: pixels must be (H, W), (H, W, 1..4) and not empty, got shape {px.shape}")
    if not 0 <= int(compress_level) <= 9:
        raise Deep4DError(f"write_png: compress_level must be 0..9, got {compress_level}")
    h, w, c = px.shape
    depth = px.dtype.itemsize * 8
    if depth == 16:
        rows = np.ascontiguousarray(px, dtype=">u2").view(np.uint8).reshape(h, w * c * 2)
    else:
        rows = np.ascontiguousarray(px).reshape(h, w * c)
    bpp = c * px.dtype.itemsize
    out = np.empty((h, rows.shape[1] + 1), dtype=np.uint8)
    if compress_level == 0:
        out[:, 0] = 0
        out[:, 1:] = rows
    else:
        sub = rows.copy()
        sub[:, bpp:] -= rows[:, :-bpp]
        up = rows.copy()
        up[1:] -= rows[:-1]
        scores = np.stack([_sad(rows), _sad(sub), _sad(up)])
        choice = np.argmin(scores, axis=0).astype(np.uint8)
        out[:, 0] = choice
        out[:, 1:] = np.where((choice == 0)[:, None], rows, np.where((choice == 1)[:, None], sub, up))
    header = struct.pack(">IIBBBBB", w, h, depth, _COLOR_TYPE_OF_CHANNELS[c], 0, 0, 0)
    return b"".join((PNG_SIGNATURE, _chunk(b"IHDR", header),
                     _chunk(b"IDAT", zlib.compress(out.tobytes(), int(compress_level))), _chunk(b"IEND", b"")))


def write_png(path, pixels, *, compress_level: int = 3) -> None:
    """Write ``pixels`` as a PNG file (atomically: a temporary file, then a rename).

    ``pixels``: uint8 (or uint16 for a 16-bit file) of shape (H, W) grey, (H, W, 2) grey+alpha, (H, W, 3) RGB
    or (H, W, 4) RGBA; row 0 is the TOP of the image.  ``compress_level`` is zlib's 0..9 (0 stores the rows
    unfiltered and uncompressed).  A 1024^2 RGB texture takes well under 0.1 s at the default level.
    """
    data = encode_png(pixels, compress_level=compress_level)
    _atomic_write(path, [data])


# -- reading PNG -------------------------------------------------------------------------------------------

def _check_header(payload: bytes, path) -> tuple:
    if len(payload) != 13:
        raise Deep4DError(f"{path}: corrupt PNG header (IHDR is {len(payload)} bytes, not 13)")
    w, h, depth, ctype, comp, filt, interlace = struct.unpack(">IIBBBBB", payload)
    if w == 0 or h == 0 or w > 0x7FFFFFFF or h > 0x7FFFFFFF:
        raise Deep4DError(f"{path}: invalid PNG size {w}x{h}")
    if w > MAX_IMAGE_SIDE or h > MAX_IMAGE_SIDE:
        raise Deep4DError(f"{path}: PNG header claims {w}x{h} pixels; images larger than {MAX_IMAGE_SIDE} pixels "
                          "a side are not read")
    if ctype not in _SAMPLES:
        raise Deep4DError(f"{path}: invalid PNG colour type {ctype}")
    if depth not in _DEPTHS[ctype]:
        raise Deep4DError(f"{path}: invalid PNG bit depth {depth} for colour type {ctype}")
    if comp != 0 or filt != 0:
        raise Deep4DError(f"{path}: unknown PNG compression or filter method ({comp}, {filt})")
    if interlace not in (0, 1):
        raise Deep4DError(f"{path}: unknown PNG interlace method {interlace}")
    return w, h, depth, ctype, interlace


def _read_header_bytes(f, path) -> bytes:
    head = f.read(33)
    if head[:8] != PNG_SIGNATURE:
        raise Deep4DError(f"{path}: not a PNG file")
    if len(head) < 33:
        raise Deep4DError(f"{path}: truncated PNG file (ends inside the header)")
    length, kind = struct.unpack(">I4s", head[8:16])
    if kind != b"IHDR" or length != 13:
        raise Deep4DError(f"{path}: corrupt PNG file (first chunk is not a 13-byte IHDR)")
    payload = head[16:29]
    if struct.unpack(">I", head[29:33])[0] != zlib.crc32(payload, zlib.crc32(kind)):
        raise Deep4DError(f"{path}: corrupt PNG header (CRC mismatch)")
    return payload


def png_info(path) -> PngInfo:
    """Size and format of a PNG from its header, without decoding (palette files also look for ``tRNS``)."""
    try:
        with open(path, "rb") as f:
            w, h, depth, ctype, interlace = _check_header(_read_header_bytes(f, path), path)
            channels = _SAMPLES[ctype]
            if ctype == 3:
                channels = 3
                while True:       # PLTE and tRNS come before the first IDAT
                    head = f.read(8)
                    if len(head) < 8:
                        break
                    length, kind = struct.unpack(">I4s", head)
                    if kind in (b"IDAT", b"IEND"):
                        break
                    if kind == b"tRNS":
                        channels = 4
                        break
                    f.seek(length + 4, os.SEEK_CUR)
    except OSError as e:
        raise Deep4DError(f"{path}: cannot read ({e.strerror or e})") from None
    return PngInfo(w, h, channels, depth, ctype, bool(interlace))


def _unfilter_fast(ftype: np.ndarray, data: np.ndarray, bpp: int, prev: np.ndarray | None = None) -> np.ndarray:
    """Undo rows filtered with None (0), Sub (1) and Up (2) only, in runs of equal filter type."""
    h, rb = data.shape
    out = np.empty((h, rb), dtype=np.uint8)
    cuts = np.flatnonzero(np.diff(ftype)) + 1
    starts = np.concatenate(([0], cuts)).tolist()
    ends = np.concatenate((cuts, [h])).tolist()
    for s, e in zip(starts, ends):
        kind = ftype[s]
        block = data[s:e]
        if kind == 0:
            out[s:e] = block
        elif kind == 1:
            out[s:e] = np.cumsum(block.reshape(e - s, rb // bpp, bpp), axis=1, dtype=np.uint8).reshape(e - s, rb)
        else:
            above = out[s - 1] if s > 0 else (prev if prev is not None else np.zeros(rb, np.uint8))
            out[s:e] = np.cumsum(np.concatenate((above[None], block)), axis=0, dtype=np.uint8)[1:]
    return out


def _unfilter_wavefront(ftype: np.ndarray, data: np.ndarray, bpp: int, prev: np.ndarray | None) -> np.ndarray:
    """Undo rows with any filter, Average and Paeth included.

    Byte group (y, x) (``x`` in units of ``bpp`` bytes) depends on (y, x-1), (y-1, x) and (y-1, x-1): all
    groups on one anti-diagonal ``y + x = d`` are independent given diagonals d-1 and d-2.  The rows are
    stored skewed, ``T[d + 2, y + 1] = pixel(y, d - y)``, so each diagonal is one contiguous slice; slot
    ``y = -1`` holds the row above the band (``prev``) or zeros, slots outside the image stay zero.
    """
    h, rb = data.shape
    npx = rb // bpp
    ndiag = h + npx - 1
    yy = np.arange(h)[:, None]
    xx = np.arange(npx)[None, :]
    dd = yy + xx + 2
    fs = np.zeros((ndiag + 2, h + 1, bpp), dtype=np.int16)
    fs[dd, yy + 1] = data.reshape(h, npx, bpp)
    t = np.zeros_like(fs)
    if prev is not None:
        t[1:npx + 1, 0] = prev.reshape(npx, bpp)
    kinds = np.zeros(h + 1, dtype=np.int64)
    kinds[1:] = ftype
    has = set(np.unique(ftype).tolist())
    m_sub = (kinds == 1).astype(np.int16)[:, None]
    m_up = (kinds == 2).astype(np.int16)[:, None]
    m_avg = (kinds == 3).astype(np.int16)[:, None]
    m_pth = (kinds == 4).astype(np.int16)[:, None]
    only = len(has) == 1
    for d in range(ndiag):
        lo = max(0, d - npx + 1)
        hi = min(h - 1, d) + 1          # rows lo..hi-1; their slots are lo+1..hi
        k = d + 2
        a = t[k - 1, lo + 1:hi + 1]
        b = t[k - 1, lo:hi]
        if only:
            kind = next(iter(has))
            if kind == 4:
                c = t[k - 2, lo:hi]
                pa = np.abs(b - c)
                pb = np.abs(a - c)
                pc = np.abs(a + b - c - c)
                pred = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))
            elif kind == 3:
                pred = (a + b) >> 1
            elif kind == 1:
                pred = a
            elif kind == 2:
                pred = b
            else:
                pred = 0
        else:
            rows = slice(lo + 1, hi + 1)
            pred = a * m_sub[rows] + b * m_up[rows]
            if 3 in has:
                pred += ((a + b) >> 1) * m_avg[rows]
            if 4 in has:
                c = t[k - 2, lo:hi]
                pa = np.abs(b - c)
                pb = np.abs(a - c)
                pc = np.abs(a + b - c - c)
                pred += np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c)) * m_pth[rows]
        t[k, lo + 1:hi + 1] = (fs[k, lo + 1:hi + 1] + pred) & 255
    return t[dd, yy + 1].astype(np.uint8).reshape(h, rb)


def _unfilter(raw: np.ndarray, h: int, rb: int, bpp: int, path) -> np.ndarray:
    """(h, 1 + rb) filtered rows -> (h, rb) bytes."""
    rows = raw.reshape(h, rb + 1)
    ftype = rows[:, 0]
    data = rows[:, 1:]
    top = int(ftype.max())
    if top > 4:
        bad = int(np.argmax(ftype > 4))
        raise Deep4DError(f"{path}: corrupt PNG data (unknown filter type {int(ftype[bad])} in row {bad})")
    if top <= 2:
        return _unfilter_fast(ftype, data, bpp)
    slow = np.flatnonzero(ftype > 2)
    first = int(slow[0])
    out = np.empty((h, rb), dtype=np.uint8)
    prev = None
    if first > 0:                       # rows before the first Average/Paeth row: the fast way
        out[:first] = _unfilter_fast(ftype[:first], data[:first], bpp)
        prev = out[first - 1]
    band = max(16, _WAVEFRONT_BUDGET // (4 * rb + 4))
    for s in range(first, h, band):
        e = min(h, s + band)
        out[s:e] = _unfilter_wavefront(ftype[s:e], data[s:e], bpp, prev)
        prev = out[e - 1]
    return out


def _to_samples(rows: np.ndarray, w: int, spp: int, depth: int) -> np.ndarray:
    """(h, rowbytes) unfiltered bytes -> (h, w, spp) samples (uint8, or uint16 for 16-bit)."""
    h = rows.shape[0]
    if depth == 8:
        return rows[:, :w * spp].reshape(h, w, spp)
    if depth == 16:
        return np.ascontiguousarray(rows[:, :w * spp * 2]).view(">u2").astype(np.uint16).reshape(h, w, spp)
    per_byte = 8 // depth
    shifts = (8 - depth - depth * np.arange(per_byte)).astype(np.uint8)
    vals = (rows[:, :, None] >> shifts) & np.uint8((1 << depth) - 1)
    return vals.reshape(h, -1)[:, :w * spp].reshape(h, w, spp)


def _chunks(data: bytes, path):
    """Yield (type, payload) of each chunk after the signature, checking lengths and the CRCs that matter."""
    pos = 8
    n = len(data)
    while True:
        if pos + 8 > n:
            raise Deep4DError(f"{path}: truncated PNG file (no IEND chunk)")
        length, kind = struct.unpack_from(">I4s", data, pos)
        end = pos + 8 + length
        if length > 0x7FFFFFFF or end + 4 > n:
            raise Deep4DError(f"{path}: truncated PNG file (chunk {kind.decode('latin-1')!r} is cut off)")
        payload = data[pos + 8:end]
        critical = not (kind[0] & 0x20)
        if critical or kind == b"tRNS":
            crc = struct.unpack_from(">I", data, end)[0]
            if crc != zlib.crc32(payload, zlib.crc32(kind)):
                raise Deep4DError(f"{path}: corrupt PNG file (CRC mismatch in chunk {kind.decode('latin-1')!r})")
        yield kind, payload
        if kind == b"IEND":
            return
        pos = end + 4


def _decode_png(data: bytes, path):
    """Pixels as stored (palette expanded) and the header fields."""
    if data[:8] != PNG_SIGNATURE:
        raise Deep4DError(f"{path}: not a PNG file")
    header = None
    palette = trns = None
    idat = []
    for kind, payload in _chunks(data, path):
        if header is None:
            if kind != b"IHDR":
                raise Deep4DError(f"{path}: corrupt PNG file (first chunk is not IHDR)")
            header = _check_header(payload, path)
        elif kind == b"PLTE":
            if len(payload) % 3 or not payload:
                raise Deep4DError(f"{path}: corrupt PNG palette ({len(payload)} bytes)")
            palette = np.frombuffer(payload, dtype=np.uint8).reshape(-1, 3)
        elif kind == b"tRNS":
            trns = payload
        elif kind == b"IDAT":
            idat.append(payload)
    w, h, depth, ctype, interlace = header
    if not idat:
        raise Deep4DError(f"{path}: PNG file has no image data (IDAT)")
    if ctype == 3 and palette is None:
        raise Deep4DError(f"{path}: palette PNG without a palette (PLTE)")
    spp = _SAMPLES[ctype]
    bpp = max(1, spp * depth // 8)

    def rowbytes(width):
        return (width * spp * depth + 7) // 8

    if interlace:
        passes = []
        for x0, y0, dx, dy in _ADAM7:
            pw, ph = (w - x0 + dx - 1) // dx, (h - y0 + dy - 1) // dy
            if pw > 0 and ph > 0:
                passes.append((x0, y0, dx, dy, pw, ph))
        expected = sum(ph * (1 + rowbytes(pw)) for *_, pw, ph in passes)
    else:
        expected = h * (1 + rowbytes(w))
    compressed = sum(len(c) for c in idat)
    if expected > MAX_DEFLATE_RATIO * compressed + 64:
        raise Deep4DError(f"{path}: truncated PNG image data ({compressed:,} compressed bytes cannot hold the "
                          f"{w}x{h} image the header claims)")
    try:
        dec = zlib.decompressobj()
        raw = dec.decompress(b"".join(idat), min(expected, 1 << 62))
    except zlib.error as e:
        raise Deep4DError(f"{path}: corrupt PNG image data (zlib: {e})") from None
    if len(raw) < expected:
        raise Deep4DError(f"{path}: truncated PNG image data ({len(raw)} of {expected} bytes)")
    raw = np.frombuffer(raw, dtype=np.uint8)
    if not interlace:
        samples = _to_samples(_unfilter(raw, h, rowbytes(w), bpp, path), w, spp, depth)
    else:
        samples = np.zeros((h, w, spp), dtype=np.uint16 if depth == 16 else np.uint8)
        pos = 0
        for x0, y0, dx, dy, pw, ph in passes:
            n = ph * (1 + rowbytes(pw))
            rows = _unfilter(raw[pos:pos + n], ph, rowbytes(pw), bpp, path)
            samples[y0::dy, x0::dx] = _to_samples(rows, pw, spp, depth)
            pos += n
    if ctype == 3:
        idx = samples[:, :, 0]
        if int(idx.max()) >= len(palette):
            raise Deep4DError(f"{path}: corrupt PNG file (pixel uses palette entry {int(idx.max())}, "
                              f"palette has {len(palette)})")
        if trns:
            lut = np.empty((len(palette), 4), dtype=np.uint8)
            lut[:, :3] = palette
            lut[:, 3] = 255
            alpha = np.frombuffer(trns, dtype=np.uint8)[:len(palette)]
            lut[:len(alpha), 3] = alpha
        else:
            lut = palette
        samples = lut[idx]
    elif depth < 8:                     # low-depth grey: scale to the 0..255 range
        samples = samples * np.uint8(255 // ((1 << depth) - 1))
    return np.ascontiguousarray(samples), (w, h, depth, ctype, interlace)


def _read_bytes(path) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError as e:
        raise Deep4DError(f"{path}: cannot read ({e.strerror or e})") from None


def read_png(path) -> np.ndarray:
    """Decode a PNG file: (H, W, C) with C = 1, 2, 3 or 4 as stored, row 0 at the top.

    dtype uint8, or uint16 for 16-bit files.  Palette images come back as RGB (RGBA with ``tRNS``); 1/2/4-bit
    grey is scaled to 0..255.  A colour-key ``tRNS`` of grey/RGB images is ignored.  Corrupt or truncated
    files raise :class:`Deep4DError` naming the file.
    """
    return _decode_png(_read_bytes(path), path)[0]


# -- other formats (through Pillow when present) ------------------------------------------------------------

def _sniff(path, head: bytes) -> str:
    if head[:8] == PNG_SIGNATURE:
        return "PNG"
    if head[:3] == JPEG_SIGNATURE:
        return "JPEG"
    ext = Path(path).suffix.lower()
    return {".png": "PNG", ".jpg": "JPEG", ".jpeg": "JPEG"}.get(ext, ext.lstrip(".").upper() or "unknown")


def _pillow():
    try:
        from PIL import Image  # noqa: WPS433 (optional dependency)
    except ImportError:
        return None
    return Image


def _no_pillow(path, fmt) -> Deep4DError:
    return Deep4DError(f"{path}: {fmt} images need Pillow, which this Python does not have; "
                       "convert the textures to PNG")


def _read_with_pillow(path, fmt):
    Image = _pillow()
    if Image is None:
        raise _no_pillow(path, fmt)
    try:
        with Image.open(path) as im:
            im.load()
            mode = im.mode
            real_fmt = im.format or fmt
            note = None
            if mode == "P":
                im = im.convert("RGBA" if "transparency" in im.info else "RGB")
            elif mode in ("1", "L", "LA", "RGB", "RGBA"):
                if mode == "1":
                    im = im.convert("L")
            elif mode in ("I;16", "I;16B", "I;16L"):
                pixels = np.asarray(im).astype(np.uint16)
                return pixels[:, :, None], ImageInfo(str(path), real_fmt, pixels.shape[1], pixels.shape[0], 1, 16, 16)
            else:
                note = f"{mode} image"
                im = im.convert("RGBA" if "A" in mode else "RGB")
            pixels = np.asarray(im)
    except OSError as e:
        raise Deep4DError(f"{path}: cannot read image ({e})") from None
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    pixels = np.ascontiguousarray(pixels, dtype=np.uint8)
    h, w, c = pixels.shape
    return pixels, ImageInfo(str(path), real_fmt, w, h, c, 8, 8, palette=(mode == "P"), note=note)


def read_image(path):
    """``(pixels, ImageInfo)`` for a PNG (built in) or, with Pillow, any format Pillow reads.

    The pixels are as stored (see :func:`read_png`); pass both to :func:`to_rgb8` for a texture.
    """
    data = _read_bytes(path)
    fmt = _sniff(path, data[:8])
    if fmt == "PNG":
        pixels, (w, h, depth, ctype, _) = _decode_png(data, path)
        return pixels, ImageInfo(str(path), "PNG", w, h, pixels.shape[2], pixels.dtype.itemsize * 8, depth,
                                 palette=(ctype == 3))
    return _read_with_pillow(path, fmt)


def to_rgb8(pixels: np.ndarray, info: ImageInfo, *, allow_conversion: bool = False) -> np.ndarray:
    """8-bit RGB (H, W, 3) from what :func:`read_image` returned.

    Already 8-bit RGB (palette images included): returned as is.  Otherwise (grey, 16-bit, alpha, or an
    exotic Pillow mode) it raises ``Deep4DError("<file>: 16-bit RGB image; textures must be 8-bit RGB")``
    unless ``allow_conversion``, in which case 16-bit is rounded to 8-bit, grey is replicated to RGB and alpha
    is dropped (not composited); ``info.conversion`` says what changed, for the caller to report.
    """
    if info.is_rgb8 and pixels.dtype == np.uint8:
        return pixels
    if not allow_conversion:
        raise Deep4DError(f"{info.path}: {info.describe()}; textures must be 8-bit RGB")
    px = pixels
    if px.dtype == np.uint16:
        px = ((px.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
    if px.shape[2] in (2, 4):
        px = px[:, :, :-1]
    if px.shape[2] == 1:
        px = np.repeat(px, 3, axis=2)
    return np.ascontiguousarray(px, dtype=np.uint8)


def read_image_rgb8(path, *, allow_conversion: bool = False) -> np.ndarray:
    """8-bit RGB (H, W, 3) pixels of an image file, row 0 at the top (see :func:`to_rgb8` for conversions)."""
    pixels, info = read_image(path)
    return to_rgb8(pixels, info, allow_conversion=allow_conversion)


# -- sizes ----------------------------------------------------------------------------------------------------

def _jpeg_size(f, path) -> tuple[int, int]:
    """Walk the JPEG markers up to the frame header (SOFn) and read its size."""
    def need(n):
        b = f.read(n)
        if len(b) < n:
            raise Deep4DError(f"{path}: truncated JPEG file (no frame header)")
        return b

    need(2)                                  # SOI, already checked
    while True:
        byte = need(1)
        if byte != b"\xff":
            raise Deep4DError(f"{path}: corrupt JPEG file (expected a marker at byte {f.tell() - 1})")
        marker = need(1)[0]
        while marker == 0xFF:                # fill bytes
            marker = need(1)[0]
        if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:
            continue                         # markers without a length
        if marker in (0xD9, 0xDA):
            raise Deep4DError(f"{path}: corrupt JPEG file (no frame header before the image data)")
        length = struct.unpack(">H", need(2))[0]
        if length < 2:
            raise Deep4DError(f"{path}: corrupt JPEG file (segment length {length})")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            _precision, h, w = struct.unpack(">BHH", need(5))
            if w == 0 or h == 0:
                raise Deep4DError(f"{path}: JPEG size {w}x{h} is not supported")
            return w, h
        f.seek(length - 2, os.SEEK_CUR)


def image_size(path) -> tuple[int, int]:
    """``(width, height)`` of an image without decoding it: PNG header, JPEG frame header, else Pillow."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            fmt = _sniff(path, head)
            if fmt == "PNG":
                f.seek(0)
                w, h, *_ = _check_header(_read_header_bytes(f, path), path)
                return w, h
            if fmt == "JPEG" and head[:3] == JPEG_SIGNATURE:
                f.seek(0)
                return _jpeg_size(f, path)
    except OSError as e:
        raise Deep4DError(f"{path}: cannot read ({e.strerror or e})") from None
    if fmt == "JPEG":
        raise Deep4DError(f"{path}: not a JPEG file")
    Image = _pillow()
    if Image is None:
        raise _no_pillow(path, fmt)
    try:
        with Image.open(path) as im:
            return tuple(im.size)
    except OSError as e:
        raise Deep4DError(f"{path}: cannot read image ({e})") from None
