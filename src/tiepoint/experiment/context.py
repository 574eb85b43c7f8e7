"""What the stages of one experiment share: the images and their names,
the workspace, the options, the ground control or the GPS of the images
(read once), and the log.  A :class:`StageContext` is what every stage
function takes (:mod:`tiepoint.experiment.stages`), not the experiment
itself, and it pickles, so the same stages run in this process, in a pool
of processes or as tasks on a Dask cluster.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import pycolmap

from ..geo.service import Control, GeoOptions
from ..io.images import RAW_SUFFIXES, list_images
from ..sfm import reconstruct as R
from ..text import printable
from .options import ExperimentError, ExperimentOptions, VariantSpec
from .workspace import Workspace


def log(msg: str) -> None:
    """The experiment's log: one line on stderr, whatever the names in it
    hold (a newline or a terminal escape in a file name is written as an
    escape, :func:`~tiepoint.text.printable`)."""
    print(printable(msg), file=sys.stderr, flush=True)


def refuse_raw(folder: Path, names: list[str]) -> None:
    raw = [n for n in names if Path(n).suffix.lower() in RAW_SUFFIXES]
    if raw:
        raise ExperimentError(
            f"{folder}: {len(raw)} camera RAW file(s) ({raw[0]} ...), which COLMAP cannot read; "
            f"develop them to 16-bit TIFF first (tiepoint enhance {folder} TIFF_DIR --method \"gamma g=1\") "
            f"and compare the TIFFs")


def refuse_sizes(images: Path, names: list[str]) -> None:
    """One camera for all images needs one size: COLMAP leaves the others
    out of the database (it held "2 of the 8 images", and said nothing
    more).  Refused before any work, naming the sizes and the option."""
    from ..io.images import image_sizes

    sizes = image_sizes(images, names)
    if len(sizes) > 1:
        said = ", ".join(f"{w}x{h}: {len(ns)} ({ns[0]}{' ...' if len(ns) > 1 else ''})"
                         for (w, h), ns in sorted(sizes.items(), key=lambda kv: -len(kv[1])))
        raise ExperimentError(f"{images}: images of {len(sizes)} sizes ({said}); one camera for all (the default) "
                              "takes images of one size: pass --camera-per-image, or compare each size apart")


def refuse_overlap(images: Path, workspace: Path) -> None:
    """The workspace may not lie inside the images folder (a second run
    would read its own enhanced images as inputs), nor the images inside
    the workspace."""
    i, w = images.resolve(), workspace.resolve()
    if w == i or i in w.parents:
        raise ExperimentError(f"{workspace}: refusing a workspace inside the images folder {images} "
                              "(its enhanced images would be read as inputs); choose a folder beside it")
    if w in i.parents:
        raise ExperimentError(f"{images}: the images folder is inside the workspace {workspace}; "
                              "choose a workspace elsewhere")


@dataclass
class StageContext:
    """The images (``names`` relative to ``images``), the workspace and the
    options of one experiment, and what georeferencing needs
    (:class:`~tiepoint.geo.service.Control`: the ground control and its
    split, or the images' EXIF GPS).  ``inside`` is the folder whose lock
    the run holds (the workspace, or the one around it for ``tune``'s
    sample)."""

    images: Path
    ws: Workspace
    opts: ExperimentOptions
    names: list[str]
    control: Control = field(default_factory=Control)
    log: Callable[[str], None] = log
    inside: Path | None = None
    _reference: pycolmap.Reconstruction | None = field(default=None, repr=False)

    @classmethod
    def open(cls, images: str | Path, workspace: str | Path, opts: ExperimentOptions,
             log: Callable[[str], None] = log, inside: Path | None = None) -> "StageContext":
        """The context of an experiment on ``images`` in ``workspace``,
        checked: a folder of at least two images that COLMAP can read, a
        workspace beside it, a readable ground control file."""
        images, ws = Path(images), Workspace(workspace)
        if not images.is_dir():
            raise ExperimentError(f"{images}: not a folder of images")
        refuse_overlap(images, ws.root)
        names = [str(p.relative_to(images)) for p in list_images(images)]
        if opts.names is not None:
            unknown = sorted(set(opts.names) - set(names))
            if unknown:
                raise ExperimentError(f"{images}: has no image {unknown[0]}")
            names = sorted(opts.names)
        refuse_raw(images, names)
        if opts.reference_images and Path(opts.reference_images).is_dir():
            refuse_raw(opts.reference_images, [p.name for p in list_images(opts.reference_images)])
        if len(names) < 2:
            raise ExperimentError(f"{images}: needs at least two images, found {len(names)}")
        if opts.sfm.single_camera:
            refuse_sizes(images, names)
        if opts.reference_model and not Path(opts.reference_model).is_dir():
            raise ExperimentError(f"{opts.reference_model}: not a COLMAP model folder")
        try:
            control = Control.load(opts.gcp, opts.check, opts.check_auto, opts.sfm.seed, images, names)
        except ValueError as e:
            raise ExperimentError(str(e)) from None
        ctx = cls(images, ws, opts, names, control, log, ws.root if inside is None else inside)
        for w in control.gps_warnings:  # an image whose GPS cannot be used is said, once, not skipped unsaid
            log(f"  warning: {w}")
        return ctx

    def __getstate__(self) -> dict[str, Any]:
        """What a worker process gets: not the reference model (read there
        when first needed), and the default log (a caller's function may
        not pickle)."""
        return {**self.__dict__, "_reference": None, "log": log}

    @property
    def reference(self) -> pycolmap.Reconstruction | None:
        """The reference model for pose errors (read when first needed)."""
        if self._reference is None and self.opts.reference_model:
            try:
                self._reference = R.read_model(Path(self.opts.reference_model))
            except Exception as e:
                raise ExperimentError(f"{self.opts.reference_model}: not a COLMAP model ({e})") from None
        return self._reference

    def image_dir(self, spec: VariantSpec) -> Path:
        """The images the variant reconstructs."""
        return self.ws.variant(spec.name).images if spec.kind == "enhanced" else spec.source

    def names_of(self, spec: VariantSpec) -> list[str]:
        if spec.kind != "reference" or self.opts.names is not None:
            return self.names
        return [str(p.relative_to(spec.source)) for p in list_images(spec.source)]

    def camera_images(self, spec: VariantSpec) -> Path:
        """The camera's own images of the variant (their EXIF, their colours)."""
        return spec.source if spec.kind == "reference" else self.images

    @property
    def features(self) -> Path:
        """Where OpenCV's detections of the images, and the reads of
        ``tune``'s sample images, are kept for every variant and run of the
        workspace (the one around a tune's sample); refused where it is a
        symbolic link (:attr:`Workspace.features`)."""
        return (self.ws if self.inside is None else Workspace(self.inside)).features

    def sfm(self, spec: VariantSpec) -> R.SfmOptions:
        return replace(self.opts.sfm, peak_threshold=spec.peak_threshold, **spec.detector)

    def seeds(self) -> list[int]:
        return [self.opts.sfm.seed + i for i in range(self.opts.repeats)]

    def registered(self, models: list[pycolmap.Reconstruction]) -> int:
        """The images the models register as this experiment counts them:
        the largest model's, or per patch of ``tune``'s sample
        (:func:`~tiepoint.sfm.reconstruct.patch_registration`)."""
        if self.opts.patches:
            return len(R.patch_registration(models, self.opts.patches)[0])
        return models[0].num_reg_images() if models else 0

    def geo_options(self) -> GeoOptions:
        o = self.opts
        return GeoOptions(max_error=o.geo_max_error, mode=o.gcp_mode, std_xy=o.gcp_std_xy, std_z=o.gcp_std_z,
                          crs=o.crs)

    @property
    def georeferenced(self) -> bool:
        """Whether the variants are georeferenced: to control points, or
        else to the EXIF GPS of the images."""
        return self.opts.georeference and (self.control.gcp is not None or bool(self.control.fixes))
