"""Faults and bad requests on mgmodel's verbs, through the real CLI: refusals are one line and leave every
input byte-identical; Ctrl-C and kills of ``train`` lose nothing that ``--resume`` cannot continue exactly."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
from pathlib import Path

import pytest
import torch

from helpers import digest, main_code, wait_for, write_log, write_shard
from metagrasp.cli import main
from mgdata.errors import DataError
from mgdata.episode.synthetic import synthetic_episode
from mgmodel.choices import ARCHS, PRESETS
from mgmodel.nets import ModelConfig
from mgmodel.trainer import check_memory
from mgmodel.trainer.resources import MAX_BYTES_PER_PIXEL, activation_bytes, memory_limits

pytestmark = pytest.mark.usefixtures("one_thread")

SIZE = 64
FAST = ["--batch", "4", "--predict-episodes", "1", "--no-progress", "--threads", "1"]
#: A run long enough to be interrupted, with no checkpoint of its own before step 1,000 (1,000 steps of
#: 64² images take only seconds: a slow test process could see such a run end before its Ctrl-C).
LONG = ["--steps", "100000", "--eval-every", "1000", "--save-every", "1000"]
CHILD_TIMEOUT = 120  # s for a child training to get somewhere


@pytest.fixture(scope="module")
def collection(tmp_path_factory) -> Path:
    """A collection folder as ``metagrasp collect`` leaves it: collect.json beside two 24-episode shards."""
    root = tmp_path_factory.mktemp("data") / "collection"
    for k in range(2):
        write_shard(root / f"shard-{k:03d}.zarr",
                    (synthetic_episode(i, seed=3, size=SIZE, traj_len=2, shard=f"shard-{k:03d}")
                     for i in range(24 * k, 24 * (k + 1))), size=SIZE)
    (root / "collect.json").write_text(json.dumps({"config": {"workers": 2}, "sessions": []}))
    return root


@pytest.fixture(scope="module")
def shards(collection) -> list[str]:
    return sorted(str(p) for p in collection.glob("shard-*.zarr"))


@pytest.fixture(scope="module")
def run(collection, tmp_path_factory) -> Path:
    """A two-step run trained on the collection folder itself."""
    out = tmp_path_factory.mktemp("runs") / "run"
    assert main(["train", "--data", str(collection), "--out", str(out), "--steps", "2", *FAST]) == 0
    return out


@pytest.fixture(scope="module")
def image(collection, tmp_path_factory) -> Path:
    import cv2

    from mgdata.zarr import ZarrShard

    path = tmp_path_factory.mktemp("img") / "scene.png"
    cv2.imwrite(str(path), cv2.cvtColor(ZarrShard(collection / "shard-001.zarr").episode(3).pre_rgb,
                                        cv2.COLOR_RGB2BGR))
    return path


def one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("metagrasp "), err
    return err


def records(run_dir: Path, kind: str = "train") -> list[dict]:
    return [r for r in map(json.loads, (run_dir / "metrics.jsonl").read_text().splitlines()) if r["kind"] == kind]


def start_train(python_child, *args, **popen_kw) -> subprocess.Popen:
    return python_child("-m", "metagrasp.cli", "train", *map(str, args), stdout=subprocess.PIPE,
                        stderr=subprocess.PIPE, text=True, **popen_kw)


def logged_steps(run_dir: Path) -> int:
    try:
        return sum('"kind": "train"' in line for line in (run_dir / "metrics.jsonl").read_text().splitlines())
    except FileNotFoundError:
        return 0


# ---------------------------------------------------------------- predict --out

def _predict(image, ckpt, out, *extra) -> int:
    return main(["predict", str(image), "--checkpoint", str(ckpt), "--out", str(out), *extra])


@pytest.mark.parametrize("case", ["is-image", "is-image-forced", "is-checkpoint", "exists", "folder", "no-format"])
def test_predict_refuses_an_out_that_would_destroy_an_input_or_a_file(case, run, image, tmp_path, capsys):
    ckpt = run / "last.pt"
    existing = tmp_path / "keep.png"
    existing.write_bytes(image.read_bytes())
    out, extra, expected = {
        "is-image": (image, [], "is the input"), "is-image-forced": (image, ["--force"], "is the input"),
        "is-checkpoint": (ckpt, ["--force"], "is the input"),
        "exists": (existing, [], "exists; pass --force"), "folder": (tmp_path, ["--force"], "is a folder"),
        "no-format": (tmp_path / "maps.txt", [], "no image format")}[case]
    before = digest(image, ckpt, tmp_path)
    capsys.readouterr()
    assert _predict(image, ckpt, out, *extra) == 2
    assert expected in one_line(capsys)
    assert digest(image, ckpt, tmp_path) == before


def test_predict_checks_out_before_loading_the_model_and_replaces_only_with_force(run, image, tmp_path, capsys):
    out = tmp_path / "maps.png"
    out.write_bytes(b"an older picture")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    capsys.readouterr()
    assert _predict(image, junk, out) == 2  # the model is never opened: the output's refusal comes first
    assert "exists; pass --force" in one_line(capsys)
    assert _predict(image, run / "best.pt", out, "--force") == 0
    capsys.readouterr()
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.pt", "maps.png"]  # no temporary left


# ---------------------------------------------------------------- train --data, --out

def test_train_takes_a_collection_folder_as_its_shards(run, shards):
    ckpt = torch.load(run / "last.pt", weights_only=True)
    assert ckpt["train_config"]["data"] == shards and ckpt["data"]["shards"] == shards


@pytest.mark.parametrize("case", ["mcap", "missing", "folder-of-shards", "empty-collection"])
def test_train_data_that_is_no_shard_says_what_it_is_and_the_fix(case, shards, tmp_path, capsys):
    log = tmp_path / "log.mcap"
    write_log(log, [synthetic_episode(0, seed=3, size=SIZE, traj_len=2)])
    loose = tmp_path / "loose"
    loose.mkdir()
    os.symlink(shards[0], loose / "a.zarr")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "collect.json").write_text("{}")
    data, expected = {"mcap": (log, f"run `metagrasp convert {log} {tmp_path / 'log.zarr'}`"),
                      "missing": (tmp_path / "gone.zarr", "gone.zarr: no such file or folder"),
                      "folder-of-shards": (loose, f"not a shard; pass them: --data {loose}/*.zarr"),
                      "empty-collection": (empty, "a collection folder without shards")}[case]
    before = digest(tmp_path, *shards)
    capsys.readouterr()
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "run"), "--steps", "1", *FAST]) == 2
    assert expected in one_line(capsys)
    assert digest(tmp_path, *shards) == before and not (tmp_path / "run").exists()


@pytest.mark.parametrize("case", ["file", "shard", "inside-shard", "file-resume"])
def test_train_out_that_is_a_file_or_an_input_is_refused_before_any_work(case, shards, tmp_path, capsys):
    afile = tmp_path / "notes.txt"
    afile.write_text("keep me")
    out, expected = {"file": (afile, "exists and is a file"), "file-resume": (afile, "exists and is a file"),
                     "shard": (shards[0], "is the input"),
                     "inside-shard": (Path(shards[0]) / "run", "is the input")}[case]
    before = digest(afile, *shards)
    capsys.readouterr()
    extra = ["--resume"] if case == "file-resume" else ["--data", *shards]
    assert main(["train", *extra, "--out", str(out), "--steps", "1", *FAST]) == 2
    assert expected in one_line(capsys)
    assert digest(afile, *shards) == before


# ---------------------------------------------------------------- resource bounds

@pytest.mark.parametrize("case", ["workers", "threads", "steps"])
def test_counts_past_the_machine_are_refused(case, shards, tmp_path, capsys):
    cpus = len(os.sched_getaffinity(0))
    argv = {"workers": ["--steps", "1", "--workers", "100000"], "threads": ["--steps", "1", "--threads", "100000"],
            "steps": ["--steps", str(10**12)]}[case]
    capsys.readouterr()
    out = tmp_path / "run"
    assert main(["train", "--data", *shards, "--out", str(out), *FAST, *argv]) == 2
    message = one_line(capsys)
    assert {"workers": f"workers: 100000 is more than 4x this machine's {cpus} CPUs; use at most {4 * cpus}",
            "threads": f"threads: 100000 is more than 4x this machine's {cpus} CPUs",
            "steps": "steps: 1000000000000 is outside 1..1000000000"}[case] in message
    assert not out.exists()  # nothing started: not even the run folder is left


def test_a_batch_that_cannot_fit_in_memory_is_refused_before_training(shards, tmp_path, capsys):
    per_sample = activation_bytes(ModelConfig.from_preset("full", input_size=2048), 2048)
    total, _ = memory_limits(torch.device("cpu"))
    if total is None or 16 * per_sample <= total:
        pytest.skip(f"this machine has {total} bytes: a batch of 16 at 2048² would fit")
    capsys.readouterr()
    out = tmp_path / "run"
    assert main(["train", "--data", *shards, "--out", str(out), "--steps", "1", "--preset", "full",
                 "--image-size", "2048", "--batch", "16", "--no-progress", "--device", "cpu"]) == 2
    message = one_line(capsys)
    assert re.search(r"batch: --batch 16 at 2048x2048 \(metagrasp, preset full\) keeps at least [\d.]+ GiB for the "
                     r"backward pass .*, more than the [\d.]+ GiB of this machine; use --batch \d+ or less", message)
    assert not out.exists()


def test_memory_estimate_refuses_warns_and_bounds_every_preset(monkeypatch, capsys):
    for arch in ARCHS:
        for preset in PRESETS:
            per_pixel = activation_bytes(ModelConfig.from_preset(preset, arch, input_size=48), 48) / 48**2
            assert 0 < per_pixel <= MAX_BYTES_PER_PIXEL, (arch, preset)  # the skip of small runs stays honest
    mcfg = ModelConfig.from_preset("small", input_size=SIZE)
    per_sample = activation_bytes(mcfg, SIZE)
    cpu = torch.device("cpu")
    monkeypatch.setattr("mgmodel.trainer.resources.memory_limits", lambda device: (100 * per_sample, 10 * per_sample))
    with pytest.raises(DataError, match=r"more than the .* GiB of this machine; use --batch 100 or less"):
        check_memory(mcfg, SIZE, 200, cpu, None)
    assert check_memory(mcfg, SIZE, 200, cpu, torch.bfloat16) == per_sample // 2  # 16-bit halves: fits, warns
    assert "it may swap or run out of memory" in capsys.readouterr().err
    assert check_memory(mcfg, SIZE, 4, cpu, None) == per_sample
    assert capsys.readouterr().err == ""


# ---------------------------------------------------------------- Ctrl-C, kills, one trainer per run

def test_ctrl_c_saves_a_step_boundary_names_resume_and_resume_continues_exactly(collection, python_child, tmp_path,
                                                                               capsys):
    """Ctrl-C as a terminal sends it, to the whole process group (the loader's worker too)."""
    noisy = ["--input-noise", "0.05", "--workers", "1", "--checkpoint-minutes", "0"]
    cut = tmp_path / "cut"
    child = start_train(python_child, "--data", collection, "--out", cut, *LONG, *FAST, *noisy,
                        start_new_session=True)
    wait_for(child, lambda: logged_steps(cut) >= 3, CHILD_TIMEOUT, "the training")
    capsys.readouterr()
    assert main(["train", "--out", str(cut), "--resume", "--no-progress"]) == 2  # a second trainer, same run
    assert f"{cut}: another writer holds this folder (pid {child.pid}" in one_line(capsys)
    os.killpg(child.pid, signal.SIGINT)
    _, err = child.communicate(timeout=CHILD_TIMEOUT)
    assert child.returncode == 130, err
    m = re.search(r"metagrasp train: interrupted at step (\d+); (.+) saved, continue with "
                  r"`metagrasp train --resume --out (.+)`$", err.strip().splitlines()[-1])
    assert m and m[2] == str(cut / "last.pt") and m[3] == str(cut), err
    step = int(m[1])
    assert torch.load(cut / "last.pt", weights_only=True)["step"] == step
    assert [r["step"] for r in records(cut)] == list(range(1, step + 1))  # the step in flight finished whole
    assert main(["train", "--out", str(cut), "--resume", "--steps", str(step + 2), "--no-progress"]) == 0
    straight = tmp_path / "straight"
    assert main(["train", "--data", str(collection), "--out", str(straight), "--steps", str(step + 2),
                 "--eval-every", "1000", "--save-every", "1000", *FAST, *noisy]) == 0
    a, b = records(straight), records(cut)
    assert [(r["step"], r["loss"]) for r in a] == [(r["step"], r["loss"]) for r in b]


def test_a_run_killed_before_its_first_step_checkpoint_keeps_its_timed_one(collection, python_child, tmp_path,
                                                                          capsys):
    out = tmp_path / "run"
    child = start_train(python_child, "--data", collection, "--out", out, *LONG, *FAST, "--checkpoint-minutes",
                        "0.002")
    wait_for(child, lambda: (out / "last.pt").exists(), CHILD_TIMEOUT, "the training")
    child.send_signal(signal.SIGKILL)
    child.wait(timeout=CHILD_TIMEOUT)
    step = torch.load(out / "last.pt", weights_only=True)["step"]
    assert 1 <= step < 1000 and not records(out, "val")  # neither a step-based save nor an evaluation wrote it
    assert main(["train", "--out", str(out), "--resume", "--steps", str(step + 2), "--no-progress"]) == 0
    assert [r["step"] for r in records(out)] == list(range(1, step + 3))


@pytest.mark.parametrize("value", ["x", "-1", "inf"])
def test_checkpoint_minutes_is_a_number_of_minutes(value, collection, tmp_path, capsys):
    code = main_code(["train", "--data", str(collection), "--out", str(tmp_path / "run"), "--checkpoint-minutes",
                      value])
    assert code == 2 and "--checkpoint-minutes" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
