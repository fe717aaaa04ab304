"""``metagrasp evaluate --checkpoint pretrained``: the shipped network grasps in SAPIEN with no training."""

import json

import pytest

from helpers import cli


@pytest.mark.sim
def test_evaluate_runs_the_shipped_network_from_a_fresh_process(tmp_path):
    out = tmp_path / "ev"
    proc = cli("evaluate", "--policy", "network", "--checkpoint", "pretrained", "--objects", "blocks", "--grasps", "1",
               "--profile", "fast", "--tta", "flip", "--out", str(out), check=0)
    assert "blocks | " in proc.stdout
    results = json.loads((out / "results.json").read_text())
    (row,) = [r for r in results["results"] if r["policy"] == "network"]
    assert len(row["attempts"]) == 8 and row["checkpoint"].endswith("metagrasp.pt")
    assert results["config"]["tta"] == "flip" and results["options"]["tta"] == "flip"
