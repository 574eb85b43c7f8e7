"""Pose errors against a reference model, on models built by hand (no COLMAP run)."""

import math

import numpy as np
import pycolmap
import pytest

from tiepoint.sfm.reconstruct import pose_errors


def _rot(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    t = math.radians(deg)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(t) * k + (1 - math.cos(t)) * k @ k


def _model(centres, rotations):
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=100, height=100, params=[100, 50, 50])
    cam.camera_id = 1
    rec.add_camera_with_trivial_rig(cam)
    for i, (c, r) in enumerate(zip(centres, rotations), start=1):
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"{i}.jpg", camera_id=1, image_id=i),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(r), -r @ c))
    return rec


@pytest.mark.parametrize("line", [False, True])
def test_pose_errors_zero_for_a_similar_copy(line):
    rng = np.random.default_rng(0)
    n = 8
    centres = np.c_[np.arange(n) * 1.0, np.zeros(n), np.zeros(n)] if line else rng.normal(size=(n, 3)) * 3
    rots = [_rot(rng.normal(size=3), rng.uniform(0, 40)) for _ in range(n)]
    ref = _model(centres, rots)
    # the same cameras in another world frame: X' = s R X + t
    s, r_w, t = 2.5, _rot([0.3, 1, 0.2], 70), np.array([4.0, -2.0, 9.0])
    moved = [s * r_w @ c + t for c in centres]
    moved_rots = [r @ r_w.T for r in rots]
    e = pose_errors(_model(moved, moved_rots), ref)
    assert e["images"] == n
    assert e["position_median"] < 1e-6
    # with every centre on one line the rotation about that line is not fixed by the
    # centres; orientations fix it (centre-only alignment gave tens of degrees here)
    assert e["rotation_max_deg"] < 1e-4


def test_pose_errors_measure_a_known_rotation_error():
    rng = np.random.default_rng(1)
    centres = rng.normal(size=(6, 3)) * 3
    rots = [_rot(rng.normal(size=3), 20) for _ in range(6)]
    bad = list(rots)
    bad[2] = _rot([0, 0, 1], 2.0) @ rots[2]  # one camera turned by 2 degrees
    e = pose_errors(_model(centres, bad), _model(centres, rots))
    assert e["rotation_max_deg"] == pytest.approx(2.0, abs=0.4)
    assert e["rotation_median_deg"] < 0.5


def test_zlib_survives_pycolmap(tmp_path):
    """Regression: with pycolmap 4.2.1 imported before zlib, compressing
    (np.savez_compressed, gzip) aborted the process."""
    import subprocess
    import sys

    code = ("import tiepoint.sfm.reconstruct, zlib, io, numpy as np; b = io.BytesIO(); "
            "np.savez_compressed(b, a=np.arange(10000.0)); c = zlib.compressobj(); "
            "print(len(c.compress(b'y' * 100000) + c.flush()))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-500:]
