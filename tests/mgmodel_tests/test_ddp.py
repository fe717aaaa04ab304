"""Multi-process training: torchrun with gloo on the CPU, from the same shards as a one-process run."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from helpers import REPO, python_env

# whole images, no augmentation, the clipped loss (the settings the tolerances were set on): both runs see
# the same pixels, so their losses can be compared
ARGS = ["--batch", "8", "--predict-episodes", "1", "--threads", "1", "--no-progress", "--lr", "0.01",
        "--augment", "none", "--crop", "0", "--clip"]


def _train(nproc: int, out, *extra) -> subprocess.CompletedProcess:
    head = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(nproc)] \
        if nproc > 1 else [sys.executable]
    env = {**python_env(), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([*head, "-m", "metagrasp.cli", "train", "--out", str(out), *extra], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def _losses(run) -> tuple[list[float], list[float]]:
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    return [r["loss"] for r in lines if r["kind"] == "train"], [r["val_loss"] for r in lines if r["kind"] == "val"]


@pytest.mark.slow  # ≈ 60 s of CPU: four torchrun trainings; test_trainer checks one DDP step in the default tier
@pytest.mark.skipif(not hasattr(os, "fork"), reason="torchrun's gloo group on a POSIX machine")
def test_two_process_training_agrees_with_one_process_and_resumes_exactly(shards, tmp_path):
    """Same global batch (8 = 2 × 4): the runs differ only by batch norm's per-rank statistics (SyncBatchNorm
    needs CUDA), so the first loss — before any update — agrees within 5 % and every held-out evaluation
    within 10 %; a DDP run stopped at step 6 and resumed to 12 is the straight 12-step run bit for bit."""
    data = ["--data", *shards]
    one, two, cut = tmp_path / "one", tmp_path / "two", tmp_path / "cut"
    _train(1, one, *data, *ARGS, "--steps", "12", "--eval-every", "6")
    proc = _train(2, two, *data, *ARGS, "--steps", "12", "--eval-every", "6")
    assert proc.stdout.count("step 12: val_loss") == 1, proc.stdout  # rank 0 alone reports
    (train1, val1), (train2, val2) = _losses(one), _losses(two)
    assert len(train1) == len(train2) == 12 and len(val1) == len(val2) == 2
    assert abs(train2[0] - train1[0]) / train1[0] < 0.05, (train1[0], train2[0])
    for a, b in zip(val1, val2):
        assert abs(a - b) / a < 0.10, (val1, val2)
    assert train2 != train1  # two processes really ran (per-rank batch norm tells them apart)

    _train(2, cut, *data, *ARGS, "--steps", "6", "--eval-every", "6")
    _train(2, cut, "--resume", "--steps", "12", "--no-progress")
    assert _losses(cut) == _losses(two)
