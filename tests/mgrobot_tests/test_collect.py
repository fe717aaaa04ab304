"""The collector: exact, valid, deterministic shards and logs; kill and --resume; the CLI's refusals.

Real SAPIEN workers (spawned processes). Small images and sample counts keep the file under a
minute and a half on two cores; most of it is each worker process's first render.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.sim

from metagrasp.cli import main  # noqa: E402
from mgdata.files.lock import LOCK_FILE  # noqa: E402
from mgdata.mcap import McapReader, mcap_summary  # noqa: E402
from mgdata.episode.records import IMAGE_FIELDS, episodes_equal  # noqa: E402
from mgdata.zarr import COLUMNS, ZarrShard  # noqa: E402
from mgrobot.collect import COLLECT_FILE, CollectConfig, collect  # noqa: E402

from helpers import cli as run_cli  # noqa: E402
from helpers import logged_count  # noqa: E402

N, WORKERS, SIZE, BLOCK, SEED = 80, 2, 96, 8, 5
FLAGS = ["--samples", str(N), "--workers", str(WORKERS), "--image-size", str(SIZE), "--block", str(BLOCK),
         "--seed", str(SEED)]


def config(out: Path) -> CollectConfig:
    return CollectConfig(samples=N, workers=WORKERS, image_size=SIZE, block=BLOCK, seed=SEED, out=str(out))


def cli(*args: str) -> subprocess.CompletedProcess:
    return run_cli("collect", *args, timeout=120)


def read_logs(path: Path) -> list:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a killed session's part is truncated by design
        return list(McapReader(path).episodes())


def check_run(out: Path) -> tuple[list[ZarrShard], list]:
    """Every shard and log part of ``out`` is valid and together they hold ids 0..N-1 exactly once."""
    cfg = config(out)
    shards = [ZarrShard(out / f"shard-{w:03d}.zarr") for w in range(WORKERS)]
    episodes = []
    for w, shard in enumerate(shards):
        ids = cfg.worker_ids(w)
        assert len(shard) == len(ids) and shard.episode_ids().tolist() == list(ids)
        assert shard.attrs["collector"]["worker"] == w and shard.attrs["collector"]["seed"] == SEED
        from_shard = list(shard.iter_episodes())  # each one schema-checked on the way in
        logged = [e for part in sorted(out.glob(f"shard-{w:03d}.part-*.mcap")) for e in read_logs(part)]
        assert [e.episode_id for e in logged] == list(ids)  # the logs hold the same ids, once each
        for a, b in zip(from_shard, logged, strict=True):
            assert episodes_equal(a, b), f"episode {a.episode_id}: the shard and the log differ"
            assert a.trainable and a.shard == f"shard-{w:03d}" and a.collector == "cgs"
        episodes += from_shard
    assert sorted(e.episode_id for e in episodes) == list(range(N))
    return shards, episodes


def live_group_members(pgid: int) -> list[int]:
    """Processes of group ``pgid`` that still run (zombies waiting for a reaper do not count)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] not in "ZX":
            pids.append(int(stat.parent.name))
    return pids


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same configuration collected twice."""
    outs = [tmp_path_factory.mktemp("collect") / name for name in ("a", "b")]
    return [(out, collect(config(out), show_progress=False)) for out in outs]


def test_collect_writes_exact_valid_shards_and_logs(runs):
    out, summary = runs[0]
    assert sorted(p.name for p in out.iterdir()) == [  # the lock file stays, unlocked, for the next run
        LOCK_FILE, COLLECT_FILE, "shard-000.part-000.mcap", "shard-000.zarr", "shard-001.part-000.mcap",
        "shard-001.zarr"]
    _, episodes = check_run(out)
    for part in out.glob("*.mcap"):
        assert mcap_summary(part)["truncated"] is False  # closed with its summary and footer
    labels = [e.label for e in episodes]
    assert summary.total("episodes") == N and summary.total("positives") == sum(labels)
    assert 0 < sum(labels) < N
    assert summary.total("trials") == N + summary.total("dropped_unconfirmed")
    record = json.loads((out / COLLECT_FILE).read_text())
    assert CollectConfig.from_dict({**record["config"], "out": str(out)}) == config(out)
    assert record["sessions"][-1]["episodes"] == N


def test_same_seed_gives_the_same_dataset(runs):
    (a, _), (b, _) = runs
    for w in range(WORKERS):
        sa, sb = ZarrShard(a / f"shard-{w:03d}.zarr"), ZarrShard(b / f"shard-{w:03d}.zarr")
        names = [*IMAGE_FIELDS, *COLUMNS]
        da, db = sa.block(0, len(sa), names), sb.block(0, len(sb), names)
        for name in names:
            assert np.array_equal(da[name], db[name]), f"shard {w}: {name} differs between two runs"
        for ma, mb in zip(sa.metas(), sb.metas(), strict=True):
            ma.pop("stamp_ns"), mb.pop("stamp_ns")  # wall-clock time of the recording
            assert ma == mb


@pytest.mark.slow
def test_killed_collect_resumes_to_the_exact_dataset(tmp_path, runs, python_child):
    out = tmp_path / "killed"
    with open(tmp_path / "collect.log", "w") as log:  # the session's own group: teardown kills what is left of it
        proc = python_child("-m", "metagrasp.cli", "collect", *FLAGS, "--out", out, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + 90
        while logged_count(out) < 3 * BLOCK and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert proc.poll() is None, "the collection ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)  # the parent only: its workers must follow it by themselves
        proc.wait(timeout=30)
        deadline = time.monotonic() + 15
        while live_group_members(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not live_group_members(proc.pid), "workers outlived the killed collect command"
    committed = sum(len(ZarrShard(p)) for p in out.glob("*.zarr") if (p / "zarr.json").exists())
    assert committed < N

    done = cli("--out", str(out), "--resume")
    assert done.returncode == 0, done.stderr
    assert f"collected {N} episodes" in done.stdout
    shards, episodes = check_run(out)
    parts = len(list(out.glob("*.mcap")))
    assert WORKERS < parts <= 2 * WORKERS  # a new part for each worker that had work left
    want = {e.episode_id: e for e in check_run(runs[0][0])[1]}
    for e in episodes:  # the same trials as the uninterrupted run of the same configuration
        w = want[e.episode_id]
        assert (e.label, e.grasp.u, e.grasp.v, e.grasp.angle_index) == (w.label, w.grasp.u, w.grasp.v,
                                                                          w.grasp.angle_index)
        assert np.array_equal(e.pre_rgb, w.pre_rgb)
    again = cli("--out", str(out), "--resume")  # nothing left to do: no new part, no new episode
    assert again.returncode == 0 and f"collected {N} episodes" in again.stdout
    assert len(list(out.glob("*.mcap"))) == parts


def test_existing_folder_needs_resume(runs):
    out, _ = runs[0]
    before = sorted((p.name, p.stat().st_mtime_ns) for p in out.iterdir())
    result = cli(*FLAGS, "--out", str(out))
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "--resume" in result.stderr and "Traceback" not in result.stderr
    assert sorted((p.name, p.stat().st_mtime_ns) for p in out.iterdir()) == before  # nothing touched


@pytest.mark.parametrize("args,says", [
    (["--samples", "0"], "--samples"),
    (["--samples", "many"], "--samples"),
    (["--workers", "3", "--samples", "2"], "--workers"),
    (["--collector", "greedy"], "--collector"),
    (["--profile", "turbo"], "--profile"),
    (["--image-size", "8"], "--image-size"),
    (["--objects", "no-such-set"], "no-such-set"),
    (["--pile", "1"], "--pile"),
    (["--policy", "network"], "--checkpoint"),
    (["--policy", "network", "--checkpoint", "no-such.pt"], "no-such.pt"),
    (["--checkpoint", "pretrained"], "only with --policy network"),
    (["--rule", "clear"], "only with --policy network"),
    (["--tta", "flip"], "only with --policy network"),
    ([], "--out"),
])
def test_bad_flags_are_one_line_errors(tmp_path, capsys, args, says):
    argv = ["collect", *args] + ([] if not args else ["--out", str(tmp_path / "new")])
    with pytest.raises(SystemExit) as exit_info:
        sys.exit(main(argv))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says in err
    assert not (tmp_path / "new").exists()


def test_resume_keeps_the_recorded_settings(runs, capsys):
    out, _ = runs[0]
    assert main(["collect", "--out", str(out), "--resume", "--seed", "6"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"seed={SEED}" in err


def test_a_failing_worker_is_one_line_and_stops_the_run(runs, tmp_path):
    out = tmp_path / "swapped"
    shutil.copytree(runs[0][0], out)
    shutil.rmtree(out / "shard-000.zarr")
    shutil.copytree(out / "shard-001.zarr", out / "shard-000.zarr")  # worker 0 finds worker 1's ids
    result = cli("--out", str(out), "--resume")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.count("\n") == 1 and "worker 0:" in result.stderr and "other settings" in result.stderr


def test_workers_split_the_ids_into_contiguous_ranges():
    cfg = CollectConfig(samples=10, workers=3)
    assert [cfg.worker_ids(w) for w in range(3)] == [range(0, 4), range(4, 7), range(7, 10)]
    assert CollectConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.slow
def test_pile_episodes_are_valid_deterministic_clutter(tmp_path):
    """--pile: every trial drops a fresh pile; the grasp is on one of its objects, listed first and
    tracked; masks cover the whole pile; the same configuration gives the same episodes."""
    shards = []
    for name in ("a", "b"):
        cfg = CollectConfig(samples=12, image_size=SIZE, block=4, seed=SEED, pile=5, out=str(tmp_path / name))
        assert collect(cfg, show_progress=False).total("episodes") == 12
        shards.append(ZarrShard(tmp_path / name / "shard-000.zarr"))
    episodes = list(shards[0].iter_episodes())
    assert [e.episode_id for e in episodes] == list(range(12))
    assert max(len(e.objects) for e in episodes) >= 3 and min(len(e.objects) for e in episodes) >= 1
    for e in episodes:
        g = e.grasp
        assert e.pre_mask[g.v, g.u]
        assert len({o.id for o in e.objects}) == len(e.objects)
        start = e.trajectory.object_pose[0]
        assert np.allclose(start[:3], e.objects[0].pose[:3], atol=1e-4)  # the aimed-at object is tracked
    import cv2

    pieces = [cv2.connectedComponents(e.pre_mask.astype(np.uint8))[0] - 1 for e in episodes]
    assert max(pieces) >= 2  # the mask is the pile's, not only the aimed-at object's
    for a, b in zip(episodes, shards[1].iter_episodes(), strict=True):
        assert np.array_equal(a.pre_rgb, b.pre_rgb)
        assert (a.grasp.u, a.grasp.v, a.label) == (b.grasp.u, b.grasp.v, b.label)


def test_on_policy_collection_grasps_where_the_network_points(tmp_path):
    """--policy network: every trial's grasp is the network's best on the image it saw (the shipped
    network, re-run here on the recorded pre-grasp image), labelled by CGS as usual, and the run
    records the policy and the checkpoint it ran."""
    import torch

    from mgmodel.infer import predict
    from mgmodel.pretrained import resolve
    from mgrobot.policy import load_model

    out = tmp_path / "on-policy"
    checkpoint = str(resolve("pretrained").resolve())
    cfg = CollectConfig(samples=6, image_size=SIZE, block=4, seed=SEED, policy="network", checkpoint=checkpoint,
                        out=str(out))
    assert collect(cfg, show_progress=False).total("episodes") == 6
    model, threads = load_model("pretrained"), torch.get_num_threads()
    torch.set_num_threads(1)  # the workers' thread count: the same sums, so the same argmax
    try:
        for e in ZarrShard(out / "shard-000.zarr").iter_episodes():
            pred = predict(model, e.pre_rgb, return_maps=False, depth=e.depth)  # the view's own depth
            assert (e.grasp.u, e.grasp.v, e.grasp.angle_index) == (pred.u, pred.v, pred.angle_index)
            assert e.trainable and e.collector == "cgs"
    finally:
        torch.set_num_threads(threads)
    recorded = json.loads((out / COLLECT_FILE).read_text())["config"]
    assert (recorded["policy"], recorded["checkpoint"]) == ("network", checkpoint)


def test_on_policy_collection_picks_with_the_evaluated_rule(tmp_path):
    """--tta flip --rule clear: the trials' grasps are the ones the headline evaluation would make —
    centred on the object (the clear rule), not always the plain argmax — and the run records both."""
    import torch

    from mgmodel.infer import predict
    from mgmodel.pretrained import resolve
    from mgrobot.policy import load_model

    out = tmp_path / "on-policy"
    cfg = CollectConfig(samples=8, image_size=SIZE, block=4, seed=SEED, policy="network", tta="flip", rule="clear",
                        checkpoint=str(resolve("pretrained").resolve()), out=str(out))
    assert collect(cfg, show_progress=False).total("episodes") == 8
    model, threads = load_model("pretrained"), torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        episodes = list(ZarrShard(out / "shard-000.zarr").iter_episodes())
        argmax = [predict(model, e.pre_rgb, return_maps=False, depth=e.depth) for e in episodes]
    finally:
        torch.set_num_threads(threads)
    assert all(e.pre_mask[e.grasp.v, e.grasp.u] for e in episodes)
    assert any((e.grasp.u, e.grasp.v, e.grasp.angle_index) != (p.u, p.v, p.angle_index)
               for e, p in zip(episodes, argmax, strict=True))
    recorded = json.loads((out / COLLECT_FILE).read_text())["config"]
    assert (recorded["tta"], recorded["rule"]) == ("flip", "clear")
    assert CollectConfig.from_dict({k: v for k, v in recorded.items() if k not in ("tta", "rule")}).rule == "argmax"


def test_resume_refuses_a_checkpoint_whose_content_changed(tmp_path, capsys):
    """The on-policy collection records its network's content hash, so the same path holding
    another network (a re-shipped ``pretrained``, a retrained run's best.pt) cannot be resumed into it."""
    import torch

    from mgmodel.pretrained import resolve

    checkpoint, out = tmp_path / "net.pt", tmp_path / "on-policy"
    shutil.copyfile(resolve("pretrained"), checkpoint)
    argv = ["collect", "--policy", "network", "--checkpoint", str(checkpoint), "--samples", "2", "--image-size",
            str(SIZE), "--seed", str(SEED), "--out", str(out)]
    assert main(argv) == 0
    recorded = json.loads((out / COLLECT_FILE).read_text())["config"]
    assert len(recorded["checkpoint_sha256"]) == 64
    capsys.readouterr()
    state = torch.load(checkpoint, weights_only=False)
    weights = state["model_state"]
    name = next(k for k, v in weights.items() if v.is_floating_point())
    weights[name] = weights[name] + 1e-3
    torch.save(state, checkpoint)
    before = sorted((p.name, p.stat().st_mtime_ns) for p in out.iterdir())
    assert main(["collect", "--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "checkpoint_sha256" in err
    assert sorted((p.name, p.stat().st_mtime_ns) for p in out.iterdir()) == before
