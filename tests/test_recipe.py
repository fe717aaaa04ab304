"""``metagrasp recipe`` at tiny scale, end to end: collect, train, export with provenance, ship."""

import pytest

from helpers import REPO, cli, run_python
from mgmodel.checkpoint import load_model
from mgmodel.pretrained import REQUIRED_PROVENANCE, provenance


@pytest.mark.sim
def test_tiny_recipe_collects_trains_and_exports_a_network_with_its_provenance(tmp_path, monkeypatch):
    out = tmp_path / "r"
    proc = cli("recipe", "--scale", "tiny", "--out", str(out), "--objects", "train", "--workers", "1", check=0)
    assert "recipe finished" in proc.stdout
    weights = out / "metagrasp.pt"
    prov = provenance(weights)
    assert all(prov.get(k) not in (None, "") for k in REQUIRED_PROVENANCE), prov
    assert prov["command"].startswith("metagrasp recipe --scale tiny --objects train --samples 64 --steps 4")
    assert prov["samples"] == 64 and prov["data_seed"] == 0
    shipped = tmp_path / "shipped.pt"
    run_python(REPO / "tools" / "ship_pretrained.py", weights, "--dest", shipped, check=0)
    monkeypatch.setenv("METAGRASP_PRETRAINED", str(shipped))
    assert provenance()["command"] == prov["command"]
    model, ckpt = load_model("pretrained")
    assert ckpt["step"] == 4
    again = cli("recipe", "--scale", "tiny", "--out", str(out), "--objects", "train", "--workers", "1", check=0)
    assert "--resume" in again.stderr  # a second run continues, it does not start over
