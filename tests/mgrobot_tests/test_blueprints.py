""".rrd files from ``view`` and ``replay`` carry their blueprint: read back from the file's blueprint store."""

import subprocess
import sys
from pathlib import Path

import numpy as np
from rerun.chunk import RrdReader

from mgdata.episode.synthetic import synthetic_episode
from mgrobot.replay.maps import trial_key
from mgrobot.replay.trials import TRIAL_TABS, replay
from mgrobot.replay.view import view

from helpers import cli, write_log, write_shard

RERUN = Path(sys.executable).with_name("rerun")


def blueprint(path) -> dict:
    """The blueprint store of ``path``: views (name, kind, origin, contents), the time panel's timeline,
    and the active tabs, as plain values."""
    reader = RrdReader(str(path))
    stores = reader.blueprints()
    assert len(stores) == 1, stores
    entities: dict[str, dict] = {}
    for chunk in reader.stream(store=stores[0]):
        batch = chunk.to_record_batch()
        fields = entities.setdefault(chunk.entity_path, {})
        for name in batch.schema.names:
            if ":" in name:  # Archetype:field; the rest are the row id and the time columns
                values = batch.column(name).to_pylist()[-1]
                fields[name.rsplit(":", 1)[-1]] = values[0] if isinstance(values, list) and len(values) == 1 \
                    else values
    views = []
    for path_, f in entities.items():
        if path_.startswith("/view/") and "class_identifier" in f:
            query = entities.get(f"{path_}/ViewContents", {}).get("query")
            views.append((f.get("display_name"), f["class_identifier"], f["space_origin"],
                          [query] if isinstance(query, str) else query))
    active = {entities.get(f"/{f['active_tab']}", {}).get("display_name") for f in entities.values()
              if f.get("active_tab")}
    return {"views": views, "timeline": entities.get("/time_panel", {}).get("timeline"), "active": active}


def test_view_rrd_opens_on_pre_and_post_with_their_masks(tmp_path):
    out = tmp_path / "view.rrd"
    assert view([synthetic_episode(i, size=32) for i in range(3)], save=str(out)) == 3
    bp = blueprint(out)
    assert bp["timeline"] == "episode"
    views = {name: rest for name, *rest in bp["views"]}
    assert len(views) == len(bp["views"])
    for stage in ("pre", "post"):  # the image and its mask, grasp and centre are one 2D view's origin subtree
        assert views[stage] == ["2D", stage, ["+ $origin/rgb/**"]]
    assert views["episode"][:2] == ["TextDocument", "episode/summary"]
    assert set(views) == {"pre", "post", "episode"}


def test_view_of_sensor_depth_adds_a_row_of_depth_views(tmp_path):
    out = tmp_path / "view.rrd"
    assert view([synthetic_episode(i, size=32, depth=True) for i in range(3)], save=str(out)) == 3
    views = {name: rest for name, *rest in blueprint(out)["views"]}
    assert set(views) == {"pre", "post", "pre depth", "post depth", "episode"}
    assert [views[f"{s} depth"][:2] for s in ("pre", "post")] == [["2D", "pre/depth"], ["2D", "post/depth"]]
    assert {(e, c) for e, c, _ in logged(out)} >= {("/pre/depth", "DepthImage:buffer"),
                                                    ("/post/depth", "DepthImage:buffer")}


def test_replay_rrd_gives_each_trial_its_own_3d_view(tmp_path):
    eps = [synthetic_episode(i, size=32, shard="eval-bp") for i in range(TRIAL_TABS + 2)]
    chosen = eps[0].grasp.angle_index
    maps = {trial_key(eps[0]): np.random.default_rng(0).random((16, 3, 32, 32)).astype(np.float32)}
    out = tmp_path / "replay.rrd"
    assert replay(eps, save=str(out), maps=maps) == len(eps)
    bp = blueprint(out)
    assert bp["timeline"] == "trial_time"
    three_d = [v for v in bp["views"] if v[1] == "3D"]
    assert sorted(v[2] for v in three_d) == sorted(f"eval-bp/trial_{e.episode_id}" for e in eps[:TRIAL_TABS])
    for _, _, _, contents in three_d:  # no 2D map nor plot inside a 3D view
        assert contents == ["+ $origin/**", "- $origin/affordance/**", "- $origin/opening"]
    origins = {origin: kind for _, kind, origin, _ in bp["views"]}
    assert len(origins) == len(bp["views"])
    for e in eps[:TRIAL_TABS]:
        assert origins[f"eval-bp/trial_{e.episode_id}/camera/image"] == "2D"
        assert origins[f"eval-bp/trial_{e.episode_id}/opening"] == "TimeSeries"
    maps_at = {o for o in origins if "/affordance/" in o}
    assert maps_at == {f"eval-bp/trial_0/affordance/angle_{k:02d}" for k in range(16)}  # only the trial with maps
    assert f"angle {chosen}" in bp["active"]  # the map of the chosen angle is the one shown
    assert not any(o.startswith(("pre", "post")) for o in origins)

    rows: dict[str, int] = {}
    for chunk in RrdReader(str(out)).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    for e in eps:
        base = f"/eval-bp/trial_{e.episode_id}"
        assert rows[f"{base}/opening"] == len(e.trajectory.t_ns)
        for overlay in ("mask", "grasp", "centre"):
            assert rows[f"{base}/camera/image/{overlay}"] >= 1


def test_cli_recordings_carry_the_blueprint_rerun_itself_reads(tmp_path):
    """The files the verbs write, as Rerun's own CLI prints them: a blueprint store beside the recording."""
    shard = tmp_path / "s.zarr"
    write_shard(shard, [synthetic_episode(i, size=32) for i in range(4)], size=32, block=4)
    log = write_log(tmp_path / "t.mcap", [synthetic_episode(i, size=32, shard="eval-cli") for i in range(3)])
    cli("view", shard, "--save", tmp_path / "v.rrd", check=0)
    cli("replay", log, "--save", tmp_path / "r.rrd", "--trials", "2", check=0)
    for name, needle in (("v.rrd", "/time_panel"), ("r.rrd", "/time_panel")):
        proc = subprocess.run([str(RERUN), "rrd", "print", "-v", str(tmp_path / name)], capture_output=True,
                              text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        text = proc.stdout + proc.stderr
        assert "Blueprint" in text and "/viewport" in text and needle in text, text[:2000]
        assert "ViewBlueprint:space_origin" in text
    assert {v[2] for v in blueprint(tmp_path / "r.rrd")["views"] if v[1] == "3D"} == \
        {"eval-cli/trial_0", "eval-cli/trial_1"}


def logged(path) -> dict:
    """(entity, component, episode step) → value, for everything on the ``episode`` timeline."""
    out = {}
    for chunk in RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        if "episode" not in batch.schema.names:
            continue
        steps = batch.column("episode").to_pylist()
        for name in batch.schema.names:
            if ":" in name:
                out.update({(chunk.entity_path, name, s): v for s, v in zip(steps, batch.column(name).to_pylist())})
    return out


def test_view_in_columns_logs_what_a_row_per_episode_logs(tmp_path):
    from mgrobot.replay.rerun_log import log_episode, log_episodes, recording

    eps = [synthetic_episode(i, size=32, depth=True) for i in range(5)]
    with recording("view", tmp_path / "rows.rrd") as rec:
        for i, e in enumerate(eps):
            log_episode(rec, e, 10 + i)
    with recording("view", tmp_path / "columns.rrd") as rec:
        log_episodes(rec, eps[:2], 10)
        log_episodes(rec, eps[2:], 12)
    rows, columns = logged(tmp_path / "rows.rrd"), logged(tmp_path / "columns.rrd")
    assert {(e, c) for e, c, _ in rows} >= {
        ("/pre/rgb", "Image:buffer"), ("/post/rgb/mask", "SegmentationImage:buffer"),
        ("/pre/rgb/grasp", "LineStrips2D:strips"), ("/pre/depth", "DepthImage:buffer"),
        ("/post/depth", "DepthImage:buffer"),
        ("/episode/summary", "TextDocument:text")}
    assert {s for _, _, s in rows} == set(range(10, 15))
    assert columns == rows
