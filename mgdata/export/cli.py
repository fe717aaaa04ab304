"""``metagrasp export FORMAT SRC... DST``: grasp datasets in other ecosystems' formats (LeRobot v3.0).

The output policy is the other verbs' (:func:`mgdata.files.outputs.claim_output`), checked before any
work: an output that is an input or lies inside one is always refused, an existing non-empty
folder only replaced with ``--force``; the folder is written under a temporary name and renamed
when complete.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass

from mgdata.cliargs import one_line_errors
from mgdata.options import add_config_flag, add_options, check, option, resolve_into

__all__ = ["LerobotOptions", "register"]


@dataclass(frozen=True)
class LerobotOptions:
    """How ``export lerobot`` merges its inputs and encodes the images (declared once: the parser,
    its defaults and bounds, and ``--config`` come from here)."""

    renumber: bool = option(False, action="store_true",
                            help="inputs whose episode ids repeat an earlier input's get their ids shifted past them; "
                                 "without it such inputs are refused")
    png_level: int = option(1, metavar="0..9", low=0, high=9, default_text="1, LeRobot's own: fastest",
                            help="PNG compression level (lossless at every level)")

    def __post_init__(self):
        check(self)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="write a dataset in another ecosystem's format (LeRobot v3.0)",
                       description="Write every episode of the inputs in another ecosystem's dataset format.")
    formats = p.add_subparsers(dest="format", metavar="FORMAT")
    formats.required = True
    one_line_errors(p)
    q = formats.add_parser(
        "lerobot", help="a LeRobot v3.0 dataset folder (needs the lerobot extra: pyarrow)",
        description="One LeRobot episode of one frame per grasp episode: pre/post images and masks as PNG image "
                    "features, the grasp (u, v, angle_index, angle, width, world x y z, approach_height) as the "
                    "action, the label as next.reward/next.success, the task text, and the whole episode record "
                    "as the string feature metagrasp.episode; meta/info.json, tasks, episodes and stats as "
                    "LeRobot 0.4.4 writes them. Readable offline by LeRobot's LeRobotDataset(repo_id, root=DST).")
    q.add_argument("paths", nargs="+", metavar="SRC... DST",
                   help="collection folders, Zarr shards or MCAP files, then the new dataset folder")
    add_options(q, LerobotOptions)
    add_config_flag(q, "an object of renumber, png_level")
    q.add_argument("--force", action="store_true", help="replace DST if it exists (an input is never replaced)")
    q.set_defaults(func=_lerobot)
    one_line_errors(q)


def _lerobot(args) -> int:
    from mgdata.progress import track

    from mgdata.datasets.dataset import expand_inputs
    from mgdata.errors import DataError
    from mgdata.export import CODEBASE_VERSION, export_lerobot
    from mgdata.formats import Merge, format_of
    from mgdata.files.outputs import claim_output, is_url

    resolve_into(args, LerobotOptions)
    if len(args.paths) < 2:
        raise DataError("export lerobot needs at least one SRC and one DST")
    *given, dest = args.paths
    if is_url(dest):
        raise DataError(f"{dest}: the LeRobot dataset is written to a local folder; give a path")
    sources = expand_inputs(given, kind="zarr")
    found = [format_of(s) for s in sources]
    empty = os.path.isdir(dest) and not os.path.islink(dest) and not os.listdir(dest)
    claim_output(dest, [*given, *sources], force=args.force or empty, folder=True)
    total = sum(f.count(s) for f, s in zip(found, sources)) if all(f.count for f in found) else None
    episodes = track(Merge(sources, renumber=args.renumber), "exporting", "episode", total=total)
    out = export_lerobot(episodes, dest, sources=sources, png_level=args.png_level)
    print(f"wrote {out.episodes} episodes ({out.frames} frames, {out.data_files} data files, "
          f"{out.nbytes / 2**20:.1f} MiB) to {dest} as a LeRobot {CODEBASE_VERSION} dataset")
    sys.stdout.flush()
    return 0
