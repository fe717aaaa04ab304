"""`metagrasp demo` end to end at a tiny size: every step runs through the real verbs."""

import json

import cv2
import pytest
from rerun.chunk import RrdReader

from helpers import cli

pytestmark = pytest.mark.sim


@pytest.mark.slow  # ≈ 45 s of CPU: collect, train, three evaluations and a replay; each verb has its own fast tests
@pytest.mark.timeout(900)
def test_tiny_demo_writes_the_whole_report(tmp_path):
    """The one end-to-end run of the default selection: collect, train, evaluate, replay through the real verbs."""
    out = tmp_path / "demo"
    proc = cli("demo", "--out", out, "--samples", 64, "--steps", 2, "--grasps", 1, "--workers", 1, timeout=840)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "demo finished in" in proc.stdout and str(out) in proc.stdout
    report = (out / "REPORT.md").read_text()
    for policy in ("network", "random", "antipodal"):
        assert policy in report
    results = json.loads((out / "eval" / "results.json").read_text())
    assert {r["policy"] for r in results["results"]} == {"network", "random", "antipodal"}
    assert all(r["success"]["attempts"] == 16 for r in results["results"])  # 16 household objects × 1 grasp
    assert "The shipped pretrained network under its own rule (--tta flip --rule clear), same scenes" in report
    pretrained = json.loads((out / "eval-pretrained" / "results.json").read_text())["results"]
    assert [(r["policy"], r["success"]["attempts"]) for r in pretrained] == [("network", 16)]
    assert pretrained[0]["checkpoint"].endswith("metagrasp.pt")
    config = json.loads((out / "eval-pretrained" / "results.json").read_text())["config"]
    assert (config["tta"], config["rule"]) == ("flip", "clear")
    for name in ("contact_sheet.png", "run/curves.png", "eval/success_rate.png"):
        assert cv2.imread(str(out / name)) is not None, name
    frames = sorted((out / "frames").glob("*.png"))
    assert len(frames) == 30 and cv2.imread(str(frames[0])).shape[0] > 500
    for rrd in ("dataset.rrd", "trials.rrd"):
        assert sum(chunk.num_rows for chunk in RrdReader(str(out / rrd)).stream()) > 0
