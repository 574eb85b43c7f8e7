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
#: camera RAW files read through LibRaw (rawpy); TIFF-structured ones keep their EXIF
RAW_SUFFIXES = {".dng", ".cr2", ".nef", ".nrw", ".arw", ".srf", ".sr2", ".orf", ".rw2", ".pef", ".srw", ".raf",
                ".3fr", ".erf", ".kdc", ".mos", ".iiq", ".rwl"}
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff"} | RAW_SUFFIXES
_FORMATS = {"JPEG": ".jpg", "PNG": ".png", "TIFF": ".tif", "MPO": ".jpg", "RAW": ".tif"}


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

    @property
    def output_format(self) -> str:
        """What an output is written as: the input's format, and a 16-bit
        TIFF for a camera RAW (nothing writes RAW back)."""
        return "TIFF" if self.format == "RAW" else self.format


def output_name(path: Path) -> Path:
    """The output file for input ``path``: the same name, or ``.tif`` for a
    camera RAW."""
    return path.with_suffix(".tif") if path.suffix.lower() in RAW_SUFFIXES else path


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
    if path.suffix.lower() in RAW_SUFFIXES:
        return _read_raw(path, raw, max_pixels)
    try:
        with Image.open(path) as probe:
            fmt = probe.format
            width, height = probe.size
            if fmt == "TIFF":  # Pillow swaps the size for orientations 5-8; the stored size is the tags'
                width, height = probe.tag_v2.get(256, width), probe.tag_v2.get(257, height)
    except Exception as e:  # Pillow raises many kinds for bad files
        raise _fail(path, f"not a readable image ({type(e).__name__}: {e})") from None
    if fmt not in _FORMATS:
        raise _fail(path, f"unsupported format {fmt}")
    if width * height > max_pixels:
        raise _fail(path, f"{width}x{height} = {width * height} pixels is over the limit of {max_pixels}")
    arr = _decode_tiff(raw) if fmt == "TIFF" else None  # already RGB(A)
    bgr = arr is None
    if bgr:
        arr = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
    if arr is None:
        raise _fail(path, f"{fmt} data could not be decoded (truncated or corrupt)")
    if fmt in ("JPEG", "MPO") and not raw.rstrip(b"\0").endswith(b"\xff\xd9"):
        raise _fail(path, "truncated JPEG (no end-of-image marker)")
    if arr.shape[0] != height or arr.shape[1] != width:
        raise _fail(path, f"decoded size {arr.shape[1]}x{arr.shape[0]} differs from the header's {width}x{height}")
    if bgr and arr.ndim == 3:
        arr = cv2.cvtColor(arr, {3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGBA}[arr.shape[2]])
    if arr.dtype not in (np.uint8, np.uint16):
        raise _fail(path, f"unsupported sample type {arr.dtype}")
    return SourceImage(path, arr, "JPEG" if fmt == "MPO" else fmt, raw)


def _decode_tiff(raw: bytes) -> np.ndarray | None:
    """The first page of a TIFF in its stored layout as grey or RGB(A)
    (OpenCV's TIFF decoder applies the orientation tag even when told not
    to), or None for a layout this does not handle (OpenCV then tries)."""
    import tifffile

    try:
        with tifffile.TiffFile(io.BytesIO(raw)) as tf:
            page = tf.pages[0]
            arr = page.asarray()
            photometric = int(page.photometric)
            planar = int(page.planarconfig)
            cmap = page.colormap if photometric == 3 else None
            bits = page.bitspersample
    except Exception:
        return None
    if planar == 2 and arr.ndim == 3:
        arr = np.moveaxis(arr, 0, -1)
    if arr.dtype not in (np.uint8, np.uint16):
        return None
    if photometric == 3 and cmap is not None:  # palette
        rgb = np.moveaxis(np.asarray(cmap)[:, arr], 0, -1)
        arr = (rgb >> 8).astype(np.uint8) if bits <= 8 else rgb.astype(np.uint16)
    elif photometric == 0:  # white is zero
        arr = np.iinfo(arr.dtype).max - arr
    elif photometric == 5 and arr.ndim == 3 and arr.shape[2] >= 4:  # CMYK
        top = float(np.iinfo(arr.dtype).max)
        c, m, y, k = (arr[..., i].astype(np.float64) / top for i in range(4))
        arr = np.round(np.stack([(1 - c) * (1 - k), (1 - m) * (1 - k), (1 - y) * (1 - k)], -1) * top).astype(arr.dtype)
    elif photometric not in (1, 2):
        return None
    if arr.ndim == 3 and arr.shape[2] not in (3, 4):  # grey + alpha, extra samples: left to OpenCV
        return None
    return np.ascontiguousarray(arr)


def _read_raw(path: Path, raw: bytes, max_pixels: int) -> SourceImage:
    """A camera RAW developed by LibRaw (rawpy) to 16-bit RGB: camera white
    balance, no automatic brightening, sRGB primaries with LibRaw's default
    BT.709 tone curve, and the sensor's stored layout (LibRaw's rotation by
    the orientation flag is turned off, as for every other format: the tag
    is kept instead)."""
    import rawpy

    try:
        with rawpy.imread(io.BytesIO(raw)) as r:
            h, w = r.sizes.height, r.sizes.width
            if h * w > max_pixels:
                raise _fail(path, f"{w}x{h} = {w * h} pixels is over the limit of {max_pixels}")
            rgb = r.postprocess(use_camera_wb=True, output_bps=16, no_auto_bright=True, user_flip=0)
    except ImageError:
        raise
    except Exception as e:  # LibRaw's errors: unsupported, truncated, corrupt
        raise _fail(path, f"not a readable camera RAW ({type(e).__name__}: {e})") from None
    return SourceImage(path, np.ascontiguousarray(rgb), "RAW", raw)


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


# IFD0 tags that describe the pixel data: written anew, never copied
_TIFF_STRUCTURE = {254, 255, 256, 257, 258, 259, 262, 266, 273, 277, 278, 279, 280, 281, 284, 317, 320, 322, 323,
                   324, 325, 330, 338, 339, 340, 341, 347, 530, 531, 532, 34665, 34853, 40965}
_DNG_TAGS = range(50706, 52600)  # DNG's own tags: the developed output is not a DNG


def tiff_ifd0(data: bytes) -> "Image.Exif":
    """IFD0 of a TIFF-structured file (TIFF, DNG and TIFF-based RAWs), read
    without decoding it (Pillow cannot open a DNG)."""
    exif = Image.Exif()
    exif.load(data)
    return exif


def _tiff_source_tags(source: bytes) -> tuple[dict, dict, str, bool]:
    """IFD0 tags (value, type) of a TIFF-structured file that are not about
    its pixel layout, its EXIF and GPS sub-IFDs, its byte order, and
    whether its pixels are compressed."""
    exif = tiff_ifd0(source)
    info = exif._info  # the directory, with each tag's TIFF type
    keep = {t: (info[t], info.tagtype.get(t)) for t in info if t not in _TIFF_STRUCTURE and t not in _DNG_TAGS}
    sub = {0x8769: dict(exif.get_ifd(0x8769)), 0x8825: dict(exif.get_ifd(0x8825))}
    return keep, sub, "<" if source[:2] == b"II" else ">", exif.get(259, 1) not in (1, None)


def tiff_bytes(pixels: np.ndarray, tags: dict | None = None, sub_ifds: dict | None = None,
               byte_order: str = "<", deflate: bool = False, photometric: int | None = None) -> bytes:
    """A baseline TIFF of ``pixels`` (H x W grey or H x W x C, uint8 or
    uint16, one strip) carrying ``tags`` (``{tag: (value, type or None)}``)
    in IFD0 and the EXIF (0x8769) and GPS (0x8825) sub-IFDs given as dicts,
    serialised by Pillow's TIFF directory writer.  Pillow's own TIFF encoder
    has no 16-bit colour mode; this writes the samples directly.
    ``photometric`` overrides the colour interpretation (grey or RGB from
    the shape by default).  Multi-value BYTE tags must be given as bytes."""
    from PIL import TiffImagePlugin, TiffTags

    if pixels.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"TIFF output must be 8 or 16 bit, not {pixels.dtype}")
    h, w = pixels.shape[:2]
    spp = 1 if pixels.ndim == 2 else pixels.shape[2]
    data = np.ascontiguousarray(pixels.astype(pixels.dtype.newbyteorder(byte_order), copy=False)).tobytes()
    if deflate:
        import zlib

        data = zlib.compress(data, 6)
    prefix = b"II" if byte_order == "<" else b"MM"
    ifd = TiffImagePlugin.ImageFileDirectory_v2(prefix=prefix)
    for tag, (value, typ) in (tags or {}).items():
        if typ is not None:
            ifd.tagtype[tag] = typ
        ifd[tag] = value
    bits = 8 * pixels.dtype.itemsize
    ifd[256], ifd[257] = w, h
    ifd[258] = (bits,) * spp if spp > 1 else bits
    ifd[259] = 8 if deflate else 1
    ifd[262] = photometric if photometric is not None else (1 if spp <= 2 else 2)  # BlackIsZero or RGB
    ifd[277] = spp
    ifd[278] = h
    ifd[284] = 1
    if spp in (2, 4):
        ifd[338] = 2  # an unassociated alpha channel
    ifd.tagtype[273] = ifd.tagtype[279] = TiffTags.LONG
    ifd[273] = 0  # made absolute by Pillow: the strip follows the directory
    ifd[279] = len(data)
    for tag, values in (sub_ifds or {}).items():
        if values:
            ifd.tagtype[tag] = TiffTags.LONG
            ifd[tag] = values
    head = prefix + (b"\x2a\x00" if byte_order == "<" else b"\x00\x2a") + (8).to_bytes(4, "little" if byte_order == "<" else "big")
    return head + ifd.tobytes(8) + data


def _tiff_bytes(pixels: np.ndarray, source: bytes) -> bytes:
    """TIFF with the original's IFD0 tags (make, model, orientation, XMP,
    ICC, resolution ...) and its EXIF and GPS sub-IFDs; deflate-compressed
    when the original was compressed at all, else uncompressed."""
    try:
        tags, sub, order, compressed = _tiff_source_tags(source)
    except Exception:
        tags, sub, order, compressed = {}, {}, "<", False
    return tiff_bytes(pixels, tags, sub, order, deflate=compressed)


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
    if source.format in ("TIFF", "RAW"):
        if source.format == "RAW" and not _tiff_structured(source.raw):
            raise ValueError("this RAW format keeps its EXIF outside a TIFF structure, which Tiepoint cannot "
                             "copy: refusing to write an output without the camera's metadata")
        return _tiff_bytes(pixels, source.raw)
    raise ValueError(f"cannot write format {source.format}")


def _tiff_structured(data: bytes) -> bool:
    return data[:4] in (b"II*\x00", b"MM\x00*")


_TIFF_KEEP = (271, 272, 274, 305, 306, 315, 33432)  # make, model, orientation, software, date, artist, copyright


def metadata_blocks(data: bytes, fmt: str) -> list:
    """The metadata a file carries, in a form that compares equal when it
    was kept: JPEG APPn/COM segments, PNG ancillary chunks, TIFF's EXIF,
    GPS, ICC and XMP."""
    if fmt == "JPEG":
        return jpeg_metadata(data)
    if fmt == "PNG":
        return [c for k, c in _png_chunks(data) if k in _PNG_KEEP and k != b"tIME"]
    if fmt == "RAW" and not _tiff_structured(data):
        return [data[:0]]  # nothing Tiepoint can read, so nothing an output could keep
    exif = tiff_ifd0(data)
    out = [(t, exif.get(t)) for t in _TIFF_KEEP if t != 305]
    out.append(sorted(exif.get_ifd(0x8769).items()))
    out.append(sorted(exif.get_ifd(0x8825).items()))
    out.append(exif.get(34675))  # ICC profile
    out.append(exif.get(700))  # XMP
    return out


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _umask()


def write_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder
    and a rename: readers see the old file or the whole new one, never part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tiepoint-", suffix=".part", dir=path.parent)
    try:
        if hasattr(os, "fchmod"):  # mkstemp's 0600 would hide outputs from other users and tools
            os.fchmod(fd, 0o666 & ~_UMASK)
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
