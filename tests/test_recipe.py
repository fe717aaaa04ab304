"""``metagrasp recipe`` at tiny scale, end to end: collect (single objects and piles), train, an
on-policy round, export with provenance, ship."""

import json
from pathlib import Path

import pytest
import torch

from helpers import REPO, cli, run_python
from mgmodel.checkpoint import load_model
from mgmodel.pretrained import REQUIRED_PROVENANCE, provenance, resolve_checkpoint


@pytest.mark.slow  # ≈ 1 min of CPU: two collections, two trainings, a round's collection and two fine-tunes
@pytest.mark.sim
def test_tiny_recipe_collects_trains_and_exports_a_network_with_its_provenance(tmp_path, monkeypatch):
    out = tmp_path / "r"
    args = ("recipe", "--scale", "tiny", "--out", str(out), "--objects", "train", "--workers", "1",
            "--input", "rgbd", "--ensemble", "2")
    proc = cli(*args, check=0)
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
    second = torch.load(out / "run-1" / "last.pt", weights_only=True)["train_config"]
    assert second["seed"] == 1 and second["data"] == first_run["data"]  # same data, the next seed
    assert "--rounds 1 --ensemble 2" in prov["command"] and prov["on_policy_rounds"] == 1
    on_policy = json.loads((out / "on-policy-1" / "collect.json").read_text())["config"]
    picker = out / "picker-1.pt"  # the two networks as one pick the round's grasps, under the own rule
    assert (on_policy["policy"], on_policy["checkpoint"], on_policy["seed"]) == ("network", str(picker.resolve()), 3)
    assert (on_policy["tta"], on_policy["rule"]) == ("flip", "clear")
    assert len(load_model(picker)[0].members) == 2
    best = {m: out / m / ("best.pt" if (out / m / "best.pt").exists() else "last.pt") for m in ("run", "run-1")}
    for k, (tuned_dir, member) in enumerate((("tuned-1", "run"), ("tuned-1-1", "run-1"))):
        tuned = torch.load(out / tuned_dir / "last.pt", weights_only=True)
        assert tuned["train_config"]["init"] == str(best[member].resolve()) and tuned["step"] == 2
        assert tuned["train_config"]["seed"] == k and tuned["train_config"]["input"] == "rgbd"
        assert sorted(Path(p).resolve() for p in tuned["train_config"]["data"]) == sorted(
            p.resolve() for d in ("data", "pile", "on-policy-1") for p in (out / d).glob("shard-*.zarr"))
    assert prov["checkpoint"].startswith("tuned-1/") and prov["ensemble"] == 2  # the fine-tuned networks are exported
    assert prov["ensemble_checkpoints"][0].startswith("tuned-1-1/")
    model, _ = load_model(weights)
    assert type(model).__name__ == "Ensemble" and len(model.members) == 2
    shipped = tmp_path / "shipped.pt"
    run_python(REPO / "tools" / "ship_pretrained.py", weights, "--dest", shipped, check=0)
    monkeypatch.setenv("METAGRASP_PRETRAINED", str(shipped))
    assert provenance()["command"] == prov["command"]
    model, ckpt = load_model(resolve_checkpoint("pretrained"))
    assert ckpt["step"] == 2  # the fine-tuning's steps
    again = cli(*args, check=0)
    assert "--resume" in again.stderr  # a second run continues, it does not start over
    recorded = (out / "config.json").read_text()
    refused = cli("recipe", "--scale", "tiny", "--out", str(out), "--samples", "3", check=2)
    assert refused.stderr.strip().count("\n") == 0 and "--samples" in refused.stderr
    assert (out / "config.json").read_text() == recorded  # a refused run records nothing
