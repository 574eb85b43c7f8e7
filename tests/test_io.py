import functools
import io
import os
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from tiepoint.io.files import write_atomic
from tiepoint.io.images import ImageError, encode_like, jpeg_metadata, read_image, write_like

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


@functools.cache
def _icc():
    """One sRGB profile for the whole module: LittleCMS stamps the current
    second into every profile it makes (regression: two made a second apart
    differed, and the byte-for-byte test failed on a busy machine)."""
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


# ------------------------------------------------------------ hostile and odd JPEGs (issue 12)


def _textured(h=256, w=256, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    a = np.stack([xx % 256, yy % 256, (xx + yy) % 256], -1).astype(np.float64)
    return np.clip(a + rng.normal(0, 20, a.shape), 0, 255).astype(np.uint8)


def _jpeg(a, **kw):
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, "JPEG", **kw)
    return buf.getvalue()


@pytest.mark.parametrize("progressive", [False, True])
def test_cut_jpeg_with_an_end_marker_appended_is_refused(tmp_path, progressive):
    """Regression: half a JPEG plus FFD9 was read (libjpeg warns "premature
    end of data segment" and OpenCV fills the rest with grey)."""
    raw = _jpeg(_textured(), quality=90, progressive=progressive)
    p = tmp_path / "cut.jpg"
    p.write_bytes(raw[: len(raw) // 2] + b"\xff\xd9")
    with pytest.raises(ImageError, match="premature end|truncated") as e:
        read_image(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("where", ["before the end marker", "between header segments"])
def test_jpeg_warning_that_leaves_the_pixels_whole_is_read(tmp_path, where):
    """Junk bytes between segments: libjpeg warns "extraneous bytes" and
    skips them; the pixels are those of the clean file (OpenCV read such
    files, and so must Tiepoint)."""
    raw = _jpeg(_textured(64, 64), quality=90)
    at = len(raw) - 2 if where == "before the end marker" else 20  # 20: after SOI and JFIF's APP0
    assert where != "between header segments" or raw[20:22] == b"\xff\xdb"
    p = tmp_path / "junk.jpg"
    p.write_bytes(raw[:at] + b"\x00\x01\x02" + raw[at:])
    clean = tmp_path / "clean.jpg"
    clean.write_bytes(raw)
    assert np.array_equal(read_image(p).pixels, read_image(clean).pixels)


def _claims(w, h):
    """A 16x16 grey JPEG whose frame header is edited to claim w x h pixels."""
    raw = bytearray(_jpeg(np.full((16, 16, 3), 90, np.uint8)))
    i = raw.find(b"\xff\xc0")
    raw[i + 5:i + 9] = struct.pack(">HH", h, w)
    return bytes(raw)


def test_tiny_jpeg_claiming_180_megapixels_is_refused_before_decoding(tmp_path):
    """Regression: a 632-byte JPEG whose SOF claims 20000x9000 passed the
    default 200 MP limit and was decoded into 1.8 GB.  Its size is refused
    from the header by a lower limit, and at the default limit by the
    header against the data: every 8x8 block costs at least a bit."""
    import tracemalloc

    p = tmp_path / "bomb.jpg"
    p.write_bytes(_claims(20000, 9000))
    assert p.stat().st_size < 700
    with pytest.raises(ImageError, match="over the limit"):
        read_image(p, max_pixels=100_000_000)
    tracemalloc.start()
    with pytest.raises(ImageError, match="cannot hold 20000x9000 pixels"):
        read_image(p)
    assert tracemalloc.get_traced_memory()[1] < 10_000_000  # refused before the 540 MB decode
    tracemalloc.stop()


def test_jpeg_with_a_trailer_after_the_end_marker_keeps_it(tmp_path):
    """A motion photo: the video follows the JPEG's end marker and the XMP
    gives its length from the end of the file, which stays true when the
    trailer is kept byte for byte after the enhanced image."""
    video = b"\x00\x00\x00\x18ftypmp42\x00\x00\x00\x00mp42isom" + np.random.default_rng(5).bytes(5000)
    xmp = (b"http://ns.adobe.com/xap/1.0/\x00<x:xmpmeta xmlns:x='adobe:ns:meta/'><rdf:RDF><rdf:Description "
           b"GCamera:MotionPhoto='1'><Container:Directory><rdf:Seq><rdf:li><Container:Item Item:Mime='image/jpeg'/>"
           b"</rdf:li><rdf:li><Container:Item Item:Mime='video/mp4' Item:Length='%d'/></rdf:li></rdf:Seq>"
           b"</Container:Directory></rdf:Description></rdf:RDF></x:xmpmeta>" % len(video))
    jpeg = _jpeg(_textured(96, 128), quality=90, exif=_exif(1))
    app1 = b"\xff\xe1" + struct.pack(">H", len(xmp) + 2) + xmp
    src = tmp_path / "PXL_0001.MP.jpg"
    src.write_bytes(jpeg[:2] + app1 + jpeg[2:] + video)
    img = read_image(src)
    assert img.trailer == video and img.pixels.shape == (96, 128, 3)
    out = tmp_path / "out.jpg"
    write_like(out, img, 255 - img.pixels)
    data = out.read_bytes()
    assert data.endswith(b"\xff\xd9" + video)
    assert jpeg_metadata(data) == jpeg_metadata(src.read_bytes())
    assert np.abs(read_image(out).pixels.astype(int) - (255 - img.pixels)).mean() < 3


def test_mpo_second_image_and_index_are_not_carried(tmp_path):
    """An MPF index gives the further images' offsets from the start of the
    file, which the enhanced first image moves, and they describe the
    original pixels: the output is a plain JPEG of the first image."""
    first, second = _textured(48, 64, 1), _textured(48, 64, 2)
    src = tmp_path / "stereo.jpg"
    Image.fromarray(first).save(src, "MPO", save_all=True, append_images=[Image.fromarray(second)], quality=95)
    img = read_image(src)
    out = tmp_path / "out.jpg"
    write_like(out, img, img.pixels)
    data = out.read_bytes()
    assert b"MPF\x00" not in data and data.count(b"\xff\xd8") == 1 and data.endswith(b"\xff\xd9")
    with Image.open(out) as im:
        assert im.format == "JPEG"
    assert img.format == "JPEG" and img.trailer == b""


def test_cmyk_jpeg_comes_out_as_ycbcr_with_its_colours(tmp_path):
    """Regression: Adobe's APP14 (transform 0: "not YCbCr") was copied into
    the YCbCr output, so every reader decoded it as RGB.  The CMYK input is
    read as RGB (Adobe's inverted CMYK: R = C K / 255, as OpenCV and Pillow
    do), the output is YCbCr with no Adobe segment, and two independent
    readers see the input's colours in it."""
    yy, xx = np.mgrid[0:64, 0:96]
    rgb = np.stack([xx * 2 + 40, yy * 3 + 20, 220 - xx - yy], -1).astype(np.uint8)  # smooth: chroma survives 4:2:0
    rgb[16:40, 24:56] = (200, 30, 40)  # a red patch
    src = tmp_path / "cmyk.jpg"
    Image.fromarray(rgb).convert("CMYK").save(src, "JPEG", quality=95)
    raw = src.read_bytes()
    assert b"Adobe" in raw
    img = read_image(src)
    assert img.pixels.shape == (64, 96, 3)
    cv = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert np.abs(img.pixels.astype(int) - cv).max() <= 1  # OpenCV's integer rounding differs by one
    assert np.abs(img.pixels.astype(int) - rgb).mean() < 3  # Pillow wrote C = 255 - R ..., K = 0
    out = tmp_path / "out.jpg"
    write_like(out, img, img.pixels)
    data = out.read_bytes()
    with Image.open(out) as im:
        assert im.mode == "RGB"
        pil = np.asarray(im).astype(int)
    cv_out = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].astype(int)
    for decoded in (pil, cv_out):
        assert np.abs(decoded - img.pixels).mean() < 3  # JPEG's loss at quality 95 (measured 1.3)
        assert np.abs(decoded[20:36, 28:52] - (200, 30, 40)).max() < 10  # the red patch is red
    assert b"Adobe" not in data


@pytest.mark.parametrize("depth", [8, 16])
def test_grey_alpha_png_keeps_its_layout_and_alpha(tmp_path, depth):
    """Regression: grey+alpha came out RGBA (OpenCV expands it to BGRA and
    cannot write two channels)."""
    dtype = np.uint8 if depth == 8 else np.uint16
    top = np.iinfo(dtype).max
    yy, xx = np.mgrid[0:20, 0:30]
    a = np.stack([xx * top // 29, yy * top // 19], -1).astype(dtype)
    src = tmp_path / "la.png"
    if depth == 8:
        Image.fromarray(a, "LA").save(src)
    else:
        import tifffile  # an independent writer of 16-bit grey+alpha: TIFF in, for the PNG writer below

        tifffile.imwrite(tmp_path / "la.tif", a, photometric="minisblack", extrasamples=[2])
        src = tmp_path / "la.tif"
    img = read_image(src)
    assert img.pixels.shape == (20, 30, 2) and np.array_equal(img.pixels, a)
    out = tmp_path / f"out{src.suffix}"
    enhanced = a.copy()
    enhanced[..., 0] = top - a[..., 0]
    write_like(out, img, enhanced)
    back = read_image(out)
    assert back.pixels.shape == (20, 30, 2) and np.array_equal(back.pixels, enhanced)
    if depth == 8:
        with Image.open(out) as im:  # an independent reader
            assert im.mode == "LA" and np.array_equal(np.asarray(im), enhanced)
    png = tmp_path / "16.png"
    png.write_bytes(encode_like(read_image(_png_like(tmp_path, dtype)), enhanced))
    assert png.read_bytes()[24:26] == bytes([depth, 4])  # bit depth, colour type grey+alpha
    back = cv2.imdecode(np.fromfile(png, np.uint8), cv2.IMREAD_UNCHANGED)  # an independent reader (as BGRA)
    assert back.dtype == dtype and np.array_equal(back[..., 0], enhanced[..., 0])
    assert np.array_equal(back[..., 3], enhanced[..., 1])


def _png_like(tmp_path, dtype):
    """A grey+alpha PNG of 20x30 pixels with a text chunk (8 bit by Pillow;
    16 bit by hand from the PNG specification)."""
    p = tmp_path / f"like{np.dtype(dtype).itemsize}.png"
    if dtype == np.uint8:
        Image.fromarray(np.zeros((20, 30, 2), np.uint8), "LA").save(p)
        return p
    rows = b"".join(b"\x00" + bytes(30 * 4) for _ in range(20))
    chunk = lambda k, b: struct.pack(">I", len(b)) + k + b + struct.pack(">I", zlib.crc32(k + b))  # noqa: E731
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 30, 20, 16, 4, 0, 0, 0))
                  + chunk(b"tEXt", b"Comment\x00la16") + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))
    return p


def test_printable_escapes_control_characters():
    from tiepoint.text import printable

    assert printable("a\nb\x1b[31mc\td\u202ee.jpg") == "a\\nb\\x1b[31mc\\td\\u202ee.jpg"
    assert printable(os.fsdecode(b"bad\xff.jpg")) == "bad\\udcff.jpg"  # a name that is not UTF-8
    assert printable("naïve ü/日本.jpg") == "naïve ü/日本.jpg"
    assert printable(printable("x\ny")) == "x\\ny"
