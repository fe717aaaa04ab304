"""``metagrasp recipe`` at tiny scale, end to end: collect (single objects and piles), train, an
on-policy round, export with provenance, ship."""

import json
from pathlib import Path

import pytest
import torch

from helpers import REPO, cli, run_python
from mgmodel.checkpoint import load_model
from mgmodel.pretrained import REQUIRED_PROVENANCE, provenance, resolve_checkpoint


@pytest.mark.slow  # ≈ 35 s of CPU: a collection, a training, a fine-tune and an export through the real verbs
@pytest.mark.sim
def test_tiny_recipe_collects_trains_and_exports_a_network_with_its_provenance(tmp_path, monkeypatch):
    out = tmp_path / "r"
    proc = cli("recipe", "--scale", "tiny", "--out", str(out), "--objects", "train", "--workers", "1",
               "--input", "rgbd", check=0)
    assert "recipe finished" in proc.stdout
    weights = out / "metagrasp.pt"
    prov = provenance(weights)
    assert all(prov.get(k) not in (None, "") for k in REQUIRED_PROVENANCE), prov
    assert prov["command"].startswith("metagrasp recipe --scale tiny --objects train --samples 64 "
                                      "--pile-samples 16 --steps 4")
    assert prov["samples"] == 64 and prov["data_seed"] == 0
    assert prov["input"] == "rgbd" and "--input rgbd" in prov["command"]
    assert (prov["pile_samples"], prov["pile_objects"]) == (16, 8)
    piles = json.loads((out / "pile" / "collect.json").read_text())["config"]
    assert (piles["samples"], piles["pile"], piles["seed"]) == (16, 8, 2)
    first_run = torch.load(out / "run" / "last.pt", weights_only=True)["train_config"]
    assert first_run["split"] == "target"  # piles chain every object into one scene group
    assert first_run["input"] == "rgbd"
    assert {Path(p).parent.name for p in first_run["data"]} == {"data", "pile"}
    assert "--rounds 1" in prov["command"] and prov["on_policy_rounds"] == 1
    assert prov["checkpoint"].startswith("tuned-1/")  # the fine-tuned network is the one exported
    on_policy = json.loads((out / "on-policy-1" / "collect.json").read_text())["config"]
    first = out / "run" / ("best.pt" if (out / "run" / "best.pt").exists() else "last.pt")
    assert (on_policy["policy"], on_policy["checkpoint"], on_policy["seed"]) == ("network", str(first.resolve()), 3)
    tuned = torch.load(out / "tuned-1" / "last.pt", weights_only=True)
    assert tuned["train_config"]["init"] == str(first.resolve()) and tuned["step"] == 2
    assert tuned["train_config"]["input"] == "rgbd"  # the round collected and fine-tuned on colour and depth
    assert sorted(Path(p).resolve() for p in tuned["train_config"]["data"]) == sorted(
        p.resolve() for d in ("data", "pile", "on-policy-1") for p in (out / d).glob("shard-*.zarr"))
    shipped = tmp_path / "shipped.pt"
    run_python(REPO / "tools" / "ship_pretrained.py", weights, "--dest", shipped, check=0)
    monkeypatch.setenv("METAGRASP_PRETRAINED", str(shipped))
    assert provenance()["command"] == prov["command"]
    model, ckpt = load_model(resolve_checkpoint("pretrained"))
    assert ckpt["step"] == 2  # the fine-tuning's steps
    again = cli("recipe", "--scale", "tiny", "--out", str(out), "--objects", "train", "--workers", "1",
                "--input", "rgbd", check=0)
    assert "--resume" in again.stderr  # a second run continues, it does not start over
    recorded = (out / "config.json").read_text()
    mixed = cli("recipe", "--scale", "tiny", "--out", str(out), "--ensemble", "2", check=2)
    assert mixed.stderr.strip().count("\n") == 0 and "on-policy round" in mixed.stderr
    assert (out / "config.json").read_text() == recorded  # a refused run records nothing
    cli("recipe", "--scale", "tiny", "--out", str(out), "--objects", "train", "--workers", "1", "--rounds", "0",
        "--ensemble", "2", "--input", "rgbd", check=0)
    prov = provenance(weights)
    assert "--ensemble 2" in prov["command"] and prov["ensemble"] == 2
    assert prov["ensemble_checkpoints"][0].startswith("run-1/")
    second = torch.load(out / "run-1" / "last.pt", weights_only=True)["train_config"]
    assert second["seed"] == 1 and second["data"] == first_run["data"]  # same data, the next seed
    model, _ = load_model(weights)
    assert type(model).__name__ == "Ensemble" and len(model.members) == 2
