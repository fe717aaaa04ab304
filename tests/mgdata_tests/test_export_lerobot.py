"""metagrasp export lerobot: a collection folder as a LeRobot v3.0 dataset, read back by LeRobot's own reader.

The reader runs in its own environment (``.venv-lerobot``, made by ``tools/setup.sh``: lerobot-dataset
0.4.4 with CPU torch), offline; the dataset it loads is compared with the source episodes there
and here. Its own stats code is run on the exported frames, and its own writer writes the same
features, so the files are checked against what LeRobot itself produces.
"""

from __future__ import annotations

import json
import os
import subprocess
import textwrap

import numpy as np
import pytest

from helpers import REPO, cli, wait_for, write_log, write_shard
from metagrasp.cli import main
from mgdata.export import ACTION_NAMES, IMAGE_FEATURES, RECORD_FEATURE, read_lerobot
from mgdata.episode.records import episodes_equal
from mgdata.episode.synthetic import synthetic_episode

LEROBOT_PY = REPO / ".venv-lerobot" / "bin" / "python"
SIZE = 64
N = 50

#: Run by the LeRobot environment's python: ROOT OUT.npz REF. Loads ROOT with LeRobotDataset offline,
#: dumps every frame, recomputes the stats with LeRobot's code, writes two episodes of the same
#: features with LeRobot's own writer into REF and prints what to compare as JSON.
READER = textwrap.dedent('''
    import json, sys, tempfile
    from pathlib import Path
    import numpy as np
    import torch

    # PyPI's torchvision is a CUDA build whose C ops cannot load beside CPU torch; its import then
    # fails registering fakes for two of them. LeRobot's reader uses only its pure-Python transforms,
    # so the two schemas are declared (never called) for the import to complete.
    _tv = torch.library.Library("torchvision", "DEF")
    _tv.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    _tv.define("qnms(Tensor qdets, Tensor scores, float iou_threshold) -> Tensor")

    import pyarrow.parquet as pq
    from PIL import Image
    from ledataset.datasets.compute_stats import aggregate_stats, compute_episode_stats
    from ledataset.datasets.lerobot_dataset import CODEBASE_VERSION, LeRobotDataset
    from ledataset.datasets.utils import DEFAULT_FEATURES, load_stats, unflatten_dict

    root, out, ref = sys.argv[1], sys.argv[2], sys.argv[3]
    ds = LeRobotDataset("local/metagrasp", root=root)
    keys, images = list(ds.features), ds.meta.image_keys
    frames = {k: [] for k in keys + ["task"]}
    for i in range(len(ds)):
        item = ds[i]
        for k in keys + ["task"]:
            v = item[k]
            if isinstance(v, str):
                frames[k].append(v)
            elif k in images:
                frames[k].append((v.numpy() * 255).round().astype(np.uint8).transpose(1, 2, 0))
            else:
                frames[k].append(v.numpy())
    arrays = {k: np.array(v) if isinstance(v[0], str) else np.stack(v) for k, v in frames.items()}
    np.savez(out, **arrays)

    rows = pq.read_table(sorted(Path(root, "meta", "episodes").glob("*/*.parquet"))).to_pylist()
    ours = [unflatten_dict({k[6:]: np.array(v) for k, v in r.items() if k.startswith("stats/")}) for r in rows]
    diff, tmp = {}, Path(tempfile.mkdtemp())
    def buffer(e):
        buf = {}
        for k, ft in ds.features.items():
            if ft["dtype"] == "image":
                Image.fromarray(arrays[k][e]).save(tmp / f"{e}-{k}.png")
                buf[k] = [str(tmp / f"{e}-{k}.png")]
            elif ft["dtype"] == "string":
                buf[k] = [str(arrays[k][e])]
            else:
                buf[k] = np.stack([arrays[k][e]]) if k not in DEFAULT_FEATURES else arrays[k][e:e + 1].reshape(-1)
        return buf
    for e in range(min(5, len(ds))):
        for k, d in compute_episode_stats(buffer(e), ds.features).items():
            for s, v in d.items():
                if not (k in images and s == "std"):  # LeRobot squares uint8 pixels there, which wraps
                    key = f"episode/{k}/{s}"
                    diff[key] = max(diff.get(key, 0.0), float(np.max(np.abs(np.asarray(v, float) - ours[e][k][s]))))
    written = load_stats(Path(root))
    for k, d in aggregate_stats(ours).items():
        for s, v in d.items():
            diff[f"aggregate/{k}/{s}"] = float(np.max(np.abs(np.asarray(v, float) - written[k][s])))

    own = {k: ft for k, ft in ds.features.items() if k not in DEFAULT_FEATURES}
    theirs = LeRobotDataset.create("local/ref", fps=ds.fps, features=own, root=ref, use_videos=False)
    for e in range(2):
        frame = {k: (arrays[k][e] if k in images else str(arrays[k][e]) if own[k]["dtype"] == "string"
                     else arrays[k][e].reshape(own[k]["shape"])) for k in own}
        theirs.add_frame({**frame, "task": str(arrays["task"][e])})
        theirs.save_episode()
    theirs.finalize()
    def schema(path):
        return [(f.name, str(f.type)) for f in pq.read_schema(path)]
    print(json.dumps({
        "codebase_version": CODEBASE_VERSION, "episodes": ds.num_episodes, "frames": len(ds), "fps": ds.fps,
        "tasks": list(ds.meta.tasks.index), "image_keys": images,
        "episode_rows": [{k: int(ep[k]) for k in ("episode_index", "length", "dataset_from_index",
                                                  "dataset_to_index")} for ep in ds.meta.episodes],
        "stats_diff": diff,
        "schemas": {name: [schema(Path(r, name)) for r in (root, ref)] for name in (
            "data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet", "meta/tasks.parquet")},
        "info": [json.loads(Path(r, "meta", "info.json").read_text()) for r in (root, ref)],
        "stats_keys": [sorted(json.loads(Path(r, "meta", "stats.json").read_text())) for r in (root, ref)],
    }))
''')


def collection(root, n: int = N, workers: int = 2) -> list:
    """A collection folder as ``collect`` leaves it (manifest, one shard and one MCAP part per worker)."""
    root.mkdir(parents=True)
    per = n // workers
    episodes = []
    for w in range(workers):
        eps = [synthetic_episode(w * per + i, seed=w, size=SIZE, realistic=True, shard=f"shard-{w:03d}")
               for i in range(per)]
        write_shard(root / f"shard-{w:03d}.zarr", eps, size=SIZE)
        write_log(root / f"shard-{w:03d}.part-000.mcap", eps)
        episodes += eps
    (root / "collect.json").write_text(json.dumps({
        "software_version": "0.1.0", "config": {"workers": workers, "samples": n},
        "sessions": [{"started": "2026-01-01T00:00:00+00:00", "episodes": n}]}))
    return episodes


def read_with_lerobot(dst, tmp_path) -> tuple[dict, dict]:
    if not LEROBOT_PY.exists():
        pytest.skip(f"{LEROBOT_PY} is absent: LeRobot's reader environment is made by `bash tools/setup.sh`")
    hf = tmp_path / "hf"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HOME": str(hf), "HF_LEROBOT_HOME": str(hf / "lerobot"),
           "HF_DATASETS_CACHE": str(hf / "datasets"), "TQDM_DISABLE": "1"}
    env.pop("PYTHONPATH", None)
    out = tmp_path / "read.npz"
    proc = subprocess.run([str(LEROBOT_PY), "-c", READER, str(dst), str(out), str(tmp_path / "ref")], env=env,
                          capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads(proc.stdout.strip().splitlines()[-1]), dict(np.load(out))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("export")
    episodes = collection(tmp / "data")
    proc = cli("export", "lerobot", tmp / "data", tmp / "lerobot", check=0)
    assert f"wrote {N} episodes ({N} frames, 1 data files" in proc.stdout
    return episodes, tmp / "lerobot"


def test_lerobots_own_reader_loads_the_export_offline_with_the_source_values(exported, tmp_path):
    episodes, dst = exported
    got, frames = read_with_lerobot(dst, tmp_path)
    assert got["codebase_version"] == "v3.0" and got["episodes"] == N and got["frames"] == N and got["fps"] == 1
    assert got["tasks"] == ["grasp the object"] and list(frames["task"]) == ["grasp the object"] * N
    assert got["image_keys"] == list(IMAGE_FEATURES)
    assert got["episode_rows"] == [{"episode_index": i, "length": 1, "dataset_from_index": i,
                                    "dataset_to_index": i + 1} for i in range(N)]
    assert frames["episode_index"].tolist() == frames["index"].tolist() == list(range(N))
    assert frames["frame_index"].tolist() == [0] * N and frames["timestamp"].tolist() == [0.0] * N
    for i, ep in enumerate(episodes):
        g = ep.grasp
        for key, name in IMAGE_FEATURES.items():
            img = frames[key][i]
            if name.endswith("mask"):
                assert np.array_equal(img, np.repeat(getattr(ep, name)[..., None] * np.uint8(255), 3, axis=2)), key
            else:
                assert np.array_equal(img, getattr(ep, name)), key
        want = np.array([g.u, g.v, g.angle_index, g.angle, g.width, *g.world_point, g.approach_height], np.float32)
        assert np.array_equal(frames["action"][i], want) and len(want) == len(ACTION_NAMES)
        assert frames["next.reward"][i].item() == float(g.success)  # a (1,) feature reads as a scalar
        assert frames["next.success"][i].item() is g.success and frames["next.done"][i].item() is True
        assert frames["metagrasp.episode_id"][i].item() == ep.episode_id
        assert json.loads(str(frames[RECORD_FEATURE][i])) == ep.meta()
    # LeRobot's own stats code on the exported frames gives the stats the export wrote
    assert len(got["stats_diff"]) > 100
    assert max(got["stats_diff"].values()) < 1e-9, sorted(got["stats_diff"].items(), key=lambda kv: -kv[1])[:5]
    # LeRobot's own writer, given the same features and frames, writes the same columns and types
    for name, (ours, theirs) in got["schemas"].items():
        assert ours == theirs, name
    ours, theirs = got["info"]
    for key in ("total_episodes", "total_frames", "splits"):
        ours.pop(key), theirs.pop(key)
    assert ours == theirs
    assert got["stats_keys"][0] == got["stats_keys"][1]


def test_the_round_trip_back_is_bit_exact(exported):
    episodes, dst = exported
    back = list(read_lerobot(dst))
    assert len(back) == N and all(episodes_equal(a, b) for a, b in zip(episodes, back))


def test_the_output_policy_and_bad_inputs_are_one_line(exported, tmp_path, capsys):
    episodes, dst = exported
    src = dst.parent / "data"
    before = sorted(p.name for p in dst.rglob("*"))

    def refused(*args) -> str:
        assert main(["export", "lerobot", *map(str, args)]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1, err
        return err

    assert "exists; pass --force" in refused(src, dst)
    assert "is the input" in refused(src, src / "inside") and not (src / "inside").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    log = src / "shard-001.part-000.mcap"  # an MCAP part alone: 25 episodes
    for force in ((), ("--force",)):  # an empty folder is no dataset to protect; a written one needs --force
        assert main(["export", "lerobot", str(log), str(empty), *force]) == 0
        assert "wrote 25 episodes" in capsys.readouterr().out
    assert [e.episode_id for e in read_lerobot(empty)] == [e.episode_id for e in episodes[25:]]
    assert "already used by an earlier input" in refused(src, log, tmp_path / "twice")  # the part repeats ids
    other = tmp_path / "other.zarr"
    write_shard(other, [synthetic_episode(900, size=32)], size=32)
    assert "a LeRobot dataset has one image shape per feature" in refused(log, other, tmp_path / "mixed")
    assert not (tmp_path / "twice").exists() and not (tmp_path / "mixed").exists()
    assert not list(tmp_path.glob(".mixed*")) and sorted(p.name for p in dst.rglob("*")) == before
    assert "no such file or folder" in refused(tmp_path / "missing", tmp_path / "x")


def test_a_killed_export_leaves_no_dataset_and_the_next_run_clears_its_temporary(python_child, tmp_path):
    src = tmp_path / "big.zarr"
    write_shard(src, (synthetic_episode(i, size=SIZE, realistic=True) for i in range(200)), size=SIZE)
    dst = tmp_path / "lerobot"
    proc = python_child("-m", "metagrasp.cli", "export", "lerobot", str(src), str(dst), stderr=subprocess.PIPE)
    wait_for(proc, lambda: any(tmp_path.glob(".lerobot.tmp-*/data/chunk-000/file-000.parquet")), 120, "the export")
    proc.kill()
    proc.wait()
    assert not dst.exists() and list(tmp_path.glob(".lerobot.tmp-*"))
    cli("export", "lerobot", src, dst, check=0)
    assert not list(tmp_path.glob(".lerobot.tmp-*")) and len(list(read_lerobot(dst))) == 200


@pytest.mark.slow
@pytest.mark.sim
def test_a_collected_50_episode_folder_exports_and_loads_in_lerobot(tmp_path):
    from mgdata.datasets.dataset import expand_inputs
    from mgdata.formats import iter_episodes

    data = tmp_path / "data"
    cli("collect", "--objects", "train", "--samples", "50", "--workers", "2", "--profile", "fast", "--out", data,
        check=0, timeout=600)
    cli("export", "lerobot", data, tmp_path / "lerobot", check=0)
    got, frames = read_with_lerobot(tmp_path / "lerobot", tmp_path)
    source = list(iter_episodes(expand_inputs([data])))
    assert got["episodes"] == len(source) == len(frames["index"]) >= 50
    assert max(got["stats_diff"].values()) < 1e-9
    for i, ep in enumerate(source):
        assert np.array_equal(frames["observation.images.pre_rgb"][i], ep.pre_rgb)
        assert np.array_equal(frames["observation.images.post_mask"][i][..., 0] > 127, ep.post_mask)
        assert frames["next.success"][i].item() is ep.grasp.success
        assert json.loads(str(frames[RECORD_FEATURE][i])) == ep.meta()
