"""The shipped network: ``--checkpoint pretrained`` with no training, its provenance, and the export."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from helpers import cli, main_code
from mgdata.errors import DataError
from mgmodel.checkpoint import load_checkpoint, load_model
from mgmodel.inputs import INPUT_LAYOUTS
from mgmodel.pretrained import REQUIRED_PROVENANCE, export_weights, pretrained_path, provenance, resolve_checkpoint

pytestmark = pytest.mark.usefixtures("one_thread")


def test_the_shipped_network_loads_and_its_provenance_is_complete():
    path = pretrained_path()
    assert path.is_file() and path.stat().st_size <= 10 * 2**20
    prov = provenance()
    assert all(prov.get(k) not in (None, "") for k in REQUIRED_PROVENANCE), prov
    model, ckpt = load_model(resolve_checkpoint("pretrained"))
    assert ckpt["model_config"].arch == "metagrasp" and "optimizer_state" not in ckpt
    assert (ckpt["data"] or {}).get("image_size"), "predict needs the trained image size"
    x = np.zeros((1, INPUT_LAYOUTS[ckpt["model_config"].input].channels, 64, 64), np.float32)
    import torch

    with torch.no_grad():
        assert model(torch.from_numpy(x)).shape[1] == 3


def test_predict_with_the_pretrained_network_from_a_fresh_process(tmp_path):
    shipped = load_checkpoint(resolve_checkpoint("pretrained"))
    h, w = shipped["data"]["image_size"]
    rgb = np.full((h, w, 3), 128, np.uint8)
    cv2.rectangle(rgb, (w // 2 - 15, h // 2 - 30), (w // 2 + 15, h // 2 + 30), (200, 60, 40), -1)
    image = tmp_path / "scene.png"
    cv2.imwrite(str(image), rgb[..., ::-1])
    depth = np.full((h, w), 0.75, np.float32)  # the table 0.75 m away, the box 6 cm above it
    depth[h // 2 - 30:h // 2 + 31, w // 2 - 15:w // 2 + 16] = 0.69
    np.save(tmp_path / "scene.npy", depth)
    proc = cli("predict", str(image), "--checkpoint", "pretrained", "--out", str(tmp_path / "maps.png"), "--json",
               *(["--depth", str(tmp_path / "scene.npy")] if shipped["model_config"].input != "rgb" else []), check=0)
    g = json.loads(proc.stdout)
    assert 0 <= g["u"] < w and 0 <= g["v"] < h and 0 <= g["angle_index"] < 16
    assert cv2.imread(str(tmp_path / "maps.png")) is not None


def test_export_keeps_what_inference_needs_and_refuses_missing_provenance(run, tmp_path, monkeypatch):
    full = {"command": "metagrasp train ...", "data_seed": 3, "commit": "abc1234", "software_version": "0.1.0",
            "created": "2026-12-15"}
    with pytest.raises(DataError, match="provenance lacks commit"):
        export_weights(run / "last.pt", tmp_path / "x.pt", {**full, "commit": ""})
    dest = export_weights(run / "last.pt", tmp_path / "w.pt", full)
    assert dest.stat().st_size < (run / "last.pt").stat().st_size
    monkeypatch.setenv("METAGRASP_PRETRAINED", str(dest))
    assert provenance() == full
    a, _ = load_model(run / "last.pt")
    b, _ = load_model(resolve_checkpoint("pretrained"))
    assert all((pa == pb).all() for pa, pb in zip(a.state_dict().values(), b.state_dict().values()))
    with pytest.raises(DataError, match="a training checkpoint"):
        provenance(run / "last.pt")
    monkeypatch.setenv("METAGRASP_PRETRAINED", str(tmp_path / "missing.pt"))
    with pytest.raises(DataError, match="ships no metagrasp network"):
        resolve_checkpoint("pretrained")


def test_an_exported_ensemble_predicts_its_members_mean_softmax(run, tmp_path):
    import torch

    from mgmodel.nets import Ensemble

    full = {"command": "metagrasp recipe --ensemble 2", "data_seed": 0, "commit": "abc1234",
            "software_version": "0.1.0", "created": "2026-12-24"}
    dest = export_weights(run / "last.pt", tmp_path / "ensemble.pt", full, members=[run / "best.pt"])
    model, ckpt = load_model(dest)
    assert isinstance(model, Ensemble) and len(model.members) == 2 and ckpt["format_version"] == "1.1"
    a, _ = load_model(run / "last.pt")
    b, _ = load_model(run / "best.pt")
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        mean = (torch.softmax(a(x), 1) + torch.softmax(b(x), 1)) / 2
        assert not torch.allclose(torch.softmax(a(x), 1), mean, atol=1e-4), "the members must differ"
        assert torch.allclose(torch.softmax(model(x), 1), mean, atol=1e-5)
    # model_state stays the first member: a 1.0 reader loads one working network
    assert all((p == q).all() for p, q in zip(a.state_dict().values(), ckpt["model_state"].values()))
    raw = torch.load(run / "best.pt", weights_only=True)
    raw["model_config"]["class_scale"] = [1.0, 1.0, 0.0]
    torch.save(raw, tmp_path / "other.pt")
    with pytest.raises(DataError, match="another model config"):
        export_weights(run / "last.pt", tmp_path / "x.pt", full, members=[tmp_path / "other.pt"])
    assert not (tmp_path / "x.pt").exists()


def test_pretrained_names_each_archs_shipped_file_and_a_missing_one_in_one_line(tmp_path, monkeypatch, capsys):
    from mgmodel.pretrained import SHIPPED

    assert resolve_checkpoint("pretrained") == pretrained_path("metagrasp")
    assert pretrained_path("mag-bg").name == SHIPPED["mag-bg"] == "mag-bg.pt"
    assert resolve_checkpoint(tmp_path / "x.pt", arch="mag-bg") == tmp_path / "x.pt"  # a path is itself
    with pytest.raises(DataError, match="no network of arch 'mag'"):
        pretrained_path("mag")
    # an installation without the mag-bg file: the shipped table names one that is not there
    monkeypatch.setitem(SHIPPED, "mag-bg", "not-shipped-mag-bg.pt")
    assert not pretrained_path("mag-bg").exists()
    argv = ["evaluate", "--policy", "mag", "--checkpoint", "mag=pretrained", "--objects", "blocks", "--out",
            str(tmp_path / "eval")]
    assert main_code(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--checkpoint pretrained: this installation ships no mag-bg network" in err, err
    assert "not-shipped-mag-bg.pt is missing" in err and not (tmp_path / "eval").exists()
