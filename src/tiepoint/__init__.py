"""Tiepoint: enhance dark, hazy or low-contrast survey images for
Structure-from-Motion, and measure whether it helped."""

from .methods import enhance, methods
from .metrics import metrics

__version__ = "0.1.0"
__all__ = ["__version__", "enhance", "methods", "metrics"]
