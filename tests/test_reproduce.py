"""``metagrasp reproduce``: the verdicts and tables on hand-made results, and the tiny scale end to end."""

import json

import pytest
import torch

from helpers import cli
from metagrasp.reproduce import CLAIMS, PAPER, cells_of, report, verdict
from mgrobot.evaluation.stats import Rate


def test_a_claim_holds_fails_or_is_inside_the_noise_by_the_intervals():
    assert verdict(Rate(95, 100), Rate(60, 100)) == "holds"
    assert verdict(Rate(60, 100), Rate(95, 100)) == "does not hold"
    assert verdict(Rate(9, 10), Rate(7, 10)) == "inside the noise"  # [59.6, 98.2] against [39.7, 89.2]
    assert verdict(Rate(80, 100), Rate(95, 100), "no cost") == "does not hold"
    assert verdict(Rate(8, 10), Rate(9, 10), "no cost") == "holds (inside the noise)"
    assert verdict(Rate(19, 20), Rate(18, 20), "no cost") == "holds"
    assert verdict(Rate(0, 0), Rate(5, 10)) == "not measured"


def _results(policy: str, scenario: str, rates: dict) -> dict:
    """A results.json as ``metagrasp evaluate`` writes it, with only the fields the tables read."""
    out = []
    for s, per in rates.items():
        per = per if isinstance(per, dict) else {"grey": per}
        total = Rate(sum(k for k, _ in per.values()), sum(n for _, n in per.values()))
        out.append({"policy": policy, "scenario": scenario, "set": s, "success": total.to_dict(),
                    "per_texture": {t: Rate(*kn).to_dict() for t, kn in per.items()}})
    return {"results": out}


def test_tables_put_the_paper_beside_ours_and_judge_each_claim():
    cells = {
        **cells_of("ours", _results("network", "singular", {"household": (300, 320), "adversarial": (100, 160)})),
        **cells_of("ours", _results("network", "texture", {
            "household": {"checker": (296, 320), "wood": (200, 320), "cloth": (290, 320)},
            "adversarial": {"checker": (98, 160), "wood": (104, 160), "cloth": (101, 160)}})),
        **cells_of("nocgs", _results("network", "singular", {"household": (200, 320), "adversarial": (96, 160)})),
        **cells_of("mag", _results("mag", "singular", {"household": (100, 320), "adversarial": (140, 160)})),
        **cells_of("random", _results("random", "singular", {"household": (60, 320), "adversarial": (30, 160)})),
        **cells_of("ours", _results("network", "isolated", {"household": (60, 67), "adversarial": (60, 64)})),
        **cells_of("ours", _results("network", "clutter", {"household": (93, 107)})),
        **cells_of("flip", _results("network", "singular", {"household": (250, 320), "adversarial": (98, 160)})),
        **cells_of("none", _results("network", "singular", {"household": (248, 320), "adversarial": (99, 160)})),
    }
    assert cells["ours/T2/household"] == Rate(200, 320) and cells["ours/singular/all"] == Rate(400, 480)
    pages = report(cells, "HEADER")
    assert sorted(pages) == ["ablation.md", "table1.md", "table2.md"]
    t1, t2, ab = pages["table1.md"], pages["table2.md"], pages["ablation.md"]
    assert all("HEADER" in p for p in pages.values())
    assert f"{Rate(300, 320).cell()} (paper –)" in t1  # grey: the paper has no cell
    assert f"{Rate(296, 320).cell()} (paper {PAPER['ours/T1/household']})" in t1
    assert f"{Rate(100, 320).cell()} (paper 77 ± 0 %)" in t1
    assert f"{Rate(93, 107).cell()} (paper 87 % (93/107))" in t2
    assert "- ours > no CGS (household): **holds**" in t1
    assert "- ours > no CGS (adversarial): **inside the noise**" in t1
    assert "- ours > MAG (adversarial): **does not hold**" in t1
    assert "- MAG > random grasps (household): **holds**" in t1 and f"{Rate(30, 160).cell()} (paper –)" in t1
    assert "- texture T2 (wood) costs nothing (household): **does not hold**" in t1
    assert "- texture T1 (checker) costs nothing (household): **holds (inside the noise)**" in t1
    assert "- 22x > flip only (household + adversarial): **holds**" in ab  # 400/480 against 348/480
    assert "- flip only > none (household + adversarial): **inside the noise**" in ab
    assert "22x" not in t1 and "costs nothing" not in ab
    assert len([t for t, *_ in CLAIMS]) == t1.count("\n- ") + ab.count("\n- ")


def test_only_the_measured_tables_are_written():
    cells = cells_of("ours", _results("network", "isolated", {"household": (5, 6)}))
    assert list(report(cells, "H")) == ["table2.md"]


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.timeout(1800)
def test_tiny_reproduction_writes_the_tables_and_resumes(tmp_path):
    out = tmp_path / "r"
    proc = cli("reproduce", "--scale", "tiny", "--out", str(out), "--workers", "1", check=0)
    assert "reproduce finished" in proc.stdout
    results = json.loads((out / "results.json").read_text())
    for name in ("table1.md", "table2.md", "ablation.md"):
        text = (out / name).read_text()
        losses = "metagrasp: the recipe's settings, mag-bg: the recipe's settings and `--reduction weight`"
        assert "--sensor ideal" in text and losses in text
    for data in ("data-cgs", "data-random"):  # the paper's sensing in the training data too
        assert json.loads((out / data / "collect.json").read_text())["config"]["sensor"] == "ideal"
    cells = results["cells"]
    assert cells["ours/singular/household"]["attempts"] == 16  # one grasp per household object
    assert cells["mag/singular/adversarial"]["paper"] == "80 ± 6 %"
    assert {"ours/T3/adversarial", "nocgs/singular/all", "ours/clutter/household", "none/singular/all",
            "random/singular/household"} <= set(cells)
    assert set(results["claims"]) == {t for t, *_ in CLAIMS}
    trained = {d.name: torch.load(d / "last.pt", weights_only=True) for d in out.glob("train-*")}
    assert {k: (v["train_config"]["arch"], v["train_config"]["augment"], v["step"]) for k, v in trained.items()} == {
        "train-ours": ("metagrasp", "random", 4), "train-nocgs": ("metagrasp", "random", 4),
        "train-mag": ("mag-bg", "random", 4), "train-augment-flip": ("metagrasp", "flip", 4),
        "train-augment-none": ("metagrasp", "none", 4)}  # one budget
    assert {v["train_config"]["arch"]: (v["train_config"]["reduction"], v["train_config"]["balanced"])
            for v in trained.values()} == {"metagrasp": ("official", False), "mag-bg": ("weight", False)}
    configs = {d.name: json.loads((d / "results.json").read_text())["options"]
               for d in (out / "eval").iterdir()}
    assert {c["sensor"] for c in configs.values()} == {"ideal"} and len({c["seed"] for c in configs.values()}) == 1
    again = cli("reproduce", "--scale", "tiny", "--out", str(out), "--workers", "1", check=0)
    assert "done already" in again.stderr and "metagrasp evaluate" not in again.stderr  # nothing evaluated twice
    assert json.loads((out / "results.json").read_text())["cells"] == cells
