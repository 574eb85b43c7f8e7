"""Ground control inside the bundle adjustment, as survey software does it
(OpenSfM's ``bundle_use_gcp``, which OpenDroneMap runs).

Each control target becomes a 3D point of the model with its image
observations, so the adjustment sees its reprojection error in pixels like
any tie point, and a prior ties it to its surveyed coordinates with a
standard deviation per axis (OpenSfM's defaults: 1 cm horizontal, 10 cm
vertical).  Cameras, intrinsics (focal length and distortion) and tie
points move together, so the bend that a self-calibrated camera leaves in
a nadir block (doming) is pulled out where a similarity could only average
it.  Check targets never enter.

pycolmap 4.2 has no call for this; its Ceres bundle adjuster exposes the
problem (``create_default_ceres_bundle_adjuster(...).problem``, a pyceres
``Problem`` when pyceres is installed from PyPI as pycolmap is), and the
prior is pycolmap's ``Point3DAlignmentCost`` with an identity similarity
held constant: residual ``Sigma^{-1/2} (X - X_surveyed)``.  The targets are
added to a copy of the model, and only cameras, poses and tie points are
copied back, so the model keeps its keypoint numbering.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap
import pycolmap.cost_functions as costs
import pyceres  # noqa: F401  (makes the adjuster's problem a pyceres.Problem)

#: the identity of pycolmap's Sim3d parameters: quaternion (x, y, z, w), translation, log scale
_IDENTITY_SIM3 = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0)


@dataclass
class ControlTarget:
    name: str
    surveyed: np.ndarray  # in the model's (georeferenced) frame
    start: np.ndarray  # its triangulated position there, where the adjustment starts
    views: list[tuple[str, float, float]]  # (image name, pixel x, pixel y)


#: the standard deviation that stands for "no prior" on a height (file units): a weight of a millionth
FREE = 1e6


def copy_into(rec: pycolmap.Reconstruction, work: pycolmap.Reconstruction) -> None:
    """The cameras, poses and points of ``work`` (an adjusted copy) into ``rec``."""
    for cid, cam in rec.cameras.items():
        cam.params = work.camera(cid).params
    for fid, frame in rec.frames.items():
        if frame.has_pose:
            frame.rig_from_world = work.frame(fid).rig_from_world
    for pid, p in rec.points3D.items():
        p.xyz = work.point3D(pid).xyz
    rec.update_point_3d_errors()


def adjust(rec: pycolmap.Reconstruction, targets: list[ControlTarget], std_xy: float = 0.01,
           std_z: float | None = 0.1, refine_intrinsics: bool = True, threads: int = 1) -> dict:
    """Adjust ``rec`` (already near the control frame, e.g. after the
    similarity fit) in place with the ``targets`` as control; returns what
    the solver did.  ``std_z=None`` leaves the targets' heights to the
    images (for control whose Z means nothing)."""
    if not (std_xy > 0 and (std_z is None or std_z > 0)):
        raise ValueError("the control standard deviations must be positive")
    work = pycolmap.Reconstruction(rec)
    cov = np.diag([std_xy ** 2, std_xy ** 2, (FREE if std_z is None else std_z) ** 2])
    ids = []
    for t in targets:
        track = pycolmap.Track()
        for name, x, y in t.views:
            im = work.find_image_with_name(name)
            track.add_element(im.image_id, im.num_points2D())
            im.points2D.append(pycolmap.Point2D(np.array([x, y], float)))
        ids.append(work.add_point3D(np.asarray(t.start, float), track))
    config = pycolmap.BundleAdjustmentConfig()
    for i in sorted(work.reg_image_ids()):
        config.add_image(i)
    if not refine_intrinsics:
        for c in work.cameras:
            config.set_constant_cam_intrinsics(c)
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.refine_focal_length = options.refine_extra_params = refine_intrinsics
    solver = options.ceres.solver_options
    solver.num_threads = threads
    # Ceres's own stopping rules (COLMAP turns them off and always runs its 100 iterations)
    solver.function_tolerance, solver.parameter_tolerance = 1e-6, 1e-8
    ba = pycolmap.create_default_ceres_bundle_adjuster(options, config, work)
    problem = ba.problem
    sims = []  # the parameter blocks must outlive the solve
    for t, pid in zip(targets, ids):
        sims.append(np.array(_IDENTITY_SIM3))
        problem.add_residual_block(costs.Point3DAlignmentCost(cov, np.asarray(t.surveyed, float)), None,
                                   [work.point3D(pid).xyz, sims[-1]])
        problem.set_parameter_block_constant(sims[-1])
    summary = ba.solve().ceres_summary
    copy_into(rec, work)
    return {"iterations": int(summary.num_successful_steps + summary.num_unsuccessful_steps),
            "initial_cost": float(summary.initial_cost), "final_cost": float(summary.final_cost),
            "termination": summary.termination_type.name, "targets": [t.name for t in targets],
            "std_xy": std_xy, "std_z": std_z}
