"""Tiepoint: enhance dark, hazy or low-contrast survey images for
Structure-from-Motion, and measure whether it helped."""

# Python's zlib must be loaded before pycolmap: with pycolmap 4.2.1 loaded first,
# zlib.compressobj().flush() aborts the process ("double free") through the zlib
# that pycolmap's extension carries.  Every Tiepoint module imports this package first.
import zlib as _zlib  # noqa: F401  (the import order is the point)

from .methods import enhance, methods
from .metrics import metrics

__version__ = "0.1.0"
__all__ = ["__version__", "enhance", "methods", "metrics"]
