"""Fixtures of the model tests: the shards and the short run that training and predict tests both read."""

from __future__ import annotations

import pytest

from runs import make_shards, train_run


@pytest.fixture(scope="session")
def shards(tmp_path_factory):
    return make_shards(tmp_path_factory.mktemp("shards"))


@pytest.fixture(scope="session")
def run(shards, tmp_path_factory):
    """A 4-step run with an evaluation at step 2: last.pt, best.pt, metrics.jsonl, curves.png."""
    out = tmp_path_factory.mktemp("runs") / "run"
    assert train_run(shards, out, "--steps", "4", "--eval-every", "2") == 0
    return out
