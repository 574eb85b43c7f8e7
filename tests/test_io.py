import io
import os
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from tiepoint.io.images import (ImageError, encode_like, jpeg_metadata, read_image, write_atomic, write_like)

XMP = (b"http://ns.adobe.com/xap/1.0/\x00<x:xmpmeta xmlns:x='adobe:ns:meta/'><rdf:RDF "
       b"xmlns:rdf='http://www.w3.org/1999/02/22-rdf-syntax-ns#'><rdf:Description "
       b"xmlns:drone-dji='http://www.dji.com/drone-dji/1.0/' drone-dji:GimbalPitchDegree='-90.0' "
       b"drone-dji:RtkFlag='50'/></rdf:RDF></x:xmpmeta>")


def _exif(orientation=6):
    ex = Image.Exif()
    ex[0x010F] = "DJI"
    ex[0x0110] = "FC6310"
    ex[0x0112] = orientation
    ex.get_ifd(0x8769)[0x920A] = 8.8
    return ex.tobytes()


def _icc():
    from PIL import ImageCms

    return ImageCms.ImageCmsProfile(ImageCms.createProfile("sRGB")).tobytes()


def _jpeg_with_everything(path: Path, w=48, h=32):
    a = np.zeros((h, w, 3), np.uint8)
    a[:, : w // 4] = (250, 10, 10)  # a red band on the left of the stored pixels
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, "JPEG", quality=95, exif=_exif(), icc_profile=_icc())
    data = buf.getvalue()
    app1 = b"\xff\xe1" + struct.pack(">H", len(XMP) + 2) + XMP
    data = data[:2] + app1 + data[2:]  # XMP right after SOI
    path.write_bytes(data)
    return data


def test_jpeg_keeps_exif_xmp_icc_byte_for_byte_and_stored_layout(tmp_path):
    src = tmp_path / "DJI_0001.JPG"
    raw = _jpeg_with_everything(src)
    img = read_image(src)
    assert img.pixels.shape == (32, 48, 3)  # orientation 6 is not applied
    assert img.pixels[:, :10, 0].mean() > 200  # the red band stays on the left
    out = tmp_path / "out" / "DJI_0001.JPG"
    write_like(out, img, 255 - img.pixels)
    assert jpeg_metadata(out.read_bytes()) == jpeg_metadata(raw)
    with Image.open(out) as im:
        assert im.getexif()[0x0112] == 6
        assert im.getexif()[0x0110] == "FC6310"
        assert im.info["icc_profile"] == _icc()
    assert b"drone-dji:GimbalPitchDegree='-90.0'" in out.read_bytes()
    back = read_image(out).pixels
    assert back.shape == (32, 48, 3) and back[:, :10, 0].mean() < 50


def test_png_16bit_keeps_depth_and_chunks(tmp_path):
    a = (np.arange(20 * 30 * 3).reshape(20, 30, 3) * 37 % 65536).astype(np.uint16)
    src = tmp_path / "a.png"
    ok, enc = cv2.imencode(".png", a[..., ::-1])
    data = enc.tobytes()
    text = b"tEXt" + b"Comment\x00survey 7"
    chunk = struct.pack(">I", len(text) - 4) + text + struct.pack(">I", zlib.crc32(text))
    src.write_bytes(data[:33] + chunk + data[33:])
    img = read_image(src)
    assert img.pixels.dtype == np.uint16 and np.array_equal(img.pixels, a)
    out = tmp_path / "b.png"
    write_like(out, img, img.pixels)
    assert np.array_equal(read_image(out).pixels, a)
    assert b"survey 7" in out.read_bytes()


@pytest.mark.parametrize("mode", ["L", "RGBA", "P", "CMYK", "I;16"])
def test_odd_layouts_read(tmp_path, mode):
    a = (np.arange(16 * 24 * 3).reshape(16, 24, 3) % 200).astype(np.uint8)
    im = Image.fromarray(a)
    im = im.convert(mode) if mode != "I;16" else Image.fromarray((a[..., 0].astype(np.uint16) * 300))
    fmt = "JPEG" if mode == "CMYK" else ("TIFF" if mode == "I;16" else "PNG")
    p = tmp_path / f"x.{fmt.lower()}"
    im.save(p, fmt)
    img = read_image(p)
    assert img.pixels.shape[:2] == (16, 24)
    out = tmp_path / f"y.{fmt.lower()}"
    write_like(out, img, img.pixels)
    assert read_image(out).pixels.shape == img.pixels.shape


@pytest.mark.parametrize("content,why", [
    (b"", "empty file"),
    (os.urandom(2000), "not a readable image"),
])
def test_bad_files_one_line_naming_the_file(tmp_path, content, why):
    p = tmp_path / "bad file é.jpg"
    p.write_bytes(content)
    with pytest.raises(ImageError) as e:
        read_image(p)
    msg = str(e.value)
    assert str(p) in msg and why in msg and "\n" not in msg


def test_truncated_jpeg(tmp_path):
    p = tmp_path / "t.jpg"
    raw = _jpeg_with_everything(p, 256, 256)
    p.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ImageError, match="truncated|decoded"):
        read_image(p)


def test_pixel_limit_refuses_before_decoding(tmp_path):
    p = tmp_path / "big.png"
    Image.new("L", (400, 300)).save(p)
    with pytest.raises(ImageError, match="over the limit"):
        read_image(p, max_pixels=100_000)
    assert read_image(p, max_pixels=120_000).pixels.shape == (300, 400)


def test_wrong_extension_is_read_by_content(tmp_path):
    p = tmp_path / "really_a_png.jpg"
    Image.new("RGB", (8, 8), (10, 20, 30)).save(p, "PNG")
    img = read_image(p)
    assert img.format == "PNG"
    assert encode_like(img, img.pixels)[:4] == b"\x89PNG"


def test_size_change_refused(tmp_path):
    p = tmp_path / "a.png"
    Image.new("RGB", (8, 8)).save(p)
    img = read_image(p)
    with pytest.raises(ValueError, match="size"):
        encode_like(img, np.zeros((4, 4, 3), np.uint8))


def test_atomic_write_leaves_no_partial_file(tmp_path):
    target = tmp_path / "x.bin"
    target.write_bytes(b"old")

    with pytest.raises(TypeError):
        write_atomic(target, object())  # fails while writing
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["x.bin"]
    write_atomic(target, b"new")
    assert target.read_bytes() == b"new"


def test_atomic_write_gives_the_permissions_of_a_plain_write(tmp_path):
    """Regression: outputs were left with the temporary file's 0600, so
    another user, a web server or an OpenDroneMap container could not read
    them."""
    plain = tmp_path / "plain.bin"
    plain.write_bytes(b"x")
    out = tmp_path / "atomic.bin"
    write_atomic(out, b"x")
    assert (out.stat().st_mode & 0o777) == (plain.stat().st_mode & 0o777)
