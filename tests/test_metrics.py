import math

import numpy as np
import pytest

from tiepoint.metrics import mean_grey, metrics as all_metrics
from tiepoint.metrics import (ambe, cef, colorfulness, entropy, fuzziness, mse, psnr, sd, sobel_edges)


def grey(values, shape=(16, 16)):
    return np.asarray(values, np.uint8).reshape(shape)


def test_entropy_of_known_histograms():
    assert entropy(np.full((8, 8), 77, np.uint8)) == 0.0
    half = np.zeros((8, 8), np.uint8)
    half[:, 4:] = 200
    assert entropy(half) == pytest.approx(1.0)  # two equal bins: 1 bit
    assert entropy(np.arange(256, dtype=np.uint8).reshape(16, 16)) == pytest.approx(8.0)  # uniform: 8 bits
    quarter = np.repeat(np.array([0, 1, 2, 3], np.uint8) * 60, [8, 4, 2, 2]).reshape(4, 4)
    # p = 1/2, 1/4, 1/8, 1/8 -> 0.5 + 0.5 + 0.375 + 0.375 = 1.75 bits
    assert entropy(quarter) == pytest.approx(1.75)


def test_sd_and_mean():
    half = np.zeros((8, 8), np.uint8)
    half[:, 4:] = 200
    assert sd(half) == pytest.approx(100.0)  # population SD of {0, 200}
    assert mean_grey(half) == pytest.approx(100.0)


@pytest.mark.parametrize("g,expected", [
    (0, 0.0),      # p = sin(pi/2) = 1 -> min(1, 0) = 0
    (255, 0.0),    # p = 0
    (170, 1.0),    # p = sin(pi/6) = 0.5 -> 2 x 0.5
    (85, 2 * (1 - math.sqrt(3) / 2)),  # p = sin(pi/3)
])
def test_fuzziness_of_constant_images(g, expected):
    assert fuzziness(np.full((10, 10), g, np.uint8)) == pytest.approx(expected, abs=1e-12)


def test_colorfulness_of_synthetic_fields():
    flat = np.zeros((10, 10, 3), np.uint8)
    flat[:] = (200, 100, 50)
    # rg = 100, yb = 150 - 50 = 100 everywhere: CM = 0.3 sqrt(100^2 + 100^2)
    assert colorfulness(flat) == pytest.approx(0.3 * math.sqrt(2e4), rel=1e-6)
    split = np.zeros((10, 10, 3), np.uint8)
    split[:, :5] = (255, 0, 0)
    split[:, 5:] = (0, 255, 0)
    # rg = +-255: mean 0, sd 255; yb = 127.5: mean 127.5, sd 0 -> 255 + 0.3 x 127.5
    assert colorfulness(split) == pytest.approx(255 + 0.3 * 127.5, rel=1e-6)
    # signed, not absolute: a red/green split and an all-red field differ
    assert colorfulness(grey(np.full(256, 90))) == 0.0


def test_cef():
    a = np.zeros((4, 4, 3), np.uint8)
    a[:] = (200, 100, 50)
    b = np.zeros((4, 4, 3), np.uint8)
    b[:] = (250, 50, 0)
    assert cef(a, b) == pytest.approx(colorfulness(b) / colorfulness(a))
    g = grey(np.full(16, 30), (4, 4))
    assert math.isnan(cef(g, g))


def test_psnr_of_known_noise():
    a = np.full((20, 20, 3), 128, np.uint8)
    b = a.copy()
    b[::2] += 5
    b[1::2] -= 5  # every value off by exactly 5: MSE 25
    assert mse(a, b) == pytest.approx(25.0)
    assert psnr(a, b) == pytest.approx(10 * math.log10(255 ** 2 / 25))
    assert psnr(a, a) == math.inf
    assert ambe(a, b) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="shape"):
        mse(a, a[:10])


def test_psnr_uint16_on_8bit_scale():
    a = np.full((10, 10), 1000, np.uint16)
    b = a + 257  # one 8-bit level
    assert mse(a, b) == pytest.approx(1.0, rel=1e-5)


def test_edges_of_a_step_one_line_per_row():
    img = np.zeros((30, 40), np.uint8)
    img[:, 20:] = 200
    e = sobel_edges(img)
    assert e.sum() == 30  # thinning leaves one pixel per row
    assert e[:, 19].all()  # the last dark column is strictly above its left neighbour
    unthinned = sobel_edges(img, thinning=False)
    assert unthinned.sum() == 60  # columns 19 and 20 both see the jump
    horizontal = sobel_edges(img.T.copy())
    assert horizontal.sum() == 30 and horizontal[19].all()


def test_edges_of_ramps_follow_the_threshold():
    x = np.arange(60, dtype=np.float64)
    # |bx| of a ramp of slope s (levels per pixel) is s / 255: below 0.02 for s = 4, above for s = 8
    gentle = np.tile(np.round(20 + 4 * x[:50]), (10, 1)).astype(np.uint8)
    steep = np.tile(np.round(8 * x[:30]), (10, 1)).astype(np.uint8)
    assert sobel_edges(gentle).sum() == 0
    # a steep ramp is above threshold everywhere but thinning keeps only the column next to
    # the replicated border, where b first reaches its plateau
    e = sobel_edges(steep)
    assert e.sum() == 10 and e[:, 1].all()


def test_metrics_dict_layout():
    a = np.full((10, 10, 3), 100, np.uint8)
    m = all_metrics(a)
    assert set(m) == {"original"}
    assert {"entropy", "sd", "fuzziness", "colorfulness", "edge_count", "edge_density"} <= set(m["original"])
    m = all_metrics(a, a)
    assert m["psnr"] == math.inf and m["mse"] == 0 and m["ambe"] == 0


def test_pair_pass_equals_separate_measures(natural):
    from tiepoint import enhance
    from tiepoint.metrics import image_metrics

    out = enhance(natural, "proposed")
    m = all_metrics(natural, out)
    for side, img in (("original", natural), ("enhanced", out)):
        alone = image_metrics(img)
        for k, v in alone.items():
            assert m[side][k] == pytest.approx(v, rel=1e-12, abs=1e-12), (side, k)
    assert m["mse"] == pytest.approx(mse(natural, out), rel=1e-12)
    # and the 16-bit path agrees with the 8-bit one on the same values
    m16 = all_metrics(natural.astype(np.uint16) * 257, out.astype(np.uint16) * 257)
    assert m16["mse"] == pytest.approx(m["mse"], rel=1e-9)
    assert m16["enhanced"]["colorfulness"] == pytest.approx(m["enhanced"]["colorfulness"], rel=1e-9)
    assert m16["enhanced"]["entropy"] == pytest.approx(m["enhanced"]["entropy"], rel=1e-9)


@pytest.mark.parametrize("shape", [(120, 160), (7, 5), (1, 9), (40, 1)])
def test_edges_equal_a_direct_reference(shape):
    """The fused kernel against the definition written out with OpenCV's
    filter2D and NumPy (the implementation this project had first)."""
    import cv2

    rng = np.random.default_rng(5)
    g = (rng.random(shape) * 255).astype(np.uint8)
    if min(shape) > 2:
        g = cv2.GaussianBlur(g, (3, 3), 1)
    f = g.astype(np.float32) / 255
    ky = np.array([[1, 2, 1], [0, 0, 0], [-1, -2, -1]], np.float32) / 8
    by = cv2.filter2D(f, cv2.CV_32F, ky, borderType=cv2.BORDER_REPLICATE)
    bx = cv2.filter2D(f, cv2.CV_32F, np.ascontiguousarray(ky.T), borderType=cv2.BORDER_REPLICATE)
    b = (bx.astype(np.float64) * 2040) ** 2 + (by.astype(np.float64) * 2040) ** 2
    b = np.round(b)  # undo float32 rounding: the sums are integers on 0-255 levels
    e = b > (0.02 * 2040) ** 2
    p = np.pad(b, 1, mode="edge")
    left, right, up, down = p[1:-1, :-2], p[1:-1, 2:], p[:-2, 1:-1], p[2:, 1:-1]
    ax, ay = np.abs(np.round(bx * 2040)), np.abs(np.round(by * 2040))
    ref = e & (((ax >= ay) & (b > left) & (b >= right)) | ((ay >= ax) & (b > up) & (b >= down)))
    assert np.array_equal(sobel_edges(g), ref)


def test_grey_levels_of_every_8bit_colour():
    """The metrics' grey level of uint8 RGB is Y of YIQ rounded half up,
    ``(298936 R + 587043 G + 114021 B + 500000) // 10^6`` in exact integers;
    the uint32 kernels that compute it must agree on all 2^24
    colours, not only on the ones a test image happens to contain."""
    from tiepoint.methods.colour import grey8

    v = np.arange(256, dtype=np.int64)
    r, g, b = np.meshgrid(v, v, v, indexing="ij")
    exact = ((298936 * r + 587043 * g + 114021 * b + 500000) // 1000000).reshape(4096, 4096)
    rgb = np.stack([r, g, b], -1).reshape(4096, 4096, 3).astype(np.uint8)
    assert np.array_equal(grey8(rgb), exact.astype(np.uint8))
    # and the metric's histogram of them: each level's count worked out from the formula
    assert all_metrics(rgb)["original"]["mean"] == pytest.approx(exact.mean(), rel=1e-12)


def test_edges_at_the_borders_and_on_plateaus():
    """Worked by hand: a vertical step between columns 2 and 3 of a 5 x 6
    image gives b = (4 x 255)^2 in columns 2 and 3 and nothing elsewhere;
    thinning keeps column 2 only (strictly above its left neighbour, equal
    to its right one), in every row including the replicated first and last."""
    g = np.zeros((5, 6), np.uint8)
    g[:, 3:] = 255
    e = sobel_edges(g)
    assert e[:, 2].all() and e.sum() == 5
    assert sobel_edges(g, thinning=False)[:, 2:4].all() and sobel_edges(g, thinning=False).sum() == 10
    # a step at the very first column: the border pixel is never strictly above its outer neighbour
    g = np.zeros((4, 5), np.uint8)
    g[:, 1:] = 255
    assert sobel_edges(g).sum() == 0 and sobel_edges(g, thinning=False)[:, :2].all()


@pytest.mark.parametrize("shape", [(120, 160), (7, 5), (1, 9), (40, 1), (2, 2)])
def test_edge_count_from_rgb_rows_equals_the_grey_plane_path(shape):
    """edge_stats of uint8 RGB makes grey rows on the fly; it must count the
    same edges as the edge map of the grey plane, borders included."""
    from tiepoint.metrics import edge_stats

    rng = np.random.default_rng(11)
    rgb = (rng.random(shape + (3,)) * 255).astype(np.uint8)
    for image in (rgb, np.ascontiguousarray(rgb[..., ::-1]), np.repeat(rgb[..., :1], 3, axis=2)):
        n, density = edge_stats(image)
        assert n == int(sobel_edges(image).sum()) and density == n / (shape[0] * shape[1])


@pytest.mark.parametrize("shape", [(70, 90), (33, 8200), (1, 1), (2, 16500)])
def test_planar_pass_against_numpy(shape):
    """The block-and-plane pass of the metrics (32-bit lanes, row segments of
    8192 pixels, 32-row blocks) against NumPy in int64 and float64: grey
    histogram, colourfulness (Hasler and Suesstrunk 2003) and MSE, on sizes
    that leave partial blocks and segments, and on saturated extremes."""
    rng = np.random.default_rng(11)
    a = rng.integers(0, 256, shape + (3,)).astype(np.uint8)
    b = rng.integers(0, 256, shape + (3,)).astype(np.uint8)
    a[:, : 3 * shape[1] // 4] = 255  # white against black: every product at its largest, and a
    b[:, : 3 * shape[1] // 4] = 0  # 16500-pixel row's squared differences beyond 2^31
    m = all_metrics(a, b, edges=False)
    for side, img in (("original", a), ("enhanced", b)):
        v = img.astype(np.int64)
        level = (298936 * v[..., 0] + 587043 * v[..., 1] + 114021 * v[..., 2] + 500000) // 1000000
        p = np.bincount(level.ravel(), minlength=256) / level.size
        nz = p[p > 0]
        assert m[side]["entropy"] == pytest.approx(-(nz * np.log2(nz)).sum(), rel=1e-12, abs=1e-12)
        assert m[side]["mean"] == pytest.approx(level.mean(), rel=1e-12)
        f = img.astype(np.float64)
        rg, yb = f[..., 0] - f[..., 1], 0.5 * (f[..., 0] + f[..., 1]) - f[..., 2]
        cm = math.sqrt(rg.var() + yb.var()) + 0.3 * math.sqrt(rg.mean() ** 2 + yb.mean() ** 2)
        assert m[side]["colorfulness"] == pytest.approx(cm, rel=1e-9, abs=1e-9)
    assert m["mse"] == ((a.astype(np.int64) - b) ** 2).sum() / a.size
