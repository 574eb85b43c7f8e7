"""Colour spaces and dtype handling shared by every method.

The NTSC YIQ matrix is MATLAB's ``rgb2ntsc`` (docs/methods.md, section 2); the
way back follows MATLAB's ``ntsc2rgb``: negatives are set to zero and a pixel
with a channel above one is divided by its own maximum, which keeps its hue.
"""

from __future__ import annotations

import cv2
import numpy as np

#: RGB -> YIQ (MATLAB ``rgb2ntsc``).  Row 0 gives the luminance weights.
RGB_TO_YIQ = np.array(
    [
        [0.298936, 0.587043, 0.114021],
        [0.595946, -0.274389, -0.321557],
        [0.211497, -0.522911, 0.311413],
    ],
    dtype=np.float64,
)
YIQ_TO_RGB = np.linalg.inv(RGB_TO_YIQ)
LUMA_WEIGHTS = RGB_TO_YIQ[0]

SCALE = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}
SUPPORTED_DTYPES = ("uint8", "uint16", "float32")


def check_image(image: np.ndarray) -> None:
    """Raise ``ValueError`` unless ``image`` is a grey, RGB or RGBA image of a
    supported dtype (uint8, uint16, float32 in [0, 1])."""
    if not isinstance(image, np.ndarray):
        raise TypeError(f"expected a NumPy array, got {type(image).__name__}")
    if image.dtype.name not in SUPPORTED_DTYPES:
        raise ValueError(f"unsupported dtype {image.dtype}; use one of {', '.join(SUPPORTED_DTYPES)}")
    if image.ndim == 2:
        pass
    elif image.ndim == 3 and image.shape[2] in (1, 2, 3, 4):
        pass
    else:
        raise ValueError(f"expected an HxW, HxWx1, HxWx3 or HxWx4 image, got shape {image.shape}")
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f"empty image of shape {image.shape}")


def split_alpha(image: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Return ``(colour, alpha)``; ``alpha`` is None for grey and RGB.

    Grey+alpha (HxWx2) and RGBA (HxWx4) lose their last channel, which the
    caller puts back untouched with :func:`merge_alpha`.
    """
    if image.ndim == 3 and image.shape[2] in (2, 4):
        return image[..., :-1], image[..., -1:]
    return image, None


def merge_alpha(colour: np.ndarray, alpha: np.ndarray | None) -> np.ndarray:
    if alpha is None:
        return colour
    if colour.ndim == 2:
        colour = colour[..., None]
    return np.concatenate([colour, alpha], axis=2)


def to_float(image: np.ndarray) -> np.ndarray:
    """uint8/uint16/float32 -> float32 in [0, 1] (a new array).  A single
    channel becomes HxW."""
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    scale = SCALE.get(image.dtype)
    if scale is None:
        out = np.array(image, dtype=np.float32, copy=True)
        np.clip(out, 0.0, 1.0, out=out)
        np.nan_to_num(out, copy=False, nan=0.0)
        return out
    return image.astype(np.float32) * np.float32(1.0 / scale)


def from_float(image: np.ndarray, dtype: np.dtype, like_shape: tuple[int, ...]) -> np.ndarray:
    """Quantise float32 [0, 1] to ``dtype`` once (round half up, clip) and give
    it the channel layout of ``like_shape``."""
    dtype = np.dtype(dtype)
    scale = SCALE.get(dtype)
    if scale is None:
        out = np.clip(image, 0.0, 1.0).astype(np.float32, copy=False)
    else:
        out = image * np.float32(scale)
        out += np.float32(0.5)
        np.clip(out, 0.0, scale, out=out)
        out = out.astype(dtype)
    if len(like_shape) == 3 and out.ndim == 2:
        out = out[..., None]
    return out


def rgb_to_yiq(rgb: np.ndarray) -> np.ndarray:
    """float32 HxWx3 RGB -> HxWx3 YIQ (MATLAB ``rgb2ntsc``)."""
    return cv2.transform(rgb, RGB_TO_YIQ.astype(np.float32))


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Y of YIQ for a float32 RGB image (HxW); a grey image is its own Y."""
    if rgb.ndim == 2:
        return rgb
    return cv2.transform(rgb, LUMA_WEIGHTS[None, :].astype(np.float32))


def yiq_to_rgb(yiq: np.ndarray) -> np.ndarray:
    """HxWx3 YIQ -> RGB in [0, 1] with MATLAB ``ntsc2rgb`` gamut handling:
    negatives -> 0, then any pixel whose largest channel exceeds 1 is divided
    by that maximum (hue kept, no per-channel clipping)."""
    rgb = cv2.transform(yiq, YIQ_TO_RGB.astype(np.float32))
    np.maximum(rgb, 0.0, out=rgb)
    peak = rgb.max(axis=2)
    over = peak > 1.0
    if over.any():
        rgb[over] /= peak[over][:, None]
    return rgb


def grey8(image: np.ndarray) -> np.ndarray:
    """The metrics' grey image: Y of YIQ rounded to 0-255 (uint8, HxW).

    Accepts any supported dtype; alpha is ignored.
    """
    from .. import kernels as K

    check_image(image)
    colour, _ = split_alpha(image)
    if colour.ndim == 3 and colour.shape[2] == 1:
        colour = colour[..., 0]
    scale = 255.0 / SCALE.get(colour.dtype, 1.0)
    if colour.ndim == 2:
        if colour.dtype == np.uint8:
            return colour.copy()
        out = np.empty(colour.shape, np.uint8)
        K.levels8_plane(np.ascontiguousarray(colour, dtype=np.float32), np.float32(scale), out)
        return out
    out = np.empty(colour.shape[:2], np.uint8)
    if colour.dtype == np.uint8:
        K.grey_plane8(np.ascontiguousarray(colour), out)
    else:
        K.grey_plane(np.ascontiguousarray(colour), scale, out)
    return out
