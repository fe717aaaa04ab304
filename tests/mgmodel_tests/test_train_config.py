"""train's options: the recipe's settings by default, a checkpoint's own settings on --resume (the
old defaults for fields it predates), RUN/config.json written and read back by --config."""

from __future__ import annotations

import json

import pytest
import torch

from helpers import main_code
from runs import train_run
from metagrasp.recipe import train_settings
from mgmodel.trainer import TrainConfig
from mgmodel.trainer.config import UNRECORDED

pytestmark = pytest.mark.usefixtures("one_thread")

#: The defaults before they became the recipe's: what a run trained then used.
OLD = ["--lr", "0.001", "--momentum", "0", "--clip", "--augment", "none", "--crop", "0"]


def test_a_plain_train_trains_as_the_recipe_does():
    cfg = TrainConfig(out="run", data=("a.zarr",)).resolved()
    assert (cfg.arch, cfg.preset, cfg.augment, cfg.crop, cfg.lr, cfg.momentum, cfg.clip) == (
        "metagrasp", "small", "random", 128, 0.01, 0.9, False)
    assert TrainConfig(out="run", data=("a.zarr",), arch="mag-bg").resolved().reduction == "weight"
    assert "--lr" not in train_settings() and "--momentum" not in train_settings()  # nothing the defaults say


def test_a_checkpoint_lacking_a_field_resumes_with_that_fields_old_default():
    stored = TrainConfig(out="run", data=("a.zarr",), lr=0.001, momentum=0.0).resolved().to_dict()
    for name in ("crop", "augment", "clip", "input"):  # trained before these fields existed
        del stored[name]
    cfg = TrainConfig(out="run", resume=True).resolved(stored)
    assert (cfg.crop, cfg.augment, cfg.clip, cfg.input, cfg.lr, cfg.momentum) == (0, "none", True, "rgb", 0.001, 0.0)
    assert all(getattr(cfg, k) == v for k, v in UNRECORDED.items() if k not in stored)
    with pytest.raises(Exception, match="--crop 128 differs from the checkpoint's 0"):
        TrainConfig(out="run", resume=True, crop=128).resolved(stored)


def test_config_json_records_the_run_and_loads_back(shards, tmp_path, capsys):
    old, again = tmp_path / "old", tmp_path / "again"
    assert train_run(shards, old, "--steps", "2", *OLD) == 0
    written = json.loads((old / "config.json").read_text())
    assert {k: written[k] for k in ("lr", "momentum", "clip", "augment", "crop")} == {
        "lr": 0.001, "momentum": 0.0, "clip": True, "augment": "none", "crop": 0}
    assert set(written) >= set(TrainConfig.__dataclass_fields__) - {"out"}
    # a checkpoint written before crop and augment existed: resumed, it keeps what it was trained with
    ckpt = torch.load(old / "last.pt", weights_only=True)
    del ckpt["train_config"]["crop"], ckpt["train_config"]["augment"]
    torch.save(ckpt, old / "last.pt")
    assert train_run(shards, old, "--steps", "3", "--resume") == 0
    resumed = json.loads((old / "config.json").read_text())
    assert (resumed["crop"], resumed["augment"], resumed["lr"], resumed["steps"]) == (0, "none", 0.001, 3)
    assert train_run(shards, again, "--config", str(old / "config.json")) == 0
    session = {"out": None, "resume": None}  # where and how each command ran
    assert {**json.loads((again / "config.json").read_text()), **session} == {**resumed, **session}
    capsys.readouterr()
    (tmp_path / "bad.json").write_text(json.dumps({"lr": 0.1, "colour": 1}))
    assert train_run(shards, tmp_path / "x", "--config", str(tmp_path / "bad.json")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown keys colour" in err


@pytest.mark.slow
def test_augmented_shards_train_unaugmented_by_default(shards, tmp_path):
    augmented = tmp_path / "augmented.zarr"
    assert main_code(["augment", shards[0], str(augmented)]) == 0
    assert train_run([str(augmented)], tmp_path / "run", "--steps", "1") == 0
    assert json.loads((tmp_path / "run" / "config.json").read_text())["augment"] == "none"
