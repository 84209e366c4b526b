"""Texture images of any format: :func:`read_image` returns the pixels as stored with an :class:`ImageInfo`,
:func:`to_rgb8` turns them into the 8-bit RGB a texture must be, and :func:`image_size` reads a size without
decoding (PNG header, JPEG frame marker).

PNG is built in (:mod:`.pngio`, numpy + zlib: Blender ships numpy but not Pillow); other formats go through
Pillow when it is importable, else a clear error.  :func:`to_rgb8` refuses (unless asked) to convert grey,
16-bit or alpha images silently.  Pixel arrays are ``(H, W, C)`` with row 0 the TOP row of the image.
"""
from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.fileio import read_bytes
from ..core.errors import Deep4DError
from .pngio import PNG_SIGNATURE, decode_png, read_header

JPEG_SIGNATURE = b"\xff\xd8\xff"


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

    The pixels are as stored (see :func:`.pngio.read_png`); pass both to :func:`to_rgb8` for a texture.
    """
    data = read_bytes(path)
    fmt = _sniff(path, data[:8])
    if fmt == "PNG":
        pixels, (w, h, depth, ctype, _) = decode_png(data, path)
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
                w, h, *_ = read_header(f, path)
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
