"""The predict verb (mgmodel.predict) on a short run over tiny synthetic 64² shards."""

import json

import cv2
import pytest

from metagrasp.cli import main
from mgdata.zarr import ZarrShard

from runs import SIZE, one_line

pytestmark = pytest.mark.usefixtures("one_thread")


# ---------------------------------------------------------------- predict verb

@pytest.fixture(scope="module")
def image(shards, tmp_path_factory):
    ep = ZarrShard(shards[1]).episode(3)
    path = tmp_path_factory.mktemp("img") / "scene.png"
    cv2.imwrite(str(path), cv2.cvtColor(ep.pre_rgb, cv2.COLOR_RGB2BGR))
    return path


def test_predict_writes_the_maps_and_prints_the_grasp(run, image, tmp_path, capsys):
    capsys.readouterr()
    out = tmp_path / "maps.png"
    assert main(["predict", str(image), "--checkpoint", str(run / "best.pt"), "--out", str(out), "--json"]) == 0
    g = json.loads(capsys.readouterr().out)
    assert 0 <= g["u"] < SIZE and 0 <= g["v"] < SIZE and 0 <= g["angle_index"] < 16 and 0 < g["score"] <= 1
    assert g["angle_deg"] == pytest.approx(22.5 * g["angle_index"])
    pic = cv2.imread(str(out))
    assert pic is not None and pic.shape[1] > 2 * pic.shape[0] * 0.8  # input and maps side by side
    grid = tmp_path / "grid.png"
    assert main(["predict", str(image), "--checkpoint", str(run / "last.pt"), "--out", str(grid), "--grid"]) == 0
    assert capsys.readouterr().out.startswith("u ")
    assert cv2.imread(str(grid)).shape[:2] == (4 * (SIZE + 4), 4 * (SIZE + 4))


def test_predict_resizes_only_when_asked_and_maps_the_grasp_back(run, image, tmp_path, capsys):
    big = tmp_path / "big.png"
    cv2.imwrite(str(big), cv2.resize(cv2.imread(str(image)), (2 * SIZE, 2 * SIZE), interpolation=cv2.INTER_NEAREST))
    ckpt, out = str(run / "last.pt"), str(tmp_path / "m.png")
    capsys.readouterr()
    assert main(["predict", str(big), "--checkpoint", ckpt, "--out", out]) == 2
    assert "image is 128x128, the network was trained on 64x64 images" in one_line(capsys)
    assert main(["predict", str(image), "--checkpoint", ckpt, "--out", out, "--json"]) == 0
    small = json.loads(capsys.readouterr().out)
    assert main(["predict", str(big), "--checkpoint", ckpt, "--out", out, "--json", "--size-mismatch", "resize",
                 "--force"]) == 0
    resized = json.loads(capsys.readouterr().out)
    assert resized["resized"] and resized["angle_index"] == small["angle_index"]
    assert abs(resized["u"] - (2 * small["u"] + 0.5)) <= 1 and abs(resized["v"] - (2 * small["v"] + 0.5)) <= 1



@pytest.mark.parametrize("case", ["missing", "not-image", "folder", "bad-ckpt", "ckpt-folder", "bad-out"])
def test_bad_predict_input_isone_line(case, run, image, tmp_path, capsys):
    junk = tmp_path / "junk.png"
    junk.write_text("not an image")
    img, ckpt, out = str(image), str(run / "last.pt"), str(tmp_path / "o.png")
    img, ckpt, out = {"missing": (str(tmp_path / "nope.png"), ckpt, out), "not-image": (str(junk), ckpt, out),
                      "folder": (str(tmp_path), ckpt, out), "bad-ckpt": (img, str(junk), out),
                      "ckpt-folder": (img, str(run), out), "bad-out": (img, ckpt, str(tmp_path / "x" / "o.png"))}[case]
    capsys.readouterr()
    assert main(["predict", img, "--checkpoint", ckpt, "--out", out]) == 2
    assert {"missing": "no such image", "not-image": "not a readable image", "folder": "is a folder",
            "bad-ckpt": "not a checkpoint", "ckpt-folder": "is a folder",
            "bad-out": "does not exist"}[case] in one_line(capsys)
