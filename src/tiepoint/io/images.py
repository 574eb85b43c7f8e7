"""Read and write survey images without losing what photogrammetry needs.

* Pixels are read in their stored layout: the EXIF orientation tag is kept
  and never applied (COLMAP and OpenSfM work on stored pixels; rotating and
  keeping the tag would rotate twice and break GCP pixel coordinates).
* The size is checked from the header before decoding, against a pixel limit.
* A JPEG is decoded by libjpeg-turbo (simplejpeg) with its warnings as
  errors where they mean lost or damaged data, so a cut file with an end
  marker appended is refused, not filled with grey.
* Writing keeps the input's format, bit depth and channel layout (grey,
  grey+alpha, RGB, RGBA), and copies the original's metadata byte for byte:
  for JPEG every APPn and COM segment (EXIF, XMP with DJI gimbal and RTK
  tags, ICC profile, IPTC) but those that describe the coded image rather
  than the scene (JFIF, Adobe's colour transform, the MPF index), and the
  bytes after the end-of-image marker (a motion photo's video, a Samsung
  trailer); for PNG the ancillary chunks (eXIf, iCCP, iTXt/tEXt/zTXt with
  XMP, pHYs, sRGB, gAMA, cHRM).
* Every write goes to a temporary name in the destination folder and is
  renamed into place, so an interrupted run leaves no half file.
"""

from __future__ import annotations

import io
import os
import re
import stat
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from ..text import printable
from .files import NOT_A_FILE, TooLarge, open_regular, read_file, write_atomic

Image.MAX_IMAGE_PIXELS = None  # our own limit applies, before decoding

#: refuse to decode images above this many pixels (200 MP by default)
DEFAULT_MAX_PIXELS = 200_000_000
#: camera RAW files read through LibRaw (rawpy); TIFF-structured ones keep their EXIF
RAW_SUFFIXES = {".dng", ".cr2", ".nef", ".nrw", ".arw", ".srf", ".sr2", ".orf", ".rw2", ".pef", ".srw", ".raf",
                ".3fr", ".erf", ".kdc", ".mos", ".iiq", ".rwl"}
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff"} | RAW_SUFFIXES
_FORMATS = {"JPEG": ".jpg", "PNG": ".png", "TIFF": ".tif", "RAW": ".tif"}
#: the names an output of each format may have
FORMAT_SUFFIXES = {"JPEG": (".jpg", ".jpeg"), "PNG": (".png",), "TIFF": (".tif", ".tiff")}
#: image formats Tiepoint does not read: listed as not read, never passed over in silence
OTHER_IMAGE_SUFFIXES = {".gif": "GIF", ".webp": "WebP", ".bmp": "BMP", ".heic": "HEIF", ".heif": "HEIF",
                        ".avif": "AVIF", ".jp2": "JPEG 2000", ".j2k": "JPEG 2000", ".jxl": "JPEG XL",
                        ".psd": "Photoshop", ".exr": "OpenEXR", ".hdr": "Radiance HDR", ".pbm": "Netpbm",
                        ".pgm": "Netpbm", ".ppm": "Netpbm", ".pnm": "Netpbm", ".tga": "TGA", ".ico": "ICO",
                        ".svg": "SVG"}
VIDEO_SUFFIXES = {".mp4", ".mov", ".avi", ".mkv", ".m4v", ".mts", ".mpg", ".mpeg", ".webm"}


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
    #: a JPEG's bytes after its end-of-image marker, written after the output's
    trailer: bytes = field(repr=False, default=b"")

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


def max_bytes(max_pixels: int) -> int:
    """The largest file an image of ``max_pixels`` can be: uncompressed at
    16 bits in eight channels (or four, with a pyramid), plus 64 MiB of
    metadata.  A larger file is refused before it is read, so a huge or
    sparse file costs no memory."""
    return max_pixels * 16 + (64 << 20)


def _fail(path: Path, why: str) -> ImageError:
    return ImageError(f"{printable(path)}: {why}")


def read_image(path: str | os.PathLike, max_pixels: int = DEFAULT_MAX_PIXELS) -> SourceImage:
    """Read an image file in its stored pixel layout (RGB channel order).

    Raises :class:`ImageError` with a one-line reason for an empty,
    truncated, corrupt, undecodable or oversized file.
    """
    path = Path(path)
    try:
        raw = read_file(path, max_bytes(max_pixels))
    except TooLarge as e:
        raise _fail(path, f"{e.args[0]} bytes or more, more than an image of at most {max_pixels} pixels can "
                          f"take ({max_bytes(max_pixels)} bytes: 16 bits in 8 channels, plus 64 MiB)") from None
    except OSError as e:
        raise _fail(path, e.strerror or str(e)) from None
    if not raw:
        raise _fail(path, "empty file (0 bytes)")
    if path.suffix.lower() in RAW_SUFFIXES:
        return _read_raw(path, raw, max_pixels)
    if raw[:3] == b"\xff\xd8\xff":
        return _read_jpeg(path, raw, max_pixels)
    try:
        if _tiff_structured(raw):  # the stored size from the tags (Pillow cannot open every layout)
            fmt, ifd = "TIFF", tiff_ifd0(raw)
            width, height = int(ifd[256]), int(ifd[257])
        else:
            with Image.open(path) as probe:
                fmt = probe.format
                width, height = probe.size
    except Exception as e:  # Pillow raises many kinds for bad files
        raise _fail(path, f"not a readable image ({type(e).__name__}: {printable(e)})") from None
    if fmt not in ("PNG", "TIFF"):
        raise _fail(path, f"unsupported format {fmt}")
    _check_size(path, width, height, max_pixels)
    arr = _decode_tiff(raw) if fmt == "TIFF" else None  # already RGB(A)
    bgr = arr is None
    if bgr:
        arr = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
    if arr is None:
        raise _fail(path, f"{fmt} data could not be decoded (truncated or corrupt)")
    if arr.shape[0] != height or arr.shape[1] != width:
        raise _fail(path, f"decoded size {arr.shape[1]}x{arr.shape[0]} differs from the header's {width}x{height}")
    if fmt == "PNG" and raw[25:26] == b"\x04" and arr.ndim == 3 and arr.shape[2] == 4:
        arr = np.ascontiguousarray(arr[..., [0, 3]])  # grey+alpha, which OpenCV expands to BGRA
    elif bgr and arr.ndim == 3:
        arr = cv2.cvtColor(arr, {3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGBA}[arr.shape[2]])
    if arr.dtype not in (np.uint8, np.uint16):
        raise _fail(path, f"unsupported sample type {arr.dtype}")
    return SourceImage(path, arr, fmt, raw)


def _check_size(path: Path, width: int, height: int, max_pixels: int) -> None:
    if width <= 0 or height <= 0:
        raise _fail(path, f"the header gives no image size ({width}x{height})")
    if width * height > max_pixels:
        raise _fail(path, f"{width}x{height} = {width * height} pixels is over the limit of {max_pixels}")


# ------------------------------------------------------------------- JPEG

_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_SOF_HUFFMAN = {0xC0, 0xC1, 0xC2}  # baseline, extended and progressive DCT, Huffman-coded
# the next marker after entropy-coded data: 0xFF followed by neither a stuffed
# zero, a restart marker (RST0-7) nor a fill byte
_NEXT_MARKER = re.compile(rb"\xff[\xc0-\xcf\xd8-\xfe]")
# libjpeg warnings that mean lost or damaged image data (the rest, such as
# extraneous bytes between segments, leave the pixels whole)
_JPEG_DAMAGE = ("premature end", "bad huffman code", "bad arithmetic code", "instead of rst")


@dataclass
class _JpegFrame:
    segments: list[tuple[int, bytes]]  # (marker, whole segment) before the first scan
    width: int
    height: int
    components: int
    coding: int  # the SOFn marker
    scan: int  # where the first scan's entropy-coded data starts


def _jpeg_frame(data: bytes) -> _JpegFrame:
    """The marker segments of a JPEG up to its first scan, and its frame
    header; ValueError with the reason for a broken structure."""
    if data[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG stream")
    segments, i, sof = [], 2, None
    while True:
        while data[i:i + 2] == b"\xff\xff":  # fill bytes
            i += 1
        if i + 4 > len(data):
            raise ValueError("truncated JPEG (the header ends before the first scan)")
        if data[i] != 0xFF:  # extraneous bytes: skipped, as libjpeg does (it warns)
            i = data.find(b"\xff", i)
            if i < 0:
                raise ValueError("truncated JPEG (the header ends before the first scan)")
            continue
        marker = data[i + 1]
        if marker == 0xD9:
            raise ValueError("JPEG without image data (end of image before the first scan)")
        length = struct.unpack(">H", data[i + 2:i + 4])[0]
        if length < 2 or i + 2 + length > len(data):
            raise ValueError(f"truncated JPEG (the segment at byte {i} runs past the end)")
        segment = data[i:i + 2 + length]
        segments.append((marker, segment))
        i += 2 + length
        if marker in _SOF and length >= 8:
            sof = (marker, *struct.unpack(">HH", segment[5:9]), segment[9])
        if marker == 0xDA:
            break
    if sof is None:
        raise ValueError("corrupt JPEG header (no frame header before the first scan)")
    coding, height, width, components = sof
    return _JpegFrame(segments, width, height, components, coding, i)


def _jpeg_end(data: bytes, pos: int) -> int:
    """The offset just past the end-of-image marker of the image whose
    entropy-coded data starts at ``pos``, stepping over the segments between
    the scans of a progressive JPEG."""
    while True:
        m = _NEXT_MARKER.search(data, pos)
        if m is None:
            raise ValueError("truncated JPEG (no end-of-image marker)")
        i = m.start()
        marker = data[i + 1]
        if marker == 0xD9:
            return i + 2
        if marker == 0xD8 or i + 4 > len(data):
            raise ValueError(f"corrupt JPEG data (marker 0x{marker:02X} at byte {i} inside the image)")
        pos = i + 2 + struct.unpack(">H", data[i + 2:i + 4])[0]


def _is_app(segment: bytes, marker: int, name: bytes) -> bool:
    return segment[1] == marker and segment[4:4 + len(name)] == name


def _read_jpeg(path: Path, raw: bytes, max_pixels: int) -> SourceImage:
    """A JPEG's pixels in their stored layout: grey, or RGB (CMYK converted
    as Adobe's inverted CMYK, as OpenCV and Pillow do), and the bytes after
    its end-of-image marker unless an MPF index points into them."""
    try:
        frame = _jpeg_frame(raw)
        _check_size(path, frame.width, frame.height, max_pixels)
        end = _jpeg_end(raw, frame.scan)
    except ValueError as e:
        raise _fail(path, str(e)) from None
    blocks = -(-frame.width // 8) * -(-frame.height // 8)
    if frame.coding in _SOF_HUFFMAN and (end - frame.scan) * 8 < blocks:  # every 8x8 block costs a bit or more
        raise _fail(path, f"truncated or corrupt JPEG: {end - frame.scan} bytes of image data cannot hold "
                          f"{frame.width}x{frame.height} pixels")
    space = {1: "GRAY", 3: "RGB", 4: "CMYK"}.get(frame.components)
    if space is None:
        raise _fail(path, f"unsupported JPEG with {frame.components} colour components")
    arr = _decode_jpeg(path, raw, frame, end, space)
    if space == "GRAY":
        arr = arr.reshape(arr.shape[:2])
    elif space == "CMYK":
        cmyk = arr.astype(np.uint16)
        arr = ((cmyk[..., :3] * cmyk[..., 3:] + 127) // 255).astype(np.uint8)  # round(C K / 255), exactly
    if arr.shape[:2] != (frame.height, frame.width):
        raise _fail(path, f"decoded size {arr.shape[1]}x{arr.shape[0]} differs from the header's "
                          f"{frame.width}x{frame.height}")
    mpf = any(_is_app(seg, 0xE2, b"MPF\0") for _, seg in frame.segments)
    return SourceImage(path, arr, "JPEG", raw, b"" if mpf else raw[end:])


def _decode_jpeg(path: Path, raw: bytes, frame: _JpegFrame, end: int, space: str) -> np.ndarray:
    """Decode with libjpeg's warnings as errors; after a warning that leaves
    the pixels whole (extraneous bytes, an odd JFIF or ICC segment), decode
    again tolerating it, from the segments the decoder needs (TurboJPEG
    stops at a warning in the header even when told to tolerate them)."""
    import simplejpeg

    try:
        return simplejpeg.decode_jpeg(memoryview(raw)[:end], space, strict=True)
    except ValueError as e:
        if any(s in str(e).lower() for s in _JPEG_DAMAGE):
            raise _fail(path, f"corrupt or truncated JPEG ({printable(e)})") from None
    needed = [seg for m, seg in frame.segments if not (0xE0 <= m <= 0xEF or m == 0xFE) or _is_app(seg, 0xEE, b"Adobe")]
    try:
        return simplejpeg.decode_jpeg(b"\xff\xd8" + b"".join(needed) + raw[frame.scan:end], space, strict=False)
    except ValueError as e:
        raise _fail(path, f"JPEG data could not be decoded ({printable(e)})") from None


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
    if photometric in (0, 1) and arr.ndim == 3 and arr.shape[2] != 2:  # grey with extra samples other than alpha
        return None
    if photometric == 3 and cmap is not None:  # palette
        rgb = np.moveaxis(np.asarray(cmap)[:, arr], 0, -1)
        arr = (rgb >> 8).astype(np.uint8) if bits <= 8 else rgb.astype(np.uint16)
    elif photometric == 0:  # white is zero (the grey, not the alpha)
        arr = arr.copy()
        grey = arr[..., 0] if arr.ndim == 3 else arr
        grey[...] = np.iinfo(arr.dtype).max - grey
    elif photometric == 5 and arr.ndim == 3 and arr.shape[2] >= 4:  # CMYK
        top = float(np.iinfo(arr.dtype).max)
        c, m, y, k = (arr[..., i].astype(np.float64) / top for i in range(4))
        arr = np.round(np.stack([(1 - c) * (1 - k), (1 - m) * (1 - k), (1 - y) * (1 - k)], -1) * top).astype(arr.dtype)
    elif photometric not in (1, 2):
        return None
    if arr.ndim == 3 and arr.shape[2] not in (2, 3, 4):  # extra samples: left to OpenCV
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


def _carried(segment: bytes, components: int) -> bool:
    """Whether a JPEG APPn/COM segment is metadata an output keeps.  Not
    kept: Adobe's APP14, which gives the colour transform of the coded data
    (an output is coded as YCbCr or grey, and a reader that finds Adobe's
    "no transform" takes YCbCr for RGB); the MPF index (offsets of the other
    images in the file, which an output does not carry); and a CMYK file's
    ICC profile, which describes inks, not the RGB pixels read from it."""
    marker = segment[1]
    if not (0xE1 <= marker <= 0xEF or marker == 0xFE):
        return False
    if _is_app(segment, 0xEE, b"Adobe") or _is_app(segment, 0xE2, b"MPF\0"):
        return False
    return not (components == 4 and _is_app(segment, 0xE2, b"ICC_PROFILE\0"))


def jpeg_metadata(data: bytes) -> list[bytes]:
    """The APP1-APP15 and COM segments of a JPEG that an output keeps (EXIF,
    XMP, ICC, IPTC ...; see :func:`_carried`)."""
    frame = _jpeg_frame(data)
    return [seg for _, seg in frame.segments if _carried(seg, frame.components)]


def _splice_jpeg(encoded: bytes, source: bytes) -> bytes:
    meta = jpeg_metadata(source)
    if not meta:
        return encoded
    segs = _jpeg_frame(encoded).segments
    # keep the encoder's JFIF APP0 when the original had one, drop it when the
    # original starts with EXIF (JFIF and EXIF both claim to be first)
    source_has_jfif = any(m == 0xE0 for m, _ in _jpeg_frame(source).segments)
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


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _png_grey_alpha(pixels: np.ndarray) -> bytes:
    """A grey+alpha PNG (colour type 4, 8 or 16 bit), which OpenCV cannot
    write: unfiltered rows, deflated."""
    h, w = pixels.shape[:2]
    rows = np.ascontiguousarray(pixels.astype(pixels.dtype.newbyteorder(">"), copy=False)).view(np.uint8)
    scanlines = np.concatenate([np.zeros((h, 1), np.uint8), rows.reshape(h, -1)], axis=1)  # filter type 0
    ihdr = struct.pack(">IIBBBBB", w, h, 8 * pixels.dtype.itemsize, 4, 0, 0, 0)
    idat = zlib.compress(scanlines.tobytes(), 6)
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b"")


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
    from PIL import TiffImagePlugin

    exif = tiff_ifd0(source)
    info = TiffImagePlugin.ImageFileDirectory_v2(ifh=source[:8])  # the directory, with each tag's TIFF type
    fp = io.BytesIO(source)
    fp.seek(info.next)
    info.load(fp)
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
    """Encode ``pixels`` in the source's format with the source's metadata
    (none where ``source.raw`` is empty: a new file of that format)."""
    if pixels.shape[:2] != source.pixels.shape[:2]:
        raise ValueError(f"size changed from {source.pixels.shape[:2]} to {pixels.shape[:2]}")
    if source.format == "JPEG":
        if pixels.dtype != np.uint8:
            raise ValueError("JPEG output must be 8-bit")
        ok, enc = cv2.imencode(".jpg", _to_bgr(pixels), [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        return _splice_jpeg(enc.tobytes(), source.raw) + source.trailer if source.raw else enc.tobytes()
    if source.format == "PNG":
        if pixels.ndim == 3 and pixels.shape[2] == 2:
            enc_png = _png_grey_alpha(pixels)
        else:
            enc_png = cv2.imencode(".png", _to_bgr(pixels), [cv2.IMWRITE_PNG_COMPRESSION, 6])[1].tobytes()
        return _splice_png(enc_png, source.raw) if source.raw else enc_png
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


def write_like(path: str | os.PathLike, source: SourceImage, pixels: np.ndarray, jpeg_quality: int = 95) -> None:
    """Encode like the source (format, depth, metadata) and write atomically."""
    try:
        data = encode_like(source, pixels, jpeg_quality)
    except (ValueError, cv2.error) as e:
        raise _fail(Path(path), f"cannot encode: {e}") from None
    write_atomic(path, data)


def scan_images(folder: str | os.PathLike) -> tuple[list[Path], list[tuple[Path, str]]]:
    """Image files under ``folder`` (recursively, sorted, hidden names
    skipped), and the things found there that are not read, each with the
    reason: images of other formats, videos, symbolic links to folders
    (never followed, so a link cannot loop or lead out of the tree), and
    names of images that are not regular files (a named pipe or a link to
    a device: never opened, so they cannot block or fill the memory)."""
    folder = Path(folder)
    images, not_read = [], []
    for root, dirs, files in os.walk(folder, followlinks=False):
        dirs.sort()
        for d in [d for d in dirs if not d.startswith(".") and os.path.islink(os.path.join(root, d))]:
            not_read.append((Path(root) / d, "a symbolic link to a folder (links to folders are not followed)"))
        dirs[:] = [d for d in dirs if not d.startswith(".") and not os.path.islink(os.path.join(root, d))]
        for name in sorted(files):
            suffix = Path(name).suffix.lower()
            if name.startswith("."):
                continue
            if suffix in IMAGE_SUFFIXES:
                try:
                    regular = stat.S_ISREG(os.stat(os.path.join(root, name)).st_mode)
                except OSError:  # a link to nothing: listed, and the reader names it
                    regular = True
                if regular:
                    images.append(Path(root) / name)
                else:
                    not_read.append((Path(root) / name, NOT_A_FILE))
            elif suffix in OTHER_IMAGE_SUFFIXES:
                not_read.append((Path(root) / name, f"{OTHER_IMAGE_SUFFIXES[suffix]} is not a format Tiepoint "
                                                    "reads (JPEG, PNG, TIFF, camera RAW)"))
            elif suffix in VIDEO_SUFFIXES:
                not_read.append((Path(root) / name, "a video (tiepoint frames extracts its frames)"))
    return images, sorted(not_read)


def image_sizes(folder: str | os.PathLike, names: list[str]) -> dict[tuple[int, int], list[str]]:
    """The images ``names`` of ``folder`` by their size (width, height) as
    their headers give it; an unreadable header is left out (whatever reads
    the file whole will say what is wrong)."""
    out: dict[tuple[int, int], list[str]] = {}
    for n in names:
        try:
            with os.fdopen(open_regular(Path(folder) / n), "rb") as f, Image.open(f) as im:
                out.setdefault(tuple(im.size), []).append(n)
        except Exception:
            continue
    return out


def long_side(folder: str | os.PathLike, names: list[str]) -> int | None:
    """The longest side (px) among the images ``names`` of ``folder``, from
    their headers (None where none can be read)."""
    sides = [max(size) for size in image_sizes(folder, names)]
    return max(sides) if sides else None


def list_images(folder: str | os.PathLike) -> list[Path]:
    """Image files under ``folder`` (see :func:`scan_images`)."""
    return scan_images(folder)[0]
