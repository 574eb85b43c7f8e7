"""Read and write survey images without losing what photogrammetry needs.

* Pixels are read in their stored layout: the EXIF orientation tag is kept
  and never applied (COLMAP and OpenSfM work on stored pixels; rotating and
  keeping the tag would rotate twice and break GCP pixel coordinates).
* The size is checked from the header before decoding, against a pixel limit.
* Writing keeps the input's format and bit depth, and copies the original's
  metadata byte for byte: for JPEG every APPn segment but the JFIF header
  (EXIF, XMP with DJI gimbal and RTK tags, ICC profile, IPTC), for PNG the
  ancillary chunks (eXIf, iCCP, iTXt/tEXt/zTXt with XMP, pHYs, sRGB, gAMA,
  cHRM).
* Every write goes to a temporary name in the destination folder and is
  renamed into place, so an interrupted run leaves no half file.
"""

from __future__ import annotations

import io
import os
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

Image.MAX_IMAGE_PIXELS = None  # our own limit applies, before decoding

#: refuse to decode images above this many pixels (200 MP by default)
DEFAULT_MAX_PIXELS = 200_000_000
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff"}
_FORMATS = {"JPEG": ".jpg", "PNG": ".png", "TIFF": ".tif", "MPO": ".jpg"}


class ImageError(Exception):
    """A file that cannot be read or written; the message names the file and
    says why in one line."""


@dataclass
class SourceImage:
    """What was read: stored-layout pixels (RGB order, grey as HxW) plus what
    writing needs to reproduce the file's kind and metadata."""

    path: Path
    pixels: np.ndarray
    format: str
    raw: bytes = field(repr=False, default=b"")

    @property
    def suffix(self) -> str:
        return _FORMATS[self.format]


def _fail(path: Path, why: str) -> ImageError:
    return ImageError(f"{path}: {why}")


def read_image(path: str | os.PathLike, max_pixels: int = DEFAULT_MAX_PIXELS) -> SourceImage:
    """Read an image file in its stored pixel layout (RGB channel order).

    Raises :class:`ImageError` with a one-line reason for an empty,
    truncated, undecodable or oversized file.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise _fail(path, e.strerror or str(e)) from None
    if not raw:
        raise _fail(path, "empty file (0 bytes)")
    try:
        with Image.open(path) as probe:
            fmt = probe.format
            width, height = probe.size
    except Exception as e:  # Pillow raises many kinds for bad files
        raise _fail(path, f"not a readable image ({type(e).__name__}: {e})") from None
    if fmt not in _FORMATS:
        raise _fail(path, f"unsupported format {fmt}")
    if width * height > max_pixels:
        raise _fail(path, f"{width}x{height} = {width * height} pixels is over the limit of {max_pixels}")
    arr = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise _fail(path, f"{fmt} data could not be decoded (truncated or corrupt)")
    if fmt in ("JPEG", "MPO") and not raw.rstrip(b"\0").endswith(b"\xff\xd9"):
        raise _fail(path, "truncated JPEG (no end-of-image marker)")
    if arr.shape[0] != height or arr.shape[1] != width:
        raise _fail(path, f"decoded size {arr.shape[1]}x{arr.shape[0]} differs from the header's {width}x{height}")
    if arr.ndim == 3:
        code = {3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGBA}[arr.shape[2]]
        arr = cv2.cvtColor(arr, code)
    if arr.dtype not in (np.uint8, np.uint16):
        raise _fail(path, f"unsupported sample type {arr.dtype}")
    return SourceImage(path, arr, "JPEG" if fmt == "MPO" else fmt, raw)


# ----------------------------------------------------------------- metadata


def _jpeg_segments(data: bytes) -> list[tuple[int, bytes]]:
    """The marker segments before the first scan: ``(marker, whole segment)``."""
    if data[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG stream")
    out, i = [], 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise ValueError("bad JPEG marker")
        marker = data[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        if marker in (0xD9, 0xDA):
            break
        length = struct.unpack(">H", data[i + 2:i + 4])[0]
        out.append((marker, data[i:i + 2 + length]))
        i += 2 + length
    return out


def jpeg_metadata(data: bytes) -> list[bytes]:
    """All APP1-APP15 and COM segments of a JPEG (EXIF, XMP, ICC, IPTC ...)."""
    return [seg for m, seg in _jpeg_segments(data) if 0xE1 <= m <= 0xEF or m == 0xFE]


def _splice_jpeg(encoded: bytes, source: bytes) -> bytes:
    meta = jpeg_metadata(source)
    if not meta:
        return encoded
    segs = _jpeg_segments(encoded)
    # keep the encoder's JFIF APP0 when the original had one, drop it when the
    # original starts with EXIF (JFIF and EXIF both claim to be first)
    source_has_jfif = any(m == 0xE0 for m, _ in _jpeg_segments(source))
    i = 2
    head = b""
    if segs and segs[0][0] == 0xE0:
        i += len(segs[0][1])
        head = segs[0][1] if source_has_jfif else b""
    return b"\xff\xd8" + head + b"".join(meta) + encoded[i:]


_PNG_KEEP = {b"eXIf", b"iCCP", b"iTXt", b"tEXt", b"zTXt", b"pHYs", b"sRGB", b"gAMA", b"cHRM", b"tIME"}


def _png_chunks(data: bytes) -> list[tuple[bytes, bytes]]:
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("not a PNG stream")
    out, i = [], 8
    while i + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[i:i + 8])
        out.append((kind, data[i:i + 12 + length]))
        i += 12 + length
        if kind == b"IEND":
            break
    return out


def _splice_png(encoded: bytes, source: bytes) -> bytes:
    chunks = _png_chunks(encoded)
    have = {k for k, _ in chunks}
    keep = [c for k, c in _png_chunks(source) if k in _PNG_KEEP and k not in have]
    if not keep:
        return encoded
    head = b"\x89PNG\r\n\x1a\n" + chunks[0][1]  # IHDR
    return head + b"".join(keep) + b"".join(c for _, c in chunks[1:])


def _tiff_bytes(pixels: np.ndarray, source: bytes) -> bytes:
    """TIFF through Pillow where it can keep EXIF, XMP and ICC (8-bit and
    grey), else OpenCV (16-bit colour), which keeps none: the metadata check
    then refuses an output whose original had any."""
    try:
        with Image.open(io.BytesIO(source)) as src:
            exif = src.getexif()
            icc = src.info.get("icc_profile")
            compression = src.info.get("compression", "raw")
            xmp = src.tag_v2.get(700) if hasattr(src, "tag_v2") else None
    except Exception:
        exif, icc, compression, xmp = None, None, "raw", None
    if pixels.dtype == np.uint8 or pixels.ndim == 2:
        im = Image.fromarray(pixels)
        buf = io.BytesIO()
        kwargs = {"compression": compression if compression in ("raw", "tiff_lzw", "tiff_deflate") else "raw"}
        if exif:
            kwargs["exif"] = exif
        if icc:
            kwargs["icc_profile"] = icc
        if xmp:
            kwargs["tiffinfo"] = {700: xmp}
        im.save(buf, "TIFF", **kwargs)
        return buf.getvalue()
    ok, enc = cv2.imencode(".tif", _to_bgr(pixels))
    if not ok:
        raise ValueError("TIFF encoding failed")
    return enc.tobytes()


def _to_bgr(pixels: np.ndarray) -> np.ndarray:
    if pixels.ndim == 3 and pixels.shape[2] == 3:
        return cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR)
    if pixels.ndim == 3 and pixels.shape[2] == 4:
        return cv2.cvtColor(pixels, cv2.COLOR_RGBA2BGRA)
    return pixels


def encode_like(source: SourceImage, pixels: np.ndarray, jpeg_quality: int = 95) -> bytes:
    """Encode ``pixels`` in the source's format with the source's metadata."""
    if pixels.shape[:2] != source.pixels.shape[:2]:
        raise ValueError(f"size changed from {source.pixels.shape[:2]} to {pixels.shape[:2]}")
    if source.format == "JPEG":
        if pixels.dtype != np.uint8:
            raise ValueError("JPEG output must be 8-bit")
        ok, enc = cv2.imencode(".jpg", _to_bgr(pixels), [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        return _splice_jpeg(enc.tobytes(), source.raw)
    if source.format == "PNG":
        ok, enc = cv2.imencode(".png", _to_bgr(pixels), [cv2.IMWRITE_PNG_COMPRESSION, 6])
        return _splice_png(enc.tobytes(), source.raw)
    if source.format == "TIFF":
        return _tiff_bytes(pixels, source.raw)
    raise ValueError(f"cannot write format {source.format}")


_TIFF_KEEP = (271, 272, 274, 305, 306, 315, 33432)  # make, model, orientation, software, date, artist, copyright


def metadata_blocks(data: bytes, fmt: str) -> list:
    """The metadata a file carries, in a form that compares equal when it
    was kept: JPEG APPn/COM segments, PNG ancillary chunks, TIFF's EXIF,
    GPS, ICC and XMP."""
    if fmt == "JPEG":
        return jpeg_metadata(data)
    if fmt == "PNG":
        return [c for k, c in _png_chunks(data) if k in _PNG_KEEP and k != b"tIME"]
    with Image.open(io.BytesIO(data)) as im:
        exif = im.getexif()
        out = [(t, exif.get(t)) for t in _TIFF_KEEP if t != 305]
        out.append(sorted(exif.get_ifd(0x8769).items()))
        out.append(sorted(exif.get_ifd(0x8825).items()))
        out.append(im.info.get("icc_profile"))
        out.append(im.tag_v2.get(700) if hasattr(im, "tag_v2") else None)
    return out


def write_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder
    and a rename: readers see the old file or the whole new one, never part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tiepoint-", suffix=".part", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def write_like(path: str | os.PathLike, source: SourceImage, pixels: np.ndarray, jpeg_quality: int = 95) -> None:
    """Encode like the source (format, depth, metadata) and write atomically."""
    try:
        data = encode_like(source, pixels, jpeg_quality)
    except (ValueError, cv2.error) as e:
        raise _fail(Path(path), f"cannot encode: {e}") from None
    write_atomic(path, data)


def list_images(folder: str | os.PathLike) -> list[Path]:
    """Image files under ``folder`` (recursively, sorted, hidden names and
    symlink loops skipped)."""
    folder = Path(folder)
    out = []
    for root, dirs, files in os.walk(folder, followlinks=False):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for name in sorted(files):
            if not name.startswith(".") and Path(name).suffix.lower() in IMAGE_SUFFIXES:
                out.append(Path(root) / name)
    return out
