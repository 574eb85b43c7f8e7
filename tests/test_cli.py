import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

import tiepoint
from tiepoint.cli import main
from tiepoint.io.images import read_image


@pytest.fixture
def folder(tmp_path, natural):
    d = tmp_path / "in"
    (d / "sub dir").mkdir(parents=True)
    Image.fromarray(natural // 3).save(d / "a.jpg", quality=95)
    Image.fromarray(natural // 2).save(d / "sub dir" / "b ü.png")
    (d / "broken.jpg").write_bytes(b"\xff\xd8 not really")
    return d


def test_enhance_folder_mirrors_and_reports_failures(tmp_path, folder, capsys):
    before = {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()}
    out = tmp_path / "out"
    rc = main(["enhance", str(folder), str(out), "--method", "clahe", "--param", "clip=3"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "broken.jpg" in err and "2 written, 0 up to date, 1 failed" in err
    assert (out / "a.jpg").exists() and (out / "sub dir" / "b ü.png").exists()
    assert read_image(out / "a.jpg").pixels.shape == read_image(folder / "a.jpg").pixels.shape
    assert {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()} == before  # originals untouched


def test_enhance_refuses_to_write_into_input(folder, capsys):
    assert main(["enhance", str(folder), str(folder / "out")]) == 2
    assert "refusing" in capsys.readouterr().err
    assert main(["enhance", str(folder / "a.jpg"), str(folder / "a.jpg")]) == 2


def test_enhance_bad_method(folder, tmp_path, capsys):
    assert main(["enhance", str(folder), str(tmp_path / "o"), "--method", "sharpen"]) == 2
    assert "unknown step or method" in capsys.readouterr().err


def test_metrics_json_single_and_identical(folder, capsys):
    a = str(folder / "a.jpg")
    assert main(["metrics", a, "--json"]) == 0
    one = json.loads(capsys.readouterr().out)
    assert set(one) == {"original"}
    assert main(["metrics", a, a, "--json"]) == 0
    two = json.loads(capsys.readouterr().out)
    assert two["psnr"] == "inf" and two["mse"] == 0 and two["cef"] == 1
    for side in ("original", "enhanced"):
        assert {"entropy", "sd", "fuzziness", "colorfulness", "edge_count", "edge_density"} <= set(two[side])


def test_metrics_folders_csv(tmp_path, folder, capsys):
    out = tmp_path / "out"
    main(["enhance", str(folder), str(out), "--method", "he"])
    capsys.readouterr()
    assert main(["metrics", str(folder), str(out), "--csv"]) == 1  # broken.jpg was not enhanced: no partner
    captured = capsys.readouterr()
    lines = captured.out.strip().splitlines()
    assert lines[0].startswith("image,original.entropy")
    assert len(lines) == 3  # header + the two readable pairs
    assert f"tiepoint: {folder / 'broken.jpg'}: no image of the same name in {out}" in captured.err.splitlines()


def test_degrade_is_seeded_per_file(tmp_path, folder):
    a, b = tmp_path / "d1", tmp_path / "d2"
    shutil.rmtree(folder / "sub dir")
    (folder / "broken.jpg").unlink()
    assert main(["degrade", str(folder), str(a), "--kind", "lowlight", "--param", "gamma=3", "--seed", "5"]) == 0
    assert main(["degrade", str(folder), str(b), "--kind", "lowlight", "--param", "gamma=3", "--seed", "5"]) == 0
    assert (a / "a.jpg").read_bytes() == (b / "a.jpg").read_bytes()
    assert read_image(a / "a.jpg").pixels.mean() < read_image(folder / "a.jpg").pixels.mean()
    assert main(["degrade", str(folder), str(a), "--kind", "contrast", "--param", "nope=1"]) == 2


def test_methods_json(capsys):
    assert main(["methods", "--json"]) == 0
    reg = json.loads(capsys.readouterr().out)
    assert {"he", "clahe", "amce", "proposed"} <= {m["name"] for m in reg}


@pytest.mark.parametrize("cmd", ["enhance", "frames", "metrics", "degrade", "methods", "compare", "georeference", "report", "demo"])
def test_help_has_examples(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    assert e.value.code == 0
    assert "examples:" in capsys.readouterr().out


def _run(argv, capsys):
    """Exit status and stderr lines of a command line (argparse's own exits included)."""
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code
    return rc, capsys.readouterr().err.splitlines()


def _one_error_line(err):
    """Exactly one ``tiepoint: ...`` line, last; anything before it is argparse's usage block."""
    assert err and err[-1].startswith("tiepoint: ")
    assert sum(line.startswith("tiepoint:") for line in err) == 1
    assert all(line.startswith(("usage: ", " ")) for line in err[:-1])
    return err[-1]


@pytest.mark.parametrize("argv,says", [
    (["enhance", "IN", "OUT", "--method", "sharpen"], "unknown step or method 'sharpen'"),
    (["enhance", "IN", "OUT", "--param", "clip"], "--param expects KEY=VALUE"),
    (["enhance", "IN", "OUT", "--param", "clip=-2"], "'clip' must be > 0, got -2.0"),
    (["enhance", "IN", "OUT", "--param", "tiles=0"], "'tiles' must be >= 1"),
    (["enhance", "IN/missing.jpg", "OUT"], "no such file"),
    (["enhance", "IN", "OUT", "--quality", "500"], "enhance: argument --quality: must be in [1, 100], got 500"),
    (["enhance", "IN", "OUT", "--jobs", "x"], "argument --jobs/-j: expected an integer, got 'x'"),
    (["metrics", "IN/missing.jpg"], "no such file or folder"),
    (["metrics", "IN/a.jpg", "IN"], "give two images or two folders"),
    (["degrade", "IN", "OUT", "--kind", "contrast", "--param", "alpha=2"],
     "contrast: parameter 'alpha' must be in (0, 1]"),
    (["degrade", "IN", "OUT", "--kind", "blur"], "argument --kind: invalid choice: 'blur'"),
    (["frames", "IN/a.jpg", "OUT", "--every", "0"], "argument --every: must be >= 1, got 0"),
    (["frames", "IN/a.jpg", "IN/a.jpg/frames"], "is not a folder"),
    (["compare", "IN", "OUT", "--sweep", "0.002,low"], "expected comma-separated numbers"),
    (["compare", "IN", "OUT", "--pipeline", "sigmoid"], "--pipeline expects NAME=PIPELINE"),
    (["compare", "IN", "OUT", "--methods", "sharpen"], "unknown method 'sharpen'"),
    (["dense", "IN/missing"], "no such folder"),
    (["nonsense"], "argument command: invalid choice"),
    ([], "the following arguments are required: command"),
])
def test_usage_errors_exit_2_with_one_line(argv, says, tmp_path, folder, capsys):
    out = tmp_path / "out"
    argv = [a.replace("IN", str(folder)).replace("OUT", str(out)) for a in argv]
    rc, err = _run(argv, capsys)
    assert rc == 2
    assert says in _one_error_line(err)
    assert not out.exists()  # refused before any work: no output folder, no file touched


def test_param_values_are_checked_once_before_any_file(tmp_path, folder, capsys):
    out = tmp_path / "out"
    rc, err = _run(["enhance", str(folder), str(out), "--method", "clahe", "--param", "clip=-2"], capsys)
    assert rc == 2 and err == ["tiepoint: clahe: parameter 'clip' must be > 0, got -2.0"]
    assert not out.exists()
    rc, err = _run(["enhance", str(folder), str(out), "--method", "autocontrast low=60 high=40"], capsys)
    assert rc == 2 and err == ["tiepoint: autocontrast: needs low < high, got low=60.0 and high=40.0"]


def _subcommands():
    from tiepoint.cli import build_parser

    p = build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    return p, sub.choices


def test_every_command_has_a_description_and_help_shows_every_default():
    p, commands = _subcommands()
    assert set(commands) == {"enhance", "frames", "metrics", "degrade", "methods", "compare", "dense",
                             "georeference", "report", "demo", "tune"}
    checked = 0
    for name, sp in commands.items():
        assert sp.description and len(sp.description) > 40, name
        formatter = sp._get_formatter()
        text = sp.format_help()
        for a in sp._actions:
            if a.default in (None, argparse.SUPPRESS) or a.nargs == 0:
                continue  # no default, or a flag (off unless given)
            help_string = formatter._get_help_string(a)
            assert "%(default" in help_string, (name, a.dest)
            shown = formatter._expand_help(a)
            assert "default" in shown and (str(a.default) in shown or f"{a.default:.5f}" in shown), (name, a.dest)
            assert shown.count("(default") + shown.count("COLMAP's default") == 1, (name, a.dest, shown)  # shown once
            checked += 1
        assert "examples:" in text
    assert checked > 40


def _env():
    env = {k: v for k, v in os.environ.items() if not k.startswith("OPENCV_")}
    env["PYTHONPATH"] = str(Path(tiepoint.__file__).parents[1])
    return env


def test_output_into_a_closed_pipe_is_quiet():
    # the reader is gone before the command writes: BrokenPipeError on the first write
    proc = subprocess.Popen([sys.executable, "-m", "tiepoint", "methods", "--json"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=_env())
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(timeout=60) == 1
    assert err == b""
    # and through a real head
    r = subprocess.run(f"{shlex.quote(sys.executable)} -m tiepoint methods --json | head -1", shell=True,
                       capture_output=True, env=_env(), timeout=60)
    assert r.stdout == b"[\n" and r.stderr == b""


def test_frames_of_a_non_video_is_one_line(tmp_path):
    fake = tmp_path / "clip.mp4"
    fake.write_bytes(b"this is not a video\n" * 50)
    r = subprocess.run([sys.executable, "-m", "tiepoint", "frames", str(fake), str(tmp_path / "frames")],
                       capture_output=True, text=True, env=_env(), timeout=60)
    assert r.returncode == 2
    assert r.stderr.splitlines() == [f"tiepoint: {fake}: cannot be opened as a video"]


def test_metrics_names_unpaired_files_on_both_sides(tmp_path, natural, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    for folder, names in ((a, ["x.png", "y.png"]), (b, ["x.png", "z.png"])):
        folder.mkdir()
        for n in names:
            Image.fromarray(natural).save(folder / n)
    assert main(["metrics", str(a), str(b), "--json"]) == 1
    captured = capsys.readouterr()
    assert [r["image"] for r in json.loads(captured.out)] == ["x.png"]
    assert captured.err.splitlines() == [f"tiepoint: {a / 'y.png'}: no image of the same name in {b}",
                                         f"tiepoint: {b / 'z.png'}: no image of the same name in {a}",
                                         "tiepoint: 2 image(s) without a partner of the same name"]
    (a / "y.png").unlink()
    (b / "z.png").unlink()
    assert main(["metrics", str(a), str(b)]) == 0


def test_metrics_tables_come_from_the_library(folder, capsys):
    from tiepoint.metrics import format_metrics, metrics

    a = folder / "a.jpg"
    assert main(["metrics", str(a), str(a)]) == 0
    text = capsys.readouterr().out
    px = read_image(a).pixels
    assert text == format_metrics(metrics(px, px))
    assert text.splitlines()[0].split() == ["metric", "original", "enhanced"]
    assert "psnr                     inf" in text


def test_degrade_lists_kinds_and_parameters_from_the_registry(capsys):
    from tiepoint.degrade import DEGRADATIONS

    with pytest.raises(SystemExit):
        main(["degrade", "--help"])
    text = capsys.readouterr().out
    for d in DEGRADATIONS.values():
        assert f"  {d.name} " in text
        for p in d.params:
            assert f"{p.name}={p.default:g}  {p.help}" in text


def test_degrade_checks_values_before_any_file(tmp_path, folder, capsys):
    out = tmp_path / "d"
    rc, err = _run(["degrade", str(folder), str(out), "--kind", "lowlight", "--param", "gamma=-1"], capsys)
    assert rc == 2 and err == ["tiepoint: lowlight: parameter 'gamma' must be > 0, got -1.0"]
    assert not out.exists()
    # a photon count past any sensor's (NumPy's Poisson sampler refused it on every file, exit 1)
    for kind, p in (("night", "photons"), ("lowlight", "peak")):
        rc, err = _run(["degrade", str(folder), str(out), "--kind", kind, "--param", f"{p}=1e308"], capsys)
        assert rc == 2 and len(err) == 1 and f"parameter '{p}' must be" in err[0] and "1e+07" in err[0], err
        assert not out.exists()


def test_every_library_error_has_its_exit_status_in_one_place():
    """Issue 28: the commands catch nothing; ``cli.main`` maps what the
    library raises: its own errors say theirs, a bad value is the command
    line's (2), an OSError the work's (1), anything else a bug (None: its
    traceback shows)."""
    from tiepoint.batch import BatchError, MetricsError
    from tiepoint.cli import UsageError, exit_status
    from tiepoint.experiment.options import ExperimentError, WorkFailed
    from tiepoint.experiment.tune import NoAnswer
    from tiepoint.geo.gcp import GcpError
    from tiepoint.geo.georeference import GeoError
    from tiepoint.io.video import VideoError
    from tiepoint.report.schema import ReportError
    from tiepoint.runtime import FolderInUse
    from tiepoint.sfm.dense import DenseError
    from tiepoint.survey.demo import DemoError

    twos = (UsageError, FolderInUse, ValueError, ExperimentError, BatchError, MetricsError, VideoError, ReportError,
            DemoError, GcpError)
    ones = (WorkFailed, NoAnswer, GeoError, DenseError, OSError)
    assert [exit_status(e("x")) for e in twos] == [2] * len(twos)
    assert [exit_status(e("x")) for e in ones] == [1] * len(ones)
    assert exit_status(KeyError("x")) is None and exit_status(TypeError("x")) is None
    assert exit_status(KeyboardInterrupt()) == 130  # Ctrl-C: one line, exit 130, not a traceback
