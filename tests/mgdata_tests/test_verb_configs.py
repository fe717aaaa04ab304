"""``--config`` on augment and export: the options come from a JSON file, the flags given beside it
win, and an unknown key or a value out of bounds is one line before anything is written."""

from __future__ import annotations

import json

import pytest
import zarr

from helpers import main_code, write_shard
from mgdata.episode.synthetic import synthetic_episode


@pytest.fixture(scope="module")
def shard(tmp_path_factory):
    path = tmp_path_factory.mktemp("configs") / "s.zarr"
    write_shard(path, [synthetic_episode(i, seed=5, size=32) for i in range(3)], size=32, block=4)
    return path


def test_augment_takes_its_config_and_a_given_flag_wins(shard, tmp_path):
    config = tmp_path / "augment.json"
    config.write_text(json.dumps({"block": 8, "codec": "zstd", "workers": 1}))
    dest = tmp_path / "aug.zarr"
    assert main_code(["augment", str(shard), str(dest), "--config", str(config), "--codec", "lz4"]) == 0
    meta = (dest / "image" / "zarr.json").read_text()
    assert '"cname": "lz4"' in meta and "zstd" not in meta  # the flag beat the file
    assert zarr.open_array(str(dest / "image"), mode="r").shards[0] == 8  # the file's block, not the default 64


@pytest.mark.parametrize("doc, says", [({"block": 8, "colour": "red"}, "unknown keys colour"),
                                       ({"block": 0}, "--block: must be ≥ 1, got 0"),
                                       ({"block": 8.5}, "--block: 8.5 is not a whole number")])
def test_augment_refuses_a_bad_config_in_one_line(shard, tmp_path, capsys, doc, says):
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    dest = tmp_path / "aug.zarr"
    assert main_code(["augment", str(shard), str(dest), "--config", str(tmp_path / "bad.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says in err and not dest.exists()


def test_export_takes_its_config_and_a_given_flag_wins(shard, tmp_path, capsys):
    pytest.importorskip("pyarrow")
    config = tmp_path / "export.json"
    config.write_text(json.dumps({"png_level": 0}))
    sizes = {}
    for name, extra in (("file", []), ("flag", ["--png-level", "9"]), ("both", ["--png-level", "9"])):
        argv = [*(["--config", str(config)] if name != "flag" else []), *extra]
        assert main_code(["export", "lerobot", str(shard), str(tmp_path / name), *argv]) == 0
        sizes[name] = sum(p.stat().st_size for p in (tmp_path / name / "data").rglob("*.parquet"))
    assert sizes["both"] == sizes["flag"] < sizes["file"]  # level 9 given beside the file's level 0 wins
    capsys.readouterr()
    config.write_text(json.dumps({"png_level": 12}))
    assert main_code(["export", "lerobot", str(shard), str(tmp_path / "bad"), "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--png-level: 12 is outside 0..9" in err and not (tmp_path / "bad").exists()


def test_a_bad_augment_flag_is_one_line(tmp_path, capsys):
    assert main_code(["augment", "a.zarr", str(tmp_path / "b.zarr"), "--block", "x"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--block" in err and "'x' is not a whole number" in err
