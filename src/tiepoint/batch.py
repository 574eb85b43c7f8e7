"""Folder runs: map every image of an input file or folder to an output,
mirroring sub-folders, one clear line per failed file, originals untouched.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .io.images import ImageError, list_images, read_image, write_like


@dataclass
class BatchResult:
    done: list[Path] = field(default_factory=list)
    failed: list[tuple[Path, str]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failed


def plan(src: Path, dst: Path) -> list[tuple[Path, Path]]:
    """Pairs ``(input, output)``.  A file maps to a file (or into a folder);
    a folder maps to a mirrored folder.  Refuses to write over an input or
    into the input folder."""
    src, dst = Path(src), Path(dst)
    if not src.exists():
        raise FileNotFoundError(f"{src}: no such file or folder")
    if src.is_file():
        out = dst / src.name if dst.is_dir() else dst
        if out.resolve() == src.resolve():
            raise ValueError(f"{out}: refusing to overwrite the original")
        return [(src, out)]
    s, d = src.resolve(), dst.resolve()
    if d == s or s in d.parents:
        raise ValueError(f"{dst}: refusing to write inside the input folder {src}")
    return [(p, dst / p.relative_to(src)) for p in list_images(src)]


def map_images(pairs: list[tuple[Path, Path]], func: Callable[[np.ndarray], np.ndarray],
               jpeg_quality: int = 95, log=None) -> BatchResult:
    """Apply ``func`` to every image and write it like its original.  A file
    that fails is reported on one line and the rest go on."""
    result = BatchResult()
    for src, dst in pairs:
        try:
            image = read_image(src)
            write_like(dst, image, func(image.pixels), jpeg_quality)
            result.done.append(dst)
        except (ImageError, ValueError, OSError) as e:
            msg = str(e) if str(src) in str(e) else f"{src}: {e}"
            result.failed.append((src, msg))
            print(f"error: {msg}", file=log or sys.stderr)
    return result


def same_names(a: Path, b: Path) -> list[tuple[Path, Path]]:
    """Pairs of files with the same relative path in folders ``a`` and ``b``
    (or the two files themselves)."""
    if a.is_file():
        return [(a, b)]
    rel = {p.relative_to(a) for p in list_images(a)}
    return [(a / r, b / r) for r in sorted(rel) if (b / r).exists()]


__all__ = ["BatchResult", "map_images", "plan", "same_names"]
