"""The shipped network: ``--checkpoint pretrained`` with no training, its provenance, and the export."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from helpers import cli
from mgdata.errors import DataError
from mgmodel.checkpoint import load_checkpoint, load_model
from mgmodel.pretrained import REQUIRED_PROVENANCE, export_weights, pretrained_path, provenance

pytestmark = pytest.mark.usefixtures("one_thread")


def test_the_shipped_network_loads_and_its_provenance_is_complete():
    path = pretrained_path()
    assert path.is_file() and path.stat().st_size <= 10 * 2**20
    prov = provenance()
    assert all(prov.get(k) not in (None, "") for k in REQUIRED_PROVENANCE), prov
    model, ckpt = load_model("pretrained")
    assert ckpt["model_config"].arch == "metagrasp" and "optimizer_state" not in ckpt
    assert (ckpt["data"] or {}).get("image_size"), "predict needs the trained image size"
    x = np.zeros((1, 3, 64, 64), np.float32)
    import torch

    with torch.no_grad():
        assert model(torch.from_numpy(x)).shape[1] == 3


def test_predict_with_the_pretrained_network_from_a_fresh_process(tmp_path):
    h, w = load_checkpoint("pretrained")["data"]["image_size"]
    rgb = np.full((h, w, 3), 128, np.uint8)
    cv2.rectangle(rgb, (w // 2 - 15, h // 2 - 30), (w // 2 + 15, h // 2 + 30), (200, 60, 40), -1)
    image = tmp_path / "scene.png"
    cv2.imwrite(str(image), rgb[..., ::-1])
    proc = cli("predict", str(image), "--checkpoint", "pretrained", "--out", str(tmp_path / "maps.png"), "--json",
               check=0)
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
    b, _ = load_model("pretrained")
    assert all((pa == pb).all() for pa, pb in zip(a.state_dict().values(), b.state_dict().values()))
    with pytest.raises(DataError, match="a training checkpoint"):
        provenance(run / "last.pt")
    monkeypatch.setenv("METAGRASP_PRETRAINED", str(tmp_path / "missing.pt"))
    with pytest.raises(DataError, match="ships no network"):
        load_model("pretrained")
