"""The global mapper's track limit (issue 29): real COLMAP runs on the
built-in survey's database, and the fingerprint that decides a remap."""

from pathlib import Path

import pytest

from tiepoint.sfm import reconstruct as R
from tiepoint.sfm.reconstruct import SfmOptions


def _points(models) -> bytes:
    return (Path(models) / "0" / "points3D.bin").read_bytes()


def test_the_global_mappers_track_limit_reaches_colmap_and_keeps_the_model(experiment, survey, tmp_path):
    """A limit above every image's tracks maps byte for byte what every
    track does; a limit below them maps another model (so the option
    reaches COLMAP) that still registers every image, with every match
    triangulated afterwards, and cameras as close to the true ones."""
    ws, _, _ = experiment
    db = ws / "variants" / "original" / "database.db"
    runs = {}
    for limit in (0, 10**6, 20):
        out = tmp_path / f"t{limit}"
        models = R.mapping(db, survey.dark, out, SfmOptions(global_tracks=limit), 0, "global")
        runs[limit] = (out, models[0], R.pose_errors(models[0], R.read_model(survey.truth)))
    every, huge, few = runs[0], runs[10**6], runs[20]
    assert every[1].num_reg_images() == 12
    assert _points(huge[0]) == _points(every[0])
    assert _points(few[0]) != _points(every[0])
    assert few[1].num_reg_images() == 12
    # retriangulation brings back the points the positioning left out: within a tenth of every track's
    assert few[1].num_points3D() == pytest.approx(every[1].num_points3D(), rel=0.1)
    # the 4 x 3 survey spans about 86 x 27 m; every track gives centimetres, the limit no worse than twice that + 5 cm
    assert few[2]["position_median"] < 2 * every[2]["position_median"] + 0.05
    assert few[2]["rotation_median_deg"] < 2 * every[2]["rotation_median_deg"] + 0.05


def test_a_remap_follows_the_track_limit_only_where_the_global_mapper_runs():
    """The limit is in the mapping's fingerprint for the global mapper only,
    and not at 0 (every track, as before the limit existed), so incremental
    workspaces and global ones mapped with every track stay up to date."""
    default, every, other = SfmOptions(), SfmOptions(global_tracks=0), SfmOptions(global_tracks=300)
    assert default.global_tracks == R.GLOBAL_TRACKS == 1000
    assert default.map_fields("incremental") == every.map_fields("incremental") == other.map_fields("incremental")
    assert "global_tracks" not in every.map_fields("global")
    assert default.map_fields("global")["global_tracks"] == 1000
    assert other.map_fields("global") != default.map_fields("global")
    assert every.map_fields("global") == every.fields("map")


def test_a_workspace_saved_before_the_track_limit_reads_as_mapped_on_every_track():
    """Its global models were mapped on every track: read back with 0, so
    ``dense`` or ``report`` on it does not map it again; saved with a
    limit, the limit is read back."""
    from tiepoint.experiment.options import ExperimentOptions

    saved = ExperimentOptions().todict()
    assert saved["sfm"]["global_tracks"] == 1000
    assert ExperimentOptions.fromdict(saved).sfm.global_tracks == 1000
    del saved["sfm"]["global_tracks"]
    assert ExperimentOptions.fromdict(saved).sfm.global_tracks == 0


def test_a_track_limit_past_colmaps_integers_is_refused_with_its_flag(tmp_path, capsys):
    from tiepoint.cli import main

    with pytest.raises(SystemExit) as e:
        main(["compare", str(tmp_path), str(tmp_path / "ws"), "--global-tracks", str(2**31)])
    assert e.value.code == 2 and "--global-tracks" in capsys.readouterr().err


@pytest.mark.parametrize("bad", [-1, 1.5, "many", 2**31])
def test_a_track_limit_that_is_not_a_count_is_refused(bad):
    with pytest.raises(ValueError, match="global_tracks"):
        SfmOptions(global_tracks=bad)


def test_mapping_while_another_process_holds_the_database_writes_nothing_to_it(experiment, survey, tmp_path):
    """Steps of one variant run at once (its seeds, its track statistics),
    and COLMAP opening a database another process holds fails ("No
    registered database factory succeeded", met in the suite when the pool
    first ran steps at once). With another process holding the database's
    write lock, COLMAP's own open of it fails (so the test reproduces the
    contention), and the mapping, on a copy of its own, maps the model the
    experiment did and leaves the database's bytes as they were (COLMAP's
    open rewrites its header)."""
    import shutil
    import subprocess
    import sys

    import pycolmap

    ws, _, v = experiment
    db = tmp_path / "database.db"
    shutil.copyfile(ws / "variants" / "original" / "database.db", db)
    before = db.read_bytes()
    holder = subprocess.Popen([sys.executable, "-c", "import sqlite3, sys; c = sqlite3.connect(sys.argv[1]); "
                               "c.execute('BEGIN EXCLUSIVE'); print('held', flush=True); sys.stdin.read()", str(db)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(Exception):
            pycolmap.Database.open(db)
        models = R.mapping(db, survey.dark, tmp_path / "sparse", SfmOptions(), 0, "incremental")
    finally:
        holder.communicate("", timeout=30)
    assert models[0].num_reg_images() == v["original"]["registered"]
    assert models[0].num_points3D() == v["original"]["points3D"]
    assert db.read_bytes() == before
