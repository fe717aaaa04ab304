"""Rerun recordings, read back with rerun-sdk's own RRD reader."""

import numpy as np
import pytest
from rerun.chunk import RrdReader

from mgdata.episode.synthetic import synthetic_episode
from mgrobot.replay.maps import trial_key
from mgrobot.replay.trials import replay
from mgrobot.replay.view import view

from helpers import cli


def entity_rows(path):
    rows = {}
    for chunk in RrdReader(str(path)).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def test_view_writes_every_entity(tmp_path):
    eps = [synthetic_episode(i, size=64) for i in range(5)]
    out = tmp_path / "view.rrd"
    assert view(eps, save=str(out)) == 5
    rows = entity_rows(out)
    for entity in ("/pre/rgb", "/pre/rgb/mask", "/pre/rgb/grasp", "/pre/rgb/centre", "/post/rgb", "/post/rgb/mask",
                   "/episode", "/episode/summary"):
        assert rows.get(entity, 0) >= 5, (entity, sorted(rows))


def test_view_limit(tmp_path):
    out = tmp_path / "v.rrd"
    assert view((synthetic_episode(i, size=32) for i in range(50)), save=str(out), limit=3) == 3
    assert entity_rows(out)["/pre/rgb"] == 3


@pytest.mark.sim
def test_replay_of_a_real_trial(tmp_path):
    from mgrobot.sim.gripper import Gripper
    from mgrobot.sim.layouts import place_object
    from mgrobot.sim.objects import object_set
    from mgrobot.sim.scene import GraspScene, SceneConfig
    from mgrobot.sim.trial import run_trial

    scene = GraspScene(SceneConfig(image_size=96))
    gripper = Gripper(scene)
    model = object_set("blocks")[0]
    obj = scene.set_object(model)
    rng = np.random.default_rng(4)
    place_object(scene, obj, rng)
    from mgdata.mcap import McapWriter, read_mcap

    with McapWriter(tmp_path / "trials.mcap") as w:
        for i in range(3):
            w.write(run_trial(scene, gripper, obj, rng, episode_id=i, stamp_ns=0, shard="eval-test"))
    eps = list(read_mcap(tmp_path / "trials.mcap"))  # replay what was recorded, not what is in memory
    assert len(eps) == 3 and all(len(e.trajectory.object_pose) for e in eps)
    out = tmp_path / "replay.rrd"
    maps = {trial_key(eps[0]): np.random.default_rng(0).random((16, 3, 96, 96)).astype(np.float32)}
    assert replay(eps, save=str(out), maps=maps) == 3
    rows = entity_rows(out)
    for ep in eps:
        base = f"/eval-test/trial_{ep.episode_id}"
        assert rows[f"{base}/gripper"] == len(ep.trajectory.t_ns)
        assert rows[f"{base}/objects/{model.id}/mesh"] == 1
        assert rows[f"{base}/objects/{model.id}"] == 1 + len(ep.trajectory.object_pose)
    maps_at = f"/eval-test/trial_{eps[0].episode_id}/affordance"
    assert rows[f"{maps_at}/angle_00"] == 1 and rows[f"{maps_at}/angle_15"] == 1
    assert not any(k.startswith(f"/eval-test/trial_{eps[1].episode_id}/affordance") for k in rows)

    from mgrobot.replay.frames import TILE, TrialRenderer, write_frames
    from mgrobot.replay.trials import object_models

    paths = write_frames(eps, tmp_path / "frames", maps, n_frames=7)
    assert [p.name for p in paths] == [f"eval-test_trial_{e.episode_id}.png" for e in eps]
    import cv2

    with_maps, without = cv2.imread(str(paths[0])), cv2.imread(str(paths[1]))
    assert with_maps.shape == (3 * (TILE + 4), 3 * (TILE + 4), 3) == without.shape  # 1 (+1 map) + 7 tiles, 3 a row
    assert without[-TILE:, -TILE:].min() == 255  # no map: the ninth tile stays blank
    renderer, models = TrialRenderer(), object_models(eps)
    n = len(eps[0].trajectory.t_ns)
    start, grasping, end = renderer.frames(eps[0], models, [0, n // 2, n - 1])
    assert (np.abs(start.astype(int) - grasping).max(-1) > 30).sum() > 100  # the gripper came down
    assert np.array_equal(renderer.frames(eps[0], models, [n // 2])[0], grasping)  # a pure function of the recording
    from dataclasses import replace

    from mgrobot.sim.randomize import PRESETS, sample

    record = sample(PRESETS["standard"], np.random.default_rng(1), [model.id])
    record["table"]["tint"] = [1.0, 0.25, 0.25]  # a red table, unmistakable in the picture
    seen = renderer.frames(replace(eps[0], randomization=record), models, [0])[0]
    red = lambda rgb: (rgb[..., 0].astype(int) - rgb[..., 1] > 40).mean()  # noqa: E731
    assert red(seen) > 0.2 and red(start) == 0  # the trial's own table, not the configured grey
    assert np.array_equal(renderer.frames(eps[0], models, [0])[0], start)  # and nothing of it stays for the next


@pytest.mark.slow
@pytest.mark.sim
def test_evaluate_record_then_replay_cli(tmp_path):
    """The evaluate → replay path by itself (the demo test runs it too, inside the whole pipeline)."""
    def run(*args):
        return cli(*args, check=0)

    trials = tmp_path / "trials.mcap"
    run("evaluate", "--policy", "random", "--scenario", "singular", "--objects", "blocks", "--grasps", "1",
        "--image-size", "96", "--record", trials, "--out", tmp_path)
    assert (tmp_path / "results.json").is_file() and (tmp_path / "success_rate.png").is_file()
    run("replay", trials, "--save", tmp_path / "r.rrd", "--trials", "3")
    rows = entity_rows(tmp_path / "r.rrd")
    trial0 = [k for k in rows if k.endswith("/trial_0/gripper")]
    assert len(trial0) == 1 and rows[trial0[0]] > 5
    moving = [k for k in rows if "/trial_0/objects/" in k and not k.endswith("/mesh")]
    assert any(rows[k] > 1 for k in moving), "the aimed-at object's pose is replayed over time"
    run("replay", trials, "--frames", tmp_path / "frames", "--trials", "2")
    assert len(list((tmp_path / "frames").glob("eval-random-singular-blocks_trial_*.png"))) == 2
    assert not list((tmp_path / "frames").glob("*.tmp.png"))


def _recording_with_maps(tmp_path, write_maps):
    from helpers import write_log

    eps = [synthetic_episode(i, size=32, traj_len=2) for i in range(2)]
    record = tmp_path / "trials.mcap"
    write_log(record, eps)
    write_maps(tmp_path / "trials.maps.npz", {trial_key(eps[0]): np.zeros((16, 3, 32, 32), np.float16)})
    return record


def _cut_npz(path, maps):
    np.savez_compressed(path, **maps)
    path.write_bytes(path.read_bytes()[:200])


BAD_MAPS = {
    "garbage": (lambda path, maps: path.write_bytes(b"not an archive at all" * 10), "not a readable maps archive"),
    "truncated": (_cut_npz, "not a readable maps archive"),
    "object array": (lambda path, maps: np.savez(path, **{k: np.array([{"x": 1}], dtype=object) for k in maps}),
                     "Object arrays cannot be loaded"),
    "wrong shape": (lambda path, maps: np.savez(path, **{k: np.zeros((16, 32, 32)) for k in maps}),
                    "expected (angles, 3, H, W) numbers"),
    "another image size": (lambda path, maps: np.savez(path, **{k: np.zeros((16, 3, 8, 8)) for k in maps}),
                           "are 8x8, its camera image 32x32"),
}


@pytest.mark.parametrize("case", sorted(BAD_MAPS))
def test_replay_with_a_bad_maps_file_is_one_line_and_writes_nothing(case, tmp_path, capsys):
    from metagrasp.cli import main

    write, words = BAD_MAPS[case]
    record = _recording_with_maps(tmp_path, write)
    out = tmp_path / "replay.rrd"
    assert main(["replay", str(record), "--save", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert f"{tmp_path / 'trials.maps.npz'}: " in err and words in err, err
    assert not out.exists()


def test_replay_reads_a_good_maps_file_beside_the_recording(tmp_path):
    from mgrobot.replay.trials import load_trials

    record = _recording_with_maps(tmp_path, lambda path, maps: np.savez_compressed(path, **maps))
    episodes, maps = load_trials(record, 5)
    assert list(maps) == [trial_key(episodes[0])] and maps[trial_key(episodes[0])].dtype == np.float32


@pytest.mark.sim
def test_frames_are_all_or_none_in_an_existing_folder(tmp_path):
    from mgdata.errors import DataError
    from mgrobot.replay.frames import write_frames

    out = tmp_path / "frames"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    good = [synthetic_episode(i, size=32, traj_len=3) for i in range(2)]
    with pytest.raises(DataError, match="no trajectory was recorded"):  # the third trial fails after two pictures
        write_frames([*good, synthetic_episode(2, size=32, traj_len=0)], out)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    written = write_frames(good, out)
    assert sorted(p.name for p in out.iterdir()) == sorted(["notes.txt", *(p.name for p in written)])
    assert all(p.stat().st_size > 1000 for p in written)
