"""The verbs mgrobot owns: collect, evaluate, view, replay."""

from __future__ import annotations

import argparse
import sys

from mgdata.cliargs import at_least, one_line_errors

from mgrobot.errors import FieldError
from mgrobot.sim.constants import COLLECTORS, PROFILES, SET_NAMES

#: Flags that shape the dataset; with --resume they default to what the folder was collected with.
_CONFIG_FLAGS = ("objects", "samples", "workers", "collector", "seed", "confirm", "image_size", "profile",
                 "continuous_angle", "block", "pile")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "collect", help="collect grasp episodes in simulation (CGS or random rule)",
        description="Run simulated grasp trials in parallel worker processes and record one episode per sample: "
                    "each worker writes its Zarr shard DIR/shard-WWW.zarr and MCAP logs DIR/shard-WWW.part-KKK.mcap. "
                    "The same --seed gives the same dataset. A killed run loses at most the episodes in flight: "
                    "run the same command with --resume to finish it.")
    p.add_argument("--out", required=True, metavar="DIR", help="folder of the collection (new, or with --resume)")
    p.add_argument("--objects", metavar="SET|DIR",
                   help=f"object set ({', '.join(SET_NAMES)}) or a folder of .obj/.stl/.glb meshes "
                        "(default train)")
    p.add_argument("--samples", type=at_least(1), metavar="N", help="episodes to collect (default 6370, the paper's)")
    p.add_argument("--workers", type=at_least(1), metavar="N", help="worker processes (default 1)")
    p.add_argument("--collector", choices=COLLECTORS,
                   help="cgs: corrective grasp strategy (default); random: the No-CGS ablation")
    p.add_argument("--seed", type=at_least(0), metavar="S", help="seed of the whole run (default 0)")
    p.add_argument("--no-confirm", dest="confirm", action="store_const", const=False,
                   help="keep a CGS success without re-running it on the corrected pose")
    p.add_argument("--profile", choices=PROFILES,
                   help="physics and motion profile; fast ≈ 30 %% less physics per trial (default: default)")
    p.add_argument("--image-size", type=at_least(16), metavar="PX", help="square image side (default 224)")
    p.add_argument("--continuous-angle", action="store_const", const=True,
                   help="draw the grasp angle uniformly instead of from the 16 bins")
    p.add_argument("--block", type=at_least(1), metavar="N",
                   help="samples per Zarr shard file and commit (default 64)")
    p.add_argument("--pile", type=at_least(0), metavar="N",
                   help="drop a fresh pile of 2..N objects for every trial and grasp a random pixel of any of "
                        "them (clutter data; default 0: one object per trial, as in the paper)")
    p.add_argument("--resume", action="store_true",
                   help="continue the collection in DIR (recovering episodes a killed run logged), "
                        "with the settings it was started with")
    p.set_defaults(func=_collect)
    one_line_errors(p)

    from mgrobot.evaluation.evaluate import register_evaluate

    register_evaluate(sub)

    p = sub.add_parser("view", help="show episodes in the Rerun viewer (or save an .rrd)",
                       description="One episode per step of the 'episode' timeline: pre/post images, masks as "
                                   "segmentation images, the grasp (closing line and centre), label and object id.")
    p.add_argument("paths", nargs="+", metavar="PATH", help="MCAP file(s) or Zarr shard(s)")
    p.add_argument("--save", metavar="OUT.rrd", help="write a recording file instead of opening the viewer")
    p.add_argument("--limit", type=at_least(1), metavar="N", help="only the first N episodes")
    p.set_defaults(func=_view)
    one_line_errors(p)

    p = sub.add_parser("replay", help="play recorded trials back in 3D in Rerun (or save an .rrd)",
                       description="Rebuild each recorded trial in 3D — table, camera, the object's mesh following "
                                   "its recorded pose, the gripper following its trajectory and opening — beside its "
                                   "images and, for network policies, the 16 affordance maps. RUN is an MCAP file "
                                   "(`metagrasp evaluate --record FILE.mcap`, or a collection log) or a folder of them.")
    p.add_argument("run", metavar="RUN", help="MCAP file or folder with *.mcap")
    p.add_argument("--save", metavar="OUT.rrd", help="write a recording file instead of opening the viewer")
    p.add_argument("--trials", type=at_least(1), default=20, metavar="N", help="replay the first N trials (default 20)")
    p.add_argument("--frames", metavar="DIR",
                   help="render each trial's replay to DIR/<shard>_trial_<id>.png (policy view, affordance map, "
                        "frames over time) instead of opening the viewer; with --save, both")
    p.set_defaults(func=_replay)
    one_line_errors(p)






def _collect(args) -> int:
    from mgdata.errors import DataError

    from mgrobot.collect import CollectConfig, collect, stored_config

    given = {name: getattr(args, name) for name in _CONFIG_FLAGS if getattr(args, name) is not None}
    base = stored_config(args.out) if args.resume else None
    try:
        config = CollectConfig(**{**(base.to_dict() if base else {}), **given, "out": args.out})
    except FieldError as e:  # name the flag the user typed: field image_size → --image-size
        if e.field not in _CONFIG_FLAGS:
            raise
        raise DataError(f"--{e.field.replace('_', '-')}: {e.problem}") from None
    try:
        summary = collect(config, resume=args.resume)
    except KeyboardInterrupt:
        print(f"metagrasp collect: stopped; run it again with --resume to finish {args.out}", file=sys.stderr)
        raise
    print(summary.report())
    return 0


def _view(args) -> int:
    from mgdata.formats import iter_episodes

    from mgrobot.replay.rerun_log import view

    n = view(iter_episodes(args.paths), save=args.save, limit=args.limit)
    print(f"logged {n} episodes" + (f" to {args.save}" if args.save else " to the Rerun viewer"))
    return 0


def _replay(args) -> int:
    import itertools
    from pathlib import Path

    import numpy as np

    from mgdata.errors import DataError
    from mgdata.formats import iter_episodes

    from mgrobot.evaluation.evaluate import maps_path
    from mgrobot.replay.rerun_log import replay

    run = Path(args.run)
    files = sorted(run.glob("*.mcap")) if run.is_dir() else [run]
    if not files:
        raise DataError(f"{run}: no .mcap files to replay")
    episodes = list(itertools.islice(iter_episodes([str(f) for f in files]), args.trials))
    maps = {}
    for f in files:
        if maps_path(f).is_file():
            with np.load(maps_path(f)) as z:
                maps.update({k: z[k].astype(np.float32) for k in z.files})
    if args.frames:
        from mgrobot.replay.frames import write_frames

        written = write_frames(episodes, args.frames, maps)
        print(f"rendered {len(written)} trials to {args.frames}/")
    if args.save or not args.frames:
        n = replay(episodes, save=args.save, maps=maps)
        print(f"replayed {n} trials" + (f" to {args.save}" if args.save else " in the Rerun viewer"))
    return 0
