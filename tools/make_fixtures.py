#!/usr/bin/env python3
"""Write the frozen schema-1.0 fixtures in tests/fixtures/v1_0/ (an MCAP file and a Zarr shard).

Version 1.0 episodes had no scene.texture_id / scene.lighting_id (nor 1.2's trajectory.object_pose, nor 1.3's
scene.randomization and objects[].source, nor 1.4's sensor, nor 1.5's images.has_post_depth), and 1.0 shards had no
next_episode_id / episode_schema_version. The files are committed; this script documents how they were made, and a
smoke test checks that it still makes the same content.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile

import numpy as np
import zarr

from mgdata.mcap import McapWriter
from mgdata.migrate import rewrite_mcap
from mgdata.episode.synthetic import synthetic_episode
from mgdata.zarr import ZarrWriter


def downgrade_episode(doc: dict) -> dict:
    scene = {k: v for k, v in doc["scene"].items() if k not in ("texture_id", "lighting_id", "randomization")}
    scene["objects"] = [{k: v for k, v in o.items() if k != "source"} for o in scene["objects"]]
    trajectory = {k: v for k, v in doc["trajectory"].items() if k != "object_pose"}
    old = {k: v for k, v in doc.items() if k != "sensor"}
    images = {k: v for k, v in doc["images"].items() if k != "has_post_depth"}
    return {**old, "scene": scene, "trajectory": trajectory, "images": images, "schema_version": "1.0"}


def main(out: str = "tests/fixtures/v1_0") -> None:
    shutil.rmtree(out, ignore_errors=True)
    os.makedirs(out)
    eps = [synthetic_episode(i, seed=7, size=32, shard="fixture-v1_0") for i in range(3)]
    with tempfile.TemporaryDirectory() as tmp:
        src = os.path.join(tmp, "current.mcap")
        with McapWriter(src) as w:
            for ep in eps:
                w.write(ep)
        rewrite_mcap(src, os.path.join(out, "episodes.mcap"), downgrade_episode)
    shard = os.path.join(out, "episodes.zarr")
    with ZarrWriter(shard, image_size=(32, 32), block=4) as w:
        for ep in eps:
            w.append(ep)
    group = zarr.open_group(shard, mode="r+", zarr_format=3)
    group["meta"][:3] = np.array([json.dumps(downgrade_episode(json.loads(s))) for s in group["meta"][:3]],
                                 dtype=object)
    attrs = {k: v for k, v in group.attrs.items() if k not in ("next_episode_id", "episode_schema_version")}
    attrs["schema_version"] = "1.0"
    group.attrs.clear()
    group.attrs.update(attrs)
    print(f"wrote {out}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default="tests/fixtures/v1_0", help="folder to (re)write (default %(default)s)")
    main(ap.parse_args().out)
