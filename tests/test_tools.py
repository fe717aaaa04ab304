"""Smoke tests of tools/: every benchmark at a tiny size prints the figures it promises; make_fixtures still makes
the committed fixtures. The figures themselves are not checked (they are the machine's), only that they are there."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
import zarr
from mcap.reader import make_reader

from helpers import REPO, run_python

FIXTURES = REPO / "tests" / "fixtures" / "v1_0"


def tool(name: str, *args, timeout: float = 240) -> str:
    """Run ``tools/NAME ARGS``; it must succeed. Returns its standard output."""
    return run_python(REPO / "tools" / name, *args, check=0, timeout=timeout).stdout


def row(out: str, start: str) -> list[str]:
    """The cells after ``start`` of the one table row (figures follow) that begins with it."""
    lines = [line for line in out.splitlines() if re.match(rf"\s*{re.escape(start)}\s+[-\d]", line)]
    assert len(lines) == 1, (start, out)
    return lines[0].strip()[len(start):].split()


def positive(cell: str) -> bool:
    value = float(cell.rstrip("×%").replace(",", ""))
    return math.isfinite(value) and value > 0


def test_bench_formats_times_every_format():
    out = tool("bench_formats.py", "-n", 4, "-r", 1, "--size", 32, "--no-pin")
    assert out.startswith("4 episodes of 32², 4 images each")
    for name in ("numpy save/load", "mcap", "zarr (blocks)", "zarr (episodes)"):
        write_eps, _, write_vs, read_eps, _, read_vs, _ = row(out, name)
        assert positive(write_eps) and positive(read_eps), name
        assert write_vs.endswith("×") and read_vs.endswith("×"), name  # ratios to numpy: tiny ones round to 0.00×
    assert row(out, "numpy save/load")[2] == row(out, "numpy save/load")[5] == "1.00×"
    assert re.search(r"^mcap \+ zarr write together: \d+ episodes/s \([\d.]+ ms per episode\)$", out, re.M)


def test_bench_loader_times_each_loader_layout_and_stage(tmp_path):
    result = tmp_path / "loader.json"
    out = tool("bench_loader.py", "--n", 4, "--items", 320, "--reps", 1, "--baseline", 16, "--workers", 0,
               "--write-workers", 1, "--json", result)
    r = json.loads(result.read_text())
    assert (r["episodes"], r["items"], r["materialize"]["samples"]) == (4, 88, 88)
    assert "materialize 4 → 88: " in out and "4 episodes → 88 augmented items" in out
    want = {f"{kind}/{layout}/w0" for kind in ("lazy", "zarr", "numpy") for layout in ("full", "compact")}
    assert set(r["loader"]) == want
    for key, v in r["loader"].items():
        kind, layout, _ = key.split("/")
        assert v["samples_per_s"] > 0 and v["cpu_ms_per_sample"] > 0, key
        assert row(out, f"{kind:<8} {layout}")[0] == "0"
    assert len(r["stages_ms"]) == 7 and all(k in out for k in r["stages_ms"])
    assert set(r["handover"]) == {"full", "compact"} and all(v > 0 for v in r["handover"].values())


def test_bench_model_times_training_prediction_and_rotation():
    out = tool("bench_model.py", "--presets", "small", "--threads", 1, "--reps", 1, "--small-batch", 2, "--size", 64)
    assert "# done small/metagrasp" in out
    cells = row(out, "small  metagrasp")
    assert len(cells) == 12 and cells[1:3] == ["64", "2"]  # params, size, batch, then 9 timings and ratios
    assert all(positive(c) for c in cells)


@pytest.mark.sim
def test_bench_collect_times_the_bare_loop_and_the_full_collector():
    out = tool("bench_collect.py", "--workers", 1, "--trials", 2, "--rounds", 1, "--image-size", 64,
               "--profile", "fast", "--objects", "blocks")
    assert "image 64 px, profile fast, collector cgs" in out and "first render (shader compile)" in out
    bare, full = row(out, "1  bare"), row(out, "1  full")
    assert bare[0] == full[0] == "2"  # trials each
    assert len(bare) == 8 and len(full) == 10 and positive(bare[2]) and positive(full[2])  # trials/s
    assert re.search(r"^load average [\d.]+ at the end", out, re.M)


@pytest.mark.sim
def test_bench_collect_compares_on_policy_collection_with_the_random_rule():
    out = tool("bench_collect.py", "--policy-vs-random", "--workers", 1, "--trials", 2, "--rounds", 2,
               "--image-size", 64, "--profile", "fast", "--objects", "blocks", "--tta", "flip", "--rule", "clear")
    assert "(tta flip, rule clear)" in out
    network, random = row(out, "1   network"), row(out, "1    random")
    assert network[0] == random[0] == "4"  # trials each, over two rounds
    assert len(network) == 8 and len(random) == 6 and network[-2].endswith("x")
    assert positive(network[2]) and positive(random[2])  # trials/s


def _messages(path) -> dict[str, list[bytes]]:
    """Each topic's messages in file order, their times left out: the committed file predates the writer's
    time model (docs/DESIGN.md §4), so its log times and Foxglove timestamps differ by design."""
    from mcap_protobuf.decoder import DecoderFactory

    out: dict[str, list[bytes]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        schemas = reader.get_summary().schemas
        for _, c, m in reader.iter_messages(log_time_order=False):
            data = m.data
            if c.message_encoding == "protobuf":
                data = _untimed(DecoderFactory().decoder_for("protobuf", schemas[c.schema_id])(data))
            out.setdefault(c.topic, []).append(data)
    return out


def _untimed(msg) -> bytes:
    """``msg`` serialized with every google.protobuf.Timestamp in it cleared."""
    from google.protobuf.message import Message

    for fd, value in msg.ListFields():
        if fd.message_type is None:
            continue
        if fd.message_type.full_name == "google.protobuf.Timestamp":
            msg.ClearField(fd.name)
        else:
            for inner in [value] if isinstance(value, Message) else value:
                _untimed(inner)
    return msg.SerializeToString()


def test_make_fixtures_makes_the_committed_fixtures(tmp_path):
    """The same content as the committed files (not the same bytes: codecs and the writer's header moved on)."""
    out = tmp_path / "v1_0"
    assert tool("make_fixtures.py", out, timeout=120).strip() == f"wrote {out}"
    assert _messages(out / "episodes.mcap") == _messages(FIXTURES / "episodes.mcap")
    made, kept = (zarr.open_group(str(p / "episodes.zarr"), mode="r") for p in (out, FIXTURES))
    assert dict(made.attrs) == dict(kept.attrs) and made.attrs["schema_version"] == "1.0"
    assert sorted(made.array_keys()) == sorted(kept.array_keys())
    for name in made.array_keys():
        np.testing.assert_array_equal(made[name][:], kept[name][:], err_msg=name)


@pytest.mark.parametrize("argv, message", [(["--data", "x24=d"], "--data x24=d: expected SIZE=COLLECTION"),
                                           (["--data", "24=d", "--train-seeds", "-1"], "must be ≥ 0, got -1")])
def test_the_data_efficiency_curve_refuses_bad_arguments_before_it_writes(tmp_path, argv, message):
    proc = run_python(REPO / "tools" / "data_efficiency.py", *argv, "--out", tmp_path / "curve", check=2)
    assert message in proc.stderr.splitlines()[-1] and not (tmp_path / "curve").exists()


@pytest.mark.slow  # whole trainings and evaluations: minutes; the refusals above stay in the default tier
@pytest.mark.sim
@pytest.mark.timeout(900)
def test_bench_crop_and_the_data_efficiency_curve_run_real_trainings_and_evaluations(tmp_path):
    from helpers import cli

    sizes = (24, 40)
    for n in sizes:
        cli("collect", "--objects", "train", "--samples", n, "--workers", 1, "--seed", n, "--profile", "fast",
            "--out", tmp_path / f"d{n}", check=0)
    out = tool("bench_crop.py", "--data", str(tmp_path / "d40"), "--crops", "0", "64", "--steps", "4", "--reps", "1")
    assert "| whole image |" in out and "| 64² |" in out and "1.00×" in out
    curve = tmp_path / "curve"
    out = tool("data_efficiency.py", "--data", *(f"{n}={tmp_path / f'd{n}'}" for n in sizes), "--steps", "2",
               "--crop", "64", "--objects", "blocks", "--grasps", "1", "--parallel", "1", "--out", str(curve),
               timeout=540)
    table = (curve / "curve.md").read_text()
    assert "| 24 |" in table and "| 40 |" in table and "antipodal" in table and table in out + "\n"
    results = json.loads((curve / "curve.json").read_text())
    assert set(results["network"]) == {"24", "40"} and results["antipodal"]["blocks"]["attempts"] == 8
    import cv2

    png = cv2.imread(str(curve / "curve.png"))
    assert png is not None and png.shape[1] >= 300
    again = tool("data_efficiency.py", "--data", *(f"{n}={tmp_path / f'd{n}'}" for n in sizes), "--steps", "2",
                 "--crop", "64", "--objects", "blocks", "--grasps", "1", "--parallel", "1", "--out", str(curve))
    assert again == out  # a finished curve is reused, not redone
    trained = {n: (curve / f"run-{n}" / "best.pt").stat().st_mtime_ns for n in sizes}
    ranked = tool("data_efficiency.py", "--data", *(f"{n}={tmp_path / f'd{n}'}" for n in sizes), "--steps", "2",
                  "--crop", "64", "--objects", "blocks", "--grasps", "1", "--parallel", "1", "--rule", "ranked",
                  "--out", str(curve), timeout=540)
    assert (curve / "curve-ranked.md").read_text() in ranked + "\n" and (curve / "curve-ranked.png").is_file()
    assert json.loads((curve / "eval-24-ranked" / "results.json").read_text())["options"]["rule"] == "ranked"
    assert {n: (curve / f"run-{n}" / "best.pt").stat().st_mtime_ns for n in sizes} == trained  # the same trainings
    seeded = tool("data_efficiency.py", "--data", f"24={tmp_path / 'd24'}", "--steps", "2", "--crop", "64",
                  "--objects", "blocks", "--grasps", "1", "--parallel", "1", "--train-seeds", "0", "1",
                  "--out", str(curve), timeout=540)
    assert (curve / "run-24" / "best.pt").stat().st_mtime_ns == trained[24]  # seed 0 is the training above
    import torch

    second = torch.load(curve / "run-24-seed1" / "best.pt", map_location="cpu", weights_only=False)
    assert second["train_config"]["seed"] == 1
    both = json.loads((curve / "curve.json").read_text())
    cells = [both["seeds"]["24"][s]["blocks"] for s in ("0", "1")]
    assert both["network"]["24"]["blocks"]["attempts"] == sum(c["attempts"] for c in cells) == 16
    assert both["network"]["24"]["blocks"]["successes"] == sum(c["successes"] for c in cells)
    assert "| 24 (seeds pooled) |" in seeded and "| 24, seed 1 |" in seeded and "| 24, seed 0 |" in seeded
