"""16-bit colour TIFF and camera RAW (DNG): stored layout, metadata, and the
COLMAP camera check, on files written here by independent writers (tifffile)
or by hand from the DNG 1.4 specification."""

import numpy as np
import pytest
import tifffile
from PIL import Image, TiffTags

from tiepoint.batch import BatchError, colmap_camera, run_batch
from tiepoint.io.images import (ImageError, encode_like, metadata_blocks, output_name, read_image, tiff_bytes,
                                write_like)

XMP = (b"<x:xmpmeta xmlns:x='adobe:ns:meta/'><rdf:RDF xmlns:rdf='http://www.w3.org/1999/02/22-rdf-syntax-ns#'>"
       b"<rdf:Description xmlns:drone-dji='http://www.dji.com/drone-dji/1.0/' drone-dji:GimbalPitchDegree='-90.0' "
       b"drone-dji:RtkFlag='50'/></rdf:RDF></x:xmpmeta>")


def _exif_ifds(focal=8.8):
    exif = {0x920A: (focal, TiffTags.RATIONAL), 0xA405: (24, TiffTags.SHORT)}
    gps = {1: ("N", TiffTags.ASCII), 2: ((52.0, 22.0, 30.12), TiffTags.RATIONAL),
           3: ("E", TiffTags.ASCII), 4: ((4.0, 53.0, 45.18), TiffTags.RATIONAL),
           6: (123.45, TiffTags.RATIONAL)}
    return exif, gps


def _tifffile_rgb16(path, pixels, orientation=6):
    """A 16-bit RGB TIFF as a raw converter writes it (make, model,
    orientation, XMP), by tifffile rather than the writer under test."""
    extratags = [(271, "s", 0, "DJI", True), (272, "s", 0, "FC6310", True), (274, "H", 1, orientation, True),
                 (700, "B", len(XMP), XMP, True)]
    tifffile.imwrite(path, pixels, photometric="rgb", extratags=extratags)


def _stored(h=40, w=64):
    """A 16-bit image whose stored layout is recognisable: a bright band on
    the left, values spread over the full 16-bit range."""
    y, x = np.mgrid[0:h, 0:w]
    a = np.stack([x * 1000 + y, y * 1500 + 7, (x * y * 13) % 65536], -1).astype(np.uint16)
    a[:, :8, 0] = 65000
    return a


def test_tiff_orientation_tag_is_kept_and_pixels_are_never_rotated(tmp_path):
    """Regression: OpenCV's TIFF decoder rotated the pixels by the
    orientation tag (even with IMREAD_IGNORE_ORIENTATION) and Pillow swapped
    width and height for orientations 5 to 8, so such TIFFs were refused or
    written rotated."""
    a = _stored()
    for orientation in range(1, 9):
        src = tmp_path / f"o{orientation}.tif"
        _tifffile_rgb16(src, a, orientation)
        img = read_image(src)
        assert img.format == "TIFF" and img.pixels.dtype == np.uint16
        assert np.array_equal(img.pixels, a), orientation  # the stored layout, exactly
        out = tmp_path / f"out{orientation}.tif"
        write_like(out, img, img.pixels)
        with tifffile.TiffFile(out) as tf:  # read back by an independent reader
            page = tf.pages[0]
            assert page.tags[274].value == orientation
            assert np.array_equal(page.asarray(), a)


def test_16bit_rgb_tiff_keeps_depth_exif_gps_xmp_and_colmap_camera(tmp_path):
    a = _stored()
    exif, gps = _exif_ifds()
    tags = {271: ("DJI", None), 272: ("FC6310", None), 274: (6, TiffTags.SHORT),
            700: (XMP, TiffTags.BYTE), 282: (72.0, None), 283: (72.0, None), 296: (2, None)}
    src = tmp_path / "IMG_0001.tif"
    src.write_bytes(tiff_bytes(a, tags, {0x8769: {k: v for k, (v, _) in exif.items()},
                                         0x8825: {k: v for k, (v, _) in gps.items()}}, byte_order=">"))
    with tifffile.TiffFile(src) as tf:  # the test input is a valid TIFF to an independent reader
        assert tf.byteorder == ">" and np.array_equal(tf.pages[0].asarray(), a)
        assert tf.pages[0].tags["ExifTag"].value["FocalLength"] == pytest.approx(8.8)
    img = read_image(src)
    enhanced = (65535 - img.pixels).astype(np.uint16)
    out = tmp_path / "out.tif"
    write_like(out, img, enhanced)
    back = read_image(out)
    assert back.pixels.dtype == np.uint16 and np.array_equal(back.pixels, enhanced)
    assert metadata_blocks(out.read_bytes(), "TIFF") == metadata_blocks(src.read_bytes(), "TIFF")
    assert out.read_bytes()[:2] == b"MM"  # the original's byte order
    with Image.open(out) as im:
        ex = im.getexif()
        assert ex[271] == "DJI" and ex[274] == 6 and XMP in bytes(ex[700])
        assert ex.get_ifd(0x8825)[2] == (52.0, 22.0, 30.12)
    cam_in, cam_out = colmap_camera(src), colmap_camera(out)
    assert cam_in == cam_out
    assert cam_out["camera"].startswith("DJI-FC6310") and cam_out["focal_length"] is not None
    assert cam_out["gps"][0] == pytest.approx(52 + 22 / 60 + 30.12 / 3600, abs=1e-9)


def test_compressed_tiff_stays_compressed(tmp_path):
    a = _stored()
    src = tmp_path / "z.tif"
    tifffile.imwrite(src, a, photometric="rgb", compression="zlib")
    img = read_image(src)
    data = encode_like(img, img.pixels)
    assert len(data) < a.nbytes  # deflate
    (tmp_path / "o.tif").write_bytes(data)
    with tifffile.TiffFile(tmp_path / "o.tif") as tf:
        assert tf.pages[0].compression == 8  # deflate
    assert np.array_equal(read_image(tmp_path / "o.tif").pixels, a)


# ------------------------------------------------------------------ camera RAW


def _dng(path, w=96, h=64, make="Tiepoint", model="Test DNG", orientation=1, focal=24.0):
    """A minimal Bayer DNG (DNG specification 1.4: CFA photometric 32803,
    RGGB pattern, black and white levels, identity colour matrix, neutral
    white balance) with make, model, orientation, EXIF focal length and GPS.
    The scene is a grey ramp with a red square, so the developed colours
    are predictable."""
    y, x = np.mgrid[0:h, 0:w]
    scene = np.stack([x / w, x / w, x / w], -1) * 0.6 + 0.2
    scene[8:24, 8:24] = (0.9, 0.1, 0.1)
    cfa = np.empty((h, w))
    cfa[0::2, 0::2] = scene[0::2, 0::2, 0]  # R
    cfa[0::2, 1::2] = scene[0::2, 1::2, 1]  # G
    cfa[1::2, 0::2] = scene[1::2, 0::2, 1]  # G
    cfa[1::2, 1::2] = scene[1::2, 1::2, 2]  # B
    raw = np.round(cfa * 4095).astype(np.uint16)
    S = TiffTags.SIGNED_RATIONAL
    tags = {271: (make, None), 272: (model, None), 274: (orientation, TiffTags.SHORT),
            50706: (b"\x01\x04\x00\x00", TiffTags.BYTE), 50707: (b"\x01\x01\x00\x00", TiffTags.BYTE),
            50708: (f"{make} {model}", None), 33421: ((2, 2), TiffTags.SHORT),
            33422: (b"\x00\x01\x01\x02", TiffTags.BYTE), 50714: (0, TiffTags.LONG), 50717: (4095, TiffTags.LONG),
            50721: ((1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), S),
            50778: (21, TiffTags.SHORT), 50728: ((1.0, 1.0, 1.0), TiffTags.RATIONAL)}
    _, gps = _exif_ifds(focal)
    data = tiff_bytes(raw, tags, {0x8769: {0x920A: focal, 0xA405: int(focal)},
                                  0x8825: {k: v for k, (v, _) in gps.items()}}, photometric=32803)
    path.write_bytes(data)
    return data


def test_dng_is_developed_in_its_stored_layout(tmp_path):
    p = tmp_path / "DJI_0001.DNG"
    _dng(p, orientation=6)
    img = read_image(p)
    assert img.format == "RAW" and img.output_format == "TIFF"
    assert img.pixels.dtype == np.uint16 and img.pixels.shape == (64, 96, 3)  # not rotated by orientation 6
    px = img.pixels.astype(int)
    redness = px[..., 0] - px[..., 1:].max(-1)
    assert redness[12:20, 12:20].mean() > 30_000  # the red square, where it was stored (measured 40,620)
    assert np.abs(redness[40:60, 30:90]).max() < 500  # the grey ramp stays grey (measured 17)
    ramp = img.pixels[40, 30:90, 1].astype(float)
    assert np.all(np.diff(ramp[::6]) > 0)  # the grey ramp rises to the right
    assert output_name(p).name == "DJI_0001.tif"


def test_dng_batch_gives_16bit_tiff_with_the_cameras_metadata(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    _dng(src / "a.dng", orientation=1)
    _dng(src / "b.dng", orientation=8)
    s = run_batch(src, tmp_path / "out", "clahe clip=3 tiles=4", jobs=1, verify="all", progress=False)
    assert s.failed == 0 and s.done == 2, s.errors
    for name in ("a", "b"):
        out = tmp_path / "out" / f"{name}.tif"
        img = read_image(out)
        assert img.format == "TIFF" and img.pixels.dtype == np.uint16 and img.pixels.shape == (64, 96, 3)
        raw = (src / f"{name}.dng").read_bytes()
        assert metadata_blocks(out.read_bytes(), "TIFF") == metadata_blocks(raw, "RAW")
        with tifffile.TiffFile(out) as tf:
            tags = tf.pages[0].tags
            assert "DNGVersion" not in tags and tags["Make"].value == "Tiepoint"
        cam = colmap_camera(out)
        assert cam["camera"].startswith("Tiepoint-Test DNG") and cam["focal_length"] is not None
    # a second run finds both up to date
    again = run_batch(src, tmp_path / "out", "clahe clip=3 tiles=4", jobs=1, verify="all", progress=False)
    assert again.skipped == 2 and again.done == 0


def test_bad_raw_one_line_error_and_batch_goes_on(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    (src / "broken.nef").write_bytes(np.random.default_rng(3).bytes(5000))
    _dng(src / "good.dng")
    s = run_batch(src, tmp_path / "out", "clahe", jobs=1, progress=False)
    assert s.done == 1 and s.failed == 1
    (err,) = s.errors
    assert "broken.nef" in err and "not a readable camera RAW" in err and "\n" not in err
    with pytest.raises(ImageError, match="over the limit"):
        read_image(src / "good.dng", max_pixels=1000)


def test_raw_and_tiff_of_the_same_name_are_refused(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    _dng(src / "IMG_7.dng")
    tifffile.imwrite(src / "IMG_7.tif", _stored())
    with pytest.raises(BatchError, match=r"IMG_7.* would both be written as .*IMG_7.tif") as e:
        run_batch(src, tmp_path / "out", "clahe", jobs=1, progress=False)
    assert "\n" not in str(e.value)
    assert not (tmp_path / "out").exists()  # refused before anything was written


def test_experiment_refuses_raw_with_a_way_forward(tmp_path):
    from tiepoint.experiment.compare import Experiment
    from tiepoint.experiment.options import ExperimentError, ExperimentOptions

    src = tmp_path / "in"
    src.mkdir()
    for i in range(3):
        _dng(src / f"r{i}.dng")
    with pytest.raises(ExperimentError, match="COLMAP cannot read.*16-bit TIFF"):
        Experiment(src, tmp_path / "ws", ExperimentOptions(methods=["clahe"]))
