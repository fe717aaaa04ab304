"""A replay of trials on a mesh folder draws the real meshes from the recording alone (issue 10, item 5).

Two OBJ files written here (an L in metres, a ring in millimetres, so both kinds of content hash
are covered), real trials in SAPIEN recorded by the evaluator's TrialRecorder, the MCAP attachments
read with the ``mcap`` library, the .rrd read back with Rerun's reader, and the rendered frames
compared with the axes-only drawing of the same trials.
"""

from __future__ import annotations

import shutil
import warnings

import cv2
import numpy as np
import pytest
import trimesh
from mcap.reader import make_reader
from rerun.chunk import RrdReader

from mgdata.mcap import read_mcap
from mgdata.episode.meshes import MEDIA_TYPE, attachment_name, encode_mesh

from helpers import cli


def mesh_folder(folder):
    """``L.obj`` (metres, two boxes) and ``ring.obj`` (millimetres) in ``folder``."""
    folder.mkdir()
    arm = trimesh.creation.box([0.09, 0.025, 0.03])
    leg = trimesh.creation.box([0.025, 0.07, 0.03])
    leg.apply_translation([-0.0325, 0.0475, 0])
    trimesh.util.concatenate([arm, leg]).export(folder / "L.obj")
    ring = trimesh.creation.annulus(r_min=22.0, r_max=36.0, height=18.0, sections=32)
    ring.export(folder / "ring.obj")
    return folder


def mesh_rows(path) -> dict[str, int]:
    """Entity → vertex count of every Mesh3D in the .rrd."""
    out = {}
    for chunk in RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        if "Mesh3D:vertex_positions" in batch.schema.names:
            out[chunk.entity_path] = len(batch.column("Mesh3D:vertex_positions").to_pylist()[0])
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """(models, MCAP file of 2 trials per object recorded by TrialRecorder, tmp dir)."""
    from mgrobot.evaluation import TrialRecorder
    from mgrobot.sim.gripper import Gripper
    from mgrobot.sim.layouts import place_object
    from mgrobot.sim.objects import load_mesh_folder
    from mgrobot.sim.scene import GraspScene, SceneConfig
    from mgrobot.sim.trial import run_trial

    tmp = tmp_path_factory.mktemp("meshes")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "read as millimetres"
        models = load_mesh_folder(mesh_folder(tmp / "tools"), collision="hull")
    assert [m.id for m in models] == ["L", "ring"] and [m.scale for m in models] == [1.0, 0.001]
    scene = GraspScene(SceneConfig(image_size=64))
    gripper = Gripper(scene)
    rng = np.random.default_rng(3)
    path = tmp / "trials.mcap"
    with TrialRecorder(path) as recorder:
        recorder.add_models(models)
        for i, model in enumerate([models[0], models[1], models[0], models[1]]):
            obj = scene.set_object(model)
            place_object(scene, obj, rng)
            recorder.write(object(), run_trial(scene, gripper, obj, rng, episode_id=i, stamp_ns=0, shard="tools"))
    return models, path, tmp


@pytest.mark.sim
def test_the_recording_attaches_each_mesh_once_and_the_replay_draws_them(recorded, tmp_path):
    from mgrobot.replay.trials import load_meshes, replay
    from mgrobot.replay.view import view

    models, path, _ = recorded
    with open(path, "rb") as f:
        found = list(make_reader(f).iter_attachments())
    assert sorted(a.name for a in found) == sorted(attachment_name(m.mesh_hash) for m in models)
    assert all(a.media_type == MEDIA_TYPE for a in found)
    print(f"attachments: {sum(len(a.data) for a in found)} of {path.stat().st_size} bytes")
    eps = list(read_mcap(path))
    meshes = load_meshes(path)
    assert meshes.declared and set(meshes.meshes) == {m.mesh_hash for m in models}
    out = tmp_path / "replay.rrd"
    assert replay(eps, save=str(out), meshes=meshes) == 4
    rows = mesh_rows(out)
    for ep, model in zip(eps, [models[0], models[1], models[0], models[1]]):
        assert rows[f"/tools/trial_{ep.episode_id}/objects/{model.id}/mesh"] == len(model.vertices)
    bare = tmp_path / "bare.rrd"  # what the replay drew before: no mesh for a folder's objects
    replay(eps, save=str(bare))
    assert not [k for k in mesh_rows(bare) if "/objects/" in k]
    seen = tmp_path / "view.rrd"
    assert view(eps, save=str(seen), meshes=meshes) == 4
    drawn = mesh_rows(seen)
    assert sorted(drawn) == sorted(f"/scene/objects/{m.mesh_hash[:16]}" for m in models)
    assert sorted(drawn.values()) == sorted(len(m.vertices) for m in models)


@pytest.mark.sim
def test_frames_show_the_meshes_that_axes_only_lack(recorded, tmp_path):
    from mgrobot.replay.frames import TILE, write_frames
    from mgrobot.replay.trials import load_meshes

    _, path, _ = recorded
    eps = list(read_mcap(path))[:2]
    with_meshes = write_frames(eps, tmp_path / "meshes", meshes=load_meshes(path), n_frames=2)
    axes_only = write_frames(eps, tmp_path / "axes", n_frames=2)
    for a, b in zip(with_meshes, axes_only):
        real, bare = cv2.imread(str(a)), cv2.imread(str(b))
        first = (slice(2, 2 + TILE), slice(TILE + 6, 2 * TILE + 6))  # the first replayed frame
        assert np.array_equal(real[2:2 + TILE, 2:2 + TILE], bare[2:2 + TILE, 2:2 + TILE])  # the policy view
        assert (np.abs(real[first].astype(int) - bare[first]).max(-1) > 40).sum() > 200, a.name


@pytest.mark.sim
def test_a_corrupt_or_missing_attachment_is_one_line(recorded, tmp_path):
    from mgrobot.replay.meshes import model_meshes

    models, path, _ = recorded
    bad = tmp_path / "bad.mcap"
    data = bytearray(path.read_bytes())
    payload = encode_mesh(model_meshes(models[:1])[models[0].mesh_hash])
    i = data.index(payload[-16:])
    data[i:i + 16] = bytes(b ^ 0x5A for b in payload[-16:])
    bad.write_bytes(bytes(data))
    for args in (["--save", tmp_path / "x.rrd"], ["--frames", tmp_path / "frames"]):
        proc = cli("replay", bad, *args, check=2)
        line = f"metagrasp replay: error: {bad}: mesh attachment {models[0].mesh_hash[:16]} is corrupt ("
        assert proc.stderr.startswith(line) and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "x.rrd").exists() and not (tmp_path / "frames").exists()
    lost = tmp_path / "lost.mcap"
    shutil.copy(path, lost)
    data = bytearray(lost.read_bytes())
    data = data.replace(MEDIA_TYPE.encode(), MEDIA_TYPE[:-1].encode() + b"X")  # no longer a mesh attachment
    end = data.rindex(b"\x0f" + (4).to_bytes(8, "little"))  # DataEnd: its crc zeroed (unchecked), as by an editor
    data[end + 9:end + 13] = bytes(4)
    lost.write_bytes(bytes(data))
    proc = cli("replay", lost, "--save", tmp_path / "y.rrd", check=2)
    assert proc.stderr.startswith(f"metagrasp replay: error: {lost}: object ") and "not attached" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.slow
@pytest.mark.sim
def test_evaluate_on_a_mesh_folder_then_replay_and_view_from_the_recording_alone(tmp_path):
    tools = mesh_folder(tmp_path / "tools")
    trials = tmp_path / "run" / "trials.mcap"
    cli("evaluate", "--policy", "antipodal", "--scenario", "singular", "--objects", tools, "--grasps", "1",
        "--image-size", "96", "--collision", "hull", "--record", trials, "--out", tmp_path / "run", check=0)
    shutil.rmtree(tools)  # nothing else on disk: the replay draws from the recording alone
    assert "2 meshes attached" in cli("validate", trials, check=0).stdout
    cli("replay", trials, "--save", tmp_path / "r.rrd", "--frames", tmp_path / "frames", check=0)
    rows = mesh_rows(tmp_path / "r.rrd")
    assert len([k for k in rows if "/objects/" in k]) == 2, rows
    assert len(list((tmp_path / "frames").glob("*.png"))) == 2
    cli("view", trials, "--save", tmp_path / "v.rrd", check=0)
    assert len([k for k in mesh_rows(tmp_path / "v.rrd") if k.startswith("/scene/objects/")]) == 2
