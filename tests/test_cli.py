import json
import shutil

import pytest
from PIL import Image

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
    assert main(["metrics", str(folder), str(out), "--csv"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("image,original.entropy")
    assert len(lines) == 3  # header + the two readable pairs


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
