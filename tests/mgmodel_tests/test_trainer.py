"""Training, checkpoints, resume and the train verb (mgmodel.trainer), on tiny synthetic 64² shards."""

import json
import math
import os
import subprocess
import sys

import cv2
import pytest
import torch

import mgdata
from metagrasp.cli import main
from mgdata.episode.records import TrainingSample
from mgdata.episode.synthetic import synthetic_episode
from mgdata.zarr import ZarrShard
from mgmodel.checkpoint import FORMAT, load_checkpoint, save_checkpoint
from mgmodel.loader import open_training_data
from mgmodel.loss import model_loss
from mgmodel.nets import ModelConfig
from mgmodel.pretrained import export_weights
from mgmodel.trainer import amp_dtype, grasp_score, pick_device, segment_distance, DistEnv

from helpers import write_shard
from runs import FAST, SIZE, one_line, records as _records, train_run

pytestmark = pytest.mark.usefixtures("one_thread")

# ---------------------------------------------------------------- train verb, checkpoint contents

def test_train_writes_checkpoints_a_metrics_file_and_a_curve_plot(run, shards):
    assert [r["step"] for r in _records(run)] == [1, 2, 3, 4]
    assert all(math.isfinite(r["loss"]) and r["lr"] < 0.01 for r in _records(run))  # the default lr, decaying
    val = _records(run, "val")
    assert [r["step"] for r in val] == [2, 4]
    for key in ("val_loss", "acc_graspable", "acc_ungraspable", "acc_background", "grasp_point_precision",
                "rot_point_r3", "rot_precision_r3", "rot_samples"):
        assert key in val[-1]
    assert val[-1]["rot_samples"] == 2
    png = cv2.imread(str(run / "curves.png"))
    assert png is not None and png.shape[0] > 200 and png.shape[1] > 600
    for name in ("last.pt", "best.pt"):
        assert (run / name).stat().st_size > 10_000


def test_checkpoint_carries_config_states_rng_data_and_code_versions(run, shards):
    raw = torch.load(run / "last.pt", weights_only=True)  # plain containers only: nothing executes on load
    assert raw["format"] == FORMAT and raw["format_version"].startswith("1.")
    assert raw["model_config"]["arch"] == "metagrasp" and raw["model_config"]["input_size"] == SIZE
    assert ModelConfig.from_dict(raw["model_config"]).preset == "small"
    assert raw["step"] == 4 and raw["scheduler_state"]["last_epoch"] == 4
    assert raw["optimizer_state"]["param_groups"][0]["lr"] == pytest.approx(0.01 * 0.77 ** (4 / 200_000))
    assert {"torch", "numpy", "python"} <= raw["rng"].keys() and len(raw["rng_ranks"]) == 1
    attrs = ZarrShard(shards[0]).attrs
    assert raw["data"]["schema"] == attrs["schema"] and raw["data"]["schema_version"] == attrs["schema_version"]
    assert raw["data"]["shards"] == shards
    assert raw["code"]["mgdata"] == mgdata.__version__ and "git" in raw["code"]
    assert raw["train_config"]["batch"] == 4 and raw["train_config"]["lr"] == 0.01
    best = torch.load(run / "best.pt", weights_only=True)
    assert raw["best"]["step"] == best["step"] in (2, 4) and raw["best"]["metric"] == "grasp_point_precision_r3"
    val = {r["step"]: r for r in _records(run, "val")}
    other = 6 - best["step"]
    assert (val[best["step"]]["grasp_point_precision_r3"], -val[best["step"]]["val_loss"]) >= \
        (val[other]["grasp_point_precision_r3"], -val[other]["val_loss"])


def test_train_and_val_objects_are_disjoint_and_cover_the_data(shards):
    data = open_training_data(shards, val_fraction=0.3, seed=0, batch=4)
    train_obj, val_obj = set(data.info["train_objects"]), set(data.info["val_objects"])
    assert train_obj and val_obj and not train_obj & val_obj
    objects = {}
    for p in shards:
        s = ZarrShard(p)
        objects.update(zip(s.episode_ids().tolist(), [ids[0] for ids in s.object_ids()], strict=True))
    assert train_obj | val_obj == set(objects.values())
    seen = {"train": set(), "val": set()}
    for side, ds in (("train", data.train), ("val", data.val)):
        ds.set_epoch(0)
        for batch in ds:
            seen[side].update(objects[int(e)] for e in batch["episode_id"])
    assert seen["train"] <= train_obj and seen["val"] <= val_obj
    assert seen["val"] == val_obj  # every held-out object is validated
    assert data.info["val_items"] == sum(o in val_obj for o in objects.values())


def test_pile_scenes_need_the_target_split_and_train_with_it(tmp_path, capsys):
    """Scenes whose neighbours chain every object together leave no object to hold out by scene, and
    beside single objects the chained group is held out whole (a training left with almost nothing
    crawled): both are refused; --split target holds out grasped objects, and validation sees exactly those."""
    import dataclasses

    def pile(i):
        ep = synthetic_episode(i, seed=3, size=SIZE, traj_len=2)
        neighbour = dataclasses.replace(ep.objects[0], id=f"box-{(i + 1) % 7}")
        return dataclasses.replace(ep, objects=[ep.objects[0], neighbour])

    path = tmp_path / "piles.zarr"
    write_shard(path, map(pile, range(28)), SIZE)
    capsys.readouterr()
    assert main(["train", "--data", str(path), "--out", str(tmp_path / "a"), "--steps", "1", *FAST]) == 2
    assert "--split target" in one_line(capsys)
    out = tmp_path / "b"
    assert main(["train", "--data", str(path), "--out", str(out), "--steps", "2", "--split", "target", *FAST]) == 0
    info = torch.load(out / "last.pt", weights_only=True)["data"]
    assert info["split"] == "target" and info["val_objects"]
    assert not set(info["val_objects"]) & set(info["train_objects"])
    shard = ZarrShard(path)
    targets = [ids[0] for ids in shard.object_ids()]
    assert info["val_items"] == sum(t in info["val_objects"] for t in targets)

    def solo(i):
        ep = synthetic_episode(100 + i, seed=3, size=SIZE, traj_len=2)
        return dataclasses.replace(ep, objects=[dataclasses.replace(ep.objects[0], id=f"solo-{i}")])

    single = tmp_path / "single.zarr"  # piles beside single objects: the chained group would be held out whole
    write_shard(single, map(solo, range(2)), SIZE)
    capsys.readouterr()
    argv = ["train", "--data", str(path), str(single), "--val-fraction", "0.4", "--steps", "1", *FAST]
    assert main([*argv, "--out", str(tmp_path / "c")]) == 2
    err = one_line(capsys)
    assert "of 9 objects in validation" in err and "--split target" in err
    assert main([*argv, "--out", str(tmp_path / "d"), "--split", "target"]) == 0


def test_materialized_augmented_shards_train_and_validate_on_their_unaugmented_sources(shards, tmp_path):
    import shutil
    import warnings

    from mgdata.augment import materialize

    sources = [str(tmp_path / os.path.basename(p)) for p in shards]
    for a, b in zip(shards, sources, strict=True):
        shutil.copytree(a, b)
    aug = tmp_path / "aug.zarr"
    materialize(sources, aug, block=32, workers=1, progress=False)
    data = open_training_data([aug], batch=4)
    assert data.info["kind"] == "augmented" and data.info["validation_shards"] == sources
    plain = open_training_data(sources, batch=4)
    assert data.info["val_objects"] == plain.info["val_objects"] and data.info["val_items"] == plain.info["val_items"]
    assert data.info["train_items"] == 22 * plain.info["train_items"] - _skipped(aug, plain.info["val_objects"])
    assert len(data.predict_samples(3)) == 3
    for p in sources:
        shutil.rmtree(p)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gone = open_training_data([aug], batch=4)
    assert any("not reachable" in str(w.message) for w in caught)
    assert gone.info["val_items"] > data.info["val_items"]  # every variant of the held-out objects
    s = gone.predict_samples(2)
    assert len(s) == 2 and all(x.label == 1 for x in s)
    with pytest.warns(UserWarning, match="not reachable"):
        assert main(["train", "--data", str(aug), "--out", str(tmp_path / "run"), "--steps", "2", *FAST]) == 0


def _skipped(aug, val_objects) -> int:
    """Variants of training-object samples left out because the grasp would leave the image."""
    from mgdata.augment import AugmentedShard

    attrs = AugmentedShard(aug).attrs
    objects = {}
    for src in attrs["sources"]:
        shard = ZarrShard(src["path"])
        objects.update(zip(shard.episode_ids().tolist(), [ids[0] for ids in shard.object_ids()], strict=True))
    return sum(objects[eid] not in val_objects for eid, *_ in attrs["skipped_outside"])


# ---------------------------------------------------------------- resume

def test_resume_continues_the_run_exactly(shards, tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    noisy = ["--save-every", "100", "--input-noise", "0.05"]  # the loop draws from the global RNG
    assert train_run(shards, straight, "--steps", "12", *noisy) == 0
    assert train_run(shards, split, "--steps", "5", *noisy) == 0
    with (split / "metrics.jsonl").open("a") as f:  # what a run killed after its checkpoint leaves behind
        f.write(json.dumps({"kind": "train", "step": 6, "epoch": 0, "loss": 99.0}) + "\n")
        f.write('{"kind": "train", "st')
    assert main(["train", "--out", str(split), "--steps", "12", "--resume", "--no-progress"]) == 0
    a, b = _records(straight), _records(split)
    assert [r["step"] for r in b] == list(range(1, 13))
    assert [(r["step"], r["epoch"], r["loss"]) for r in a] == [(r["step"], r["epoch"], r["loss"]) for r in b]
    assert a[-1]["epoch"] >= 1  # the resumed half crossed an epoch boundary
    assert _records(split, "val")[-1]["rot_samples"] == 2  # options left out came from the checkpoint
    ca, cb = (torch.load(p / "last.pt", weights_only=True) for p in (straight, split))
    assert ca["step"] == cb["step"] == 12 and (ca["epoch"], ca["batch_in_epoch"]) == (cb["epoch"], cb["batch_in_epoch"])
    for k, t in ca["model_state"].items():
        assert torch.equal(t, cb["model_state"][k]), k
    evaluated = len(_records(split, "val"))  # resuming the finished run does no work: no new evaluation
    assert main(["train", "--out", str(split), "--steps", "12", "--resume", "--no-progress"]) == 0
    assert len(_records(split, "val")) == evaluated and _records(split)[-1]["step"] == 12


def test_resume_refuses_another_arch_a_newer_format_or_changed_options(run, tmp_path, capsys):
    capsys.readouterr()
    assert main(["train", "--out", str(run), "--resume", "--arch", "mag"]) == 2
    assert "checkpoint is arch 'metagrasp', asked for 'mag'" in one_line(capsys)
    assert main(["train", "--out", str(run), "--resume", "--lr", "0.02"]) == 2
    assert "--lr 0.02 differs from the checkpoint's 0.01" in one_line(capsys)
    newer = tmp_path / "newer"
    ckpt = torch.load(run / "last.pt", weights_only=True)
    ckpt["format_version"] = "2.0"
    save_checkpoint(newer / "last.pt", ckpt)
    assert main(["train", "--out", str(newer), "--resume"]) == 2
    assert "checkpoint format 2.0 is newer than this code reads" in one_line(capsys)
    with pytest.raises(mgdata.errors.DataError, match="newer"):
        load_checkpoint(newer / "last.pt")
    ckpt["format_version"] = "1.7"  # a newer minor only adds keys: it loads
    save_checkpoint(newer / "last.pt", ckpt)
    assert load_checkpoint(newer / "last.pt")["step"] == 4


# ---------------------------------------------------------------- --init (fine-tuning)

def test_init_starts_from_the_checkpoints_weights_with_a_fresh_optimizer(run, shards, tmp_path, capsys):
    """--init: the first step's weights are the checkpoint's (a learning rate of ~0 keeps them), the
    step count and schedule start at 0, and the resolved path is recorded; a fresh run differs."""
    tuned, fresh = tmp_path / "tuned", tmp_path / "fresh"
    still = ["--steps", "2", "--lr", "1e-12", "--seed", "9"]
    assert train_run(shards, tuned, *still, "--init", str(run / "best.pt")) == 0
    assert train_run(shards, fresh, *still) == 0
    source = torch.load(run / "best.pt", weights_only=True)
    got, other = (torch.load(p / "last.pt", weights_only=True) for p in (tuned, fresh))
    assert got["step"] == 2 and got["train_config"]["init"] == str((run / "best.pt").resolve())
    floats = [k for k, t in source["model_state"].items() if t.is_floating_point() and "running" not in k]
    assert all(torch.allclose(got["model_state"][k], source["model_state"][k], atol=1e-6) for k in floats)
    assert not all(torch.allclose(other["model_state"][k], source["model_state"][k], atol=1e-6) for k in floats)
    capsys.readouterr()  # the trainings above may warn that a 2-step network has not learned the graspable class
    assert train_run(shards, tmp_path / "x", "--init", str(tmp_path / "no.pt")) == 2
    assert "--init" in one_line(capsys) and not (tmp_path / "x").exists()
    assert train_run(shards, tmp_path / "y", "--steps", "1", "--preset", "full", "--init", str(run / "best.pt")) == 2
    assert "preset" in one_line(capsys)
    alone = tmp_path / "alone"
    alone.mkdir()
    (alone / "best.pt").write_bytes((run / "best.pt").read_bytes())
    before = (alone / "best.pt").read_bytes()
    assert train_run(shards, alone, "--steps", "1", "--init", str(alone / "best.pt")) == 2
    assert "rewrites" in one_line(capsys) and (alone / "best.pt").read_bytes() == before
    assert sorted(p.name for p in alone.iterdir()) == ["best.pt"]
    prov = {"command": "c", "data_seed": 0, "commit": "c", "software_version": "0", "created": "2026-12-24"}
    both = export_weights(run / "last.pt", tmp_path / "both.pt", prov, members=[run / "best.pt"])
    assert train_run(shards, tmp_path / "z", "--steps", "1", "--init", str(both)) == 2
    assert "an ensemble of 2 networks" in one_line(capsys) and not (tmp_path / "z").exists()


# ---------------------------------------------------------------- bad input: one line, exit 2

@pytest.mark.parametrize("case", ["no-shard", "not-a-shard", "odd-balanced", "run-exists", "no-run", "one-object"])
def test_bad_train_input_isone_line(case, shards, run, tmp_path, capsys):
    fresh = str(tmp_path / "new")
    one = tmp_path / "one.zarr"
    if case == "one-object":
        write_shard(one, (synthetic_episode(i, seed=3, size=SIZE, traj_len=2) for i in range(0, 70, 7)),  # all box-0
                    SIZE)
    argv = {"no-shard": ["--data", str(tmp_path / "missing.zarr"), "--out", fresh],
            "not-a-shard": ["--data", str(tmp_path), "--out", fresh],
            "odd-balanced": ["--data", *shards, "--out", fresh, "--balanced", "--batch", "3"],
            "run-exists": ["--data", *shards, "--out", str(run)],
            "no-run": ["--out", fresh, "--resume"],
            "one-object": ["--data", str(one), "--out", fresh]}[case]
    capsys.readouterr()
    assert main(["train", *argv, "--steps", "1", "--no-progress"]) == 2
    message = one_line(capsys)
    assert {"no-shard": "missing.zarr", "not-a-shard": "shard", "odd-balanced": "even",
            "run-exists": "--resume", "no-run": "no last.pt", "one-object": "two objects"}[case] in message
    assert not (tmp_path / "new" / "last.pt").exists()


# ---------------------------------------------------------------- metrics, devices

def test_segment_distance_and_grasp_score_by_hand():
    # angle 0 closes along +x: the segment runs vertically through (10, 10), rows 7..13
    assert segment_distance(10, 13, 10, 10, 0.0) == 0
    assert segment_distance(10, 15, 10, 10, 0.0) == pytest.approx(2)
    assert segment_distance(12, 10, 10, 10, 0.0) == pytest.approx(2)
    assert segment_distance(13, 10, 10, 10, math.pi / 2) == 0  # closing along +y: the segment is horizontal
    s = TrainingSample(None, None, 10, 10, 2 * math.pi / 16 * 3, 1)
    assert grasp_score(8, 11, 3, s, radius=1) == (True, True, True)  # 2.2 px along the segment
    assert grasp_score(8, 11, 11, s, radius=1) == (True, True, False)  # k + 8: the same grasp, fingers swapped
    assert grasp_score(8, 11, 4, s, radius=1) == (True, False, False)
    assert grasp_score(10, 12, 3, s, radius=1) == (False, False, False)  # 1.8 px across it
    assert grasp_score(20, 10, 3, s, radius=3) == (False, False, False)


def test_cpu_runs_without_autocast_and_cuda_is_refused_without_a_gpu():
    cpu = torch.device("cpu")
    assert amp_dtype("auto", cpu) is None and amp_dtype("off", cpu) is None
    with pytest.raises(mgdata.errors.DataError, match="needs CUDA"):
        amp_dtype("fp16", cpu)
    assert pick_device("cpu", DistEnv()) == cpu
    if not torch.cuda.is_available():
        assert pick_device("auto", DistEnv()) == cpu
        with pytest.raises(mgdata.errors.DataError, match="no CUDA"):
            pick_device("cuda", DistEnv())


# ---------------------------------------------------------------- DDP (gloo, 2 processes on the CPU)

def test_ddp_on_two_processes_takes_the_single_process_gradient_step(shards, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m",
           "metagrasp.cli", "train", "--data", *shards, "--out", str(out), "--steps", "1", "--device", "cpu",
           "--lr", "0.5", "--threads", "1", "--augment", "none", "--clip", *FAST]  # as the reference below
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert [r["step"] for r in _records(out)] == [1]  # rank 0 alone writes
    ckpt = torch.load(out / "last.pt", weights_only=True)
    assert len(ckpt["rng_ranks"]) == 2 and ckpt["step"] == 1
    # The reference: one process, the same first global batch, each rank's half through batch norm on
    # its own (as DDP runs it), the mean of the two losses, one SGD step.
    data = open_training_data(shards, batch=4)
    data.train.set_epoch(0)
    items = next(iter(data.train))
    torch.manual_seed(0)
    model = ModelConfig.from_preset("small", "metagrasp", input_size=SIZE).build()
    losses = []
    for r in range(2):
        x, t, w = data.batch_to({k: items[k][r::2] for k in ("image", "cls", "weight")}, torch.device("cpu"))
        losses.append(model_loss(model, model(x), t, w))
    loss = (losses[0] + losses[1]) / 2
    loss.backward()
    assert _records(out)[0]["loss"] == pytest.approx(loss.item(), rel=1e-5)
    with torch.no_grad():
        for name, p in model.named_parameters():
            assert torch.allclose(p - 0.5 * p.grad, ckpt["model_state"][name], atol=1e-6), name


# ---------------------------------------------------------------- layering

def test_mgmodel_cli_imports_no_torch_and_mgmodel_no_mgrobot():
    code = ("import sys; import mgmodel.cli; assert 'torch' not in sys.modules, 'torch'; "
            "import mgmodel.trainer, mgmodel.checkpoint, mgmodel.loader, mgmodel.predict; "
            "bad = [m for m in sys.modules if m.startswith('mgrobot')]; assert not bad, bad")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-1000:]


def test_train_prints_progress_lines_when_its_output_is_a_log_file(shards, tmp_path):
    """A logged run (stderr not a terminal) is not silent: a line every --log-every steps and one at the end."""
    from helpers import cli

    proc = cli("train", "--data", *shards, "--out", str(tmp_path / "r"), "--batch", "4", "--predict-episodes", "1",
               "--steps", "5", "--log-every", "2", "--threads", "1", check=0)
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("train metagrasp: step")]
    assert [ln.split(",")[0] for ln in lines] == [f"train metagrasp: step {s}" for s in
                                                  ("2/5 (40 %)", "4/5 (80 %)", "5/5 (100 %)")], proc.stderr
    assert "samples/s" in lines[0] and "loss " in lines[0] and "eta " in lines[0]
    assert "\r" not in proc.stderr  # no tqdm bar in a log file
    last = _records(tmp_path / "r", "val")[-1]  # a network that calls no held-out graspable pixel graspable is flagged
    assert ("has not learned the graspable class" in proc.stderr) == (last["acc_graspable"] == 0), proc.stderr
    quiet = cli("train", "--data", *shards, "--out", str(tmp_path / "q"), "--batch", "4", "--predict-episodes", "1",
                "--steps", "2", "--log-every", "1", "--threads", "1", "--no-progress", check=0)
    assert "step 1" not in quiet.stderr
