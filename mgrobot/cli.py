"""The verbs mgrobot owns: collect, evaluate, view, replay, objects — argument parsing and printing only.

The work is done by :mod:`mgrobot.collect`, :mod:`mgrobot.evaluation` and :mod:`mgrobot.replay`,
imported by each handler, so defining the verbs starts no simulator.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict, fields
from pathlib import Path

from mgdata.cliargs import at_least, one_line_errors
from mgdata.errors import DataError
from mgdata.options import (CONFIG_FILE, IMAGE_SIZE, add_config_flag, add_options, declared, flag_of, given,
                            read_config, resolve_into, write_config)
from mgdata.files.outputs import claim_output, removed_if_failed

from mgrobot.errors import FieldError
from mgrobot.evaluation.report import PLOT_NAME, RESULTS_NAME
from mgrobot.evaluation.scenarios import EvaluationRun, ScenarioConfig
from mgrobot.options import ADDRESS_HELP, RECORDED_BEFORE, CollectConfig, ObjectsOptions
from mgrobot.policy import NETWORK_POLICIES, load_model, make_policy
from mgrobot.replay.options import ReplayOptions, ViewOptions
from mgrobot.replay.server import DEFAULT_URL, require_listener
from mgrobot.sim.constants import PROCEDURAL, SET_NAMES

__all__ = ["register", "register_evaluate"]


def _as_flag(error: FieldError) -> DataError:
    """The error in the user's words: field ``image_size`` → flag ``--image-size`` (a declared
    option's own flag, e.g. ``--no-confirm``)."""
    flags = {f.name: flag_of(f) for cls in (CollectConfig, EvaluationRun, ScenarioConfig) for f in declared(cls)}
    if error.field not in flags:
        return error
    return DataError(f"{flags[error.field]}: {error.problem}")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "collect", help="collect grasp episodes in simulation (CGS or random rule)",
        description="Run simulated grasp trials in parallel worker processes and record one episode per sample: "
                    "each worker writes its Zarr shard DIR/shard-WWW.zarr and MCAP logs DIR/shard-WWW.part-KKK.mcap. "
                    "The same --seed gives the same dataset. A killed run loses at most the episodes in flight: "
                    "run the same command with --resume to finish it. One run at a time per DIR: a run holds "
                    "DIR/.metagrasp.lock, and a second one is refused with the first's pid.")
    p.add_argument("--out", required=True, metavar="DIR|URL",
                   help="folder of the collection (new, or with --resume), or an object-store URL (s3://bucket/run): "
                        "collected in a local --stage folder, then uploaded, collect.json last; credentials and "
                        "endpoint from AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_ENDPOINT_URL")
    p.add_argument("--stage", metavar="DIR",
                   help="with an s3:// --out: the local folder the run collects in before its upload (default: a "
                        "temporary folder, removed once uploaded; a run that stops keeps it and names it). With "
                        "--engine ray on several nodes, give one every node sees")
    add_options(p, CollectConfig)
    add_config_flag(p, "a collect.json, or its config object")
    p.add_argument("--resume", action="store_true",
                   help="continue the collection in DIR (recovering episodes a killed run logged, and "
                        "rewriting its cut MCAP parts closed), with the settings it was started with")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local: worker processes on this machine (default); ray: each worker a Ray task on any "
                        "node, retried where a node or process dies (needs pip install 'metagrasp[ray]')")
    p.add_argument("--address", metavar="auto|HOST:PORT", help=ADDRESS_HELP)
    p.set_defaults(func=_collect)
    one_line_errors(p)

    register_evaluate(sub)

    p = sub.add_parser("view", help="show episodes in the Rerun viewer (or save an .rrd)",
                       description="One episode per step of the 'episode' timeline: pre/post images, masks as "
                                   "segmentation images, the grasp (closing line and centre), label and object id; the "
                                   "objects in 3D at their poses when the MCAP files carry their meshes.")
    p.add_argument("paths", nargs="+", metavar="PATH",
                   help="MCAP file(s), Zarr shard(s) or collection folder(s): paths or URLs (s3://bucket/run)")
    _add_viewer_flags(p, ViewOptions)
    p.add_argument("--force", action="store_true", help="replace an existing --save file (an input never)")
    p.set_defaults(func=_view)
    one_line_errors(p)

    p = sub.add_parser("replay", help="play recorded trials back in 3D in Rerun (or save an .rrd)",
                       description="Rebuild each recorded trial in 3D — table, camera, the object's mesh following "
                                   "its recorded pose, the gripper following its trajectory and opening — beside its "
                                   "images and, for network policies, the 16 affordance maps. RUN is an MCAP file "
                                   "(`metagrasp evaluate --record FILE.mcap`, or a collection log) "
                                   "or a folder of them. The meshes are the ones the file carries (older files: "
                                   "the embedded sets'; other objects drawn as axes, with a warning).")
    p.add_argument("run", metavar="RUN", help="MCAP file or folder with *.mcap")
    _add_viewer_flags(p, ReplayOptions)
    p.add_argument("--frames", metavar="DIR",
                   help="render each trial's replay to DIR/<shard>_trial_<id>.png (policy view, affordance map, "
                        "frames over time) instead of opening the viewer; with --save, --connect or --serve, both. "
                        "A DIR that exists and is not empty needs --force (its pictures of the same trials are "
                        "replaced, other files stay)")
    p.add_argument("--force", action="store_true",
                   help="replace an existing --save file, and render into a non-empty --frames DIR (an input never)")
    p.set_defaults(func=_replay)
    one_line_errors(p)

    _register_objects(sub)


_SAVE_HELP = ("write a recording file instead of opening the viewer (a new .rrd name, or an existing one with "
              "--force; never an input; written whole or not at all)")


def _add_viewer_flags(p: argparse.ArgumentParser, options) -> None:
    """One sink of --save, --connect and --serve (none: a viewer is spawned), and which episodes to show
    (``options``: the verb's declared ones, which ``--config`` may give)."""
    sink = p.add_mutually_exclusive_group()
    sink.add_argument("--save", metavar="OUT.rrd", help=_SAVE_HELP)
    sink.add_argument("--connect", nargs="?", const=DEFAULT_URL, metavar="URL",
                      help=f"send the recording to a running Rerun viewer or proxy (default URL {DEFAULT_URL}, "
                           "where `rerun` listens) instead of spawning one")
    sink.add_argument("--serve", action="store_true",
                      help="serve a web viewer on 127.0.0.1 only, print the URL to open, and keep serving "
                           "until Ctrl-C")
    add_options(p, options)
    add_config_flag(p, f"an object of {', '.join(f.name for f in declared(options))}")


def _show(args, show) -> int:
    """``show(connect)`` logs to the flags' sink and says what it logged; ``--serve`` then keeps the
    web viewer up until Ctrl-C (exit 130) or until its proxy ends (exit 0)."""
    from mgrobot.replay.server import serve

    if not args.serve:
        print(show(args.connect))
        return 0
    with serve() as served:
        print(show(served.grpc))
        print(f"serving the Rerun web viewer: open {served.web}  (Ctrl-C to stop)", flush=True)
        served.wait()
    return 0


def register_evaluate(sub: argparse._SubParsersAction) -> None:
    """Define ``metagrasp evaluate`` on the CLI's subparsers."""
    p = sub.add_parser(
        "evaluate", help="evaluate grasp policies in simulation (success rates with 95 %% intervals)",
        description="Run grasp policies through the paper's evaluation scenarios and print a table shaped like its "
                    "Table I (rows object sets, columns policies, cells 'rate [95 % Wilson interval]'). With --out, "
                    f"write DIR/{RESULTS_NAME} (summaries, per-object rows, every attempt) and DIR/{PLOT_NAME}. "
                    "The same --seed gives the same scenes for every policy. Every set's name is unique in a run: "
                    "a mesh folder is named after itself, or by its path as given where that name is an embedded "
                    "set's or another folder's. Outputs are checked before anything is simulated.")
    add_options(p, EvaluationRun, only=("policy", "checkpoint", "scenario", "objects"))
    add_options(p, ScenarioConfig, only=("grasps", "rounds", "textures", "image_size", "profile", "seed"))
    add_options(p, EvaluationRun, only=("units", "collision"))
    add_options(p, ScenarioConfig, only=("rest", "randomize", "tta", "rule", "sensor"))
    add_config_flag(p, f"an evaluation's DIR/{CONFIG_FILE}")
    p.add_argument("--out", metavar="DIR",
                   help=f"write {RESULTS_NAME}, the plot and {CONFIG_FILE} (every resolved option, for --config) "
                        "here (made if missing; results already there are replaced only with --force)")
    p.add_argument("--record", metavar="FILE.mcap",
                   help="also log every attempt as an episode (collector 'eval') to this MCAP file, and the "
                        "network policies' 16 affordance maps of the first --record-maps attempts to FILE.maps.npz; "
                        "play them back with `metagrasp replay FILE.mcap`. Its folder is made if missing; an "
                        "existing file is replaced only with --force; written whole when the evaluation ends")
    p.add_argument("--force", action="store_true",
                   help="replace existing --out results and --record files (an input never)")
    p.add_argument("--record-maps", type=at_least(0), default=8, metavar="N",
                   help="attempts per network policy whose maps are kept (default 8; float16, ~5 MB each at 224²)")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local: every run in this process (default); ray: each scenario × set × policy run a Ray "
                        "task on any node, same results (needs pip install 'metagrasp[ray]'; no --record)")
    p.add_argument("--address", metavar="auto|HOST:PORT", help=ADDRESS_HELP)
    p.set_defaults(func=_evaluate)
    one_line_errors(p)


def _collect(args) -> int:
    from mgdata.files.remote import is_remote
    from mgrobot.collect.stage import open_stage

    if args.stage and not is_remote(args.out):
        raise DataError("--stage: only with an object-store --out (s3://bucket/run)")
    stage = open_stage(args.out, args.resume, args.stage) if is_remote(args.out) else None
    try:
        return _collect_into(args, stage.folder if stage else args.out, stage)
    except (DataError, KeyboardInterrupt) as e:
        if stage is None or stage.discard_if_unused():
            raise
        if isinstance(e, KeyboardInterrupt):
            print(f"metagrasp collect: stopped before the upload to {args.out}; {stage.hint()}", file=sys.stderr)
            raise
        raise DataError(f"{e}; nothing was uploaded to {args.out}, {stage.hint()}") from None


def _collect_into(args, out: str, stage) -> int:
    """``collect`` into the local folder ``out`` (the stage of an object-store --out), then its upload."""
    from mgrobot.collect import CollectConfig, collect, collect_ray, stored_config
    from mgrobot.collect.stage import publish

    def warn(text: str) -> None:
        print(f"metagrasp collect: warning: {text}", file=sys.stderr)

    loaded = read_config(args.config, CollectConfig, nested="config", ignore=("out",),
                         recorded_before=RECORDED_BEFORE) if args.config else {}
    flags = {**loaded, **given(args, CollectConfig)}  # the flags given win over the file
    if flags.get("checkpoint"):
        flags["checkpoint"] = _collect_checkpoint(flags["checkpoint"], flags.get("policy"))
    base = stored_config(out) if args.resume else None  # --resume keeps the stored settings
    try:
        config = CollectConfig(**{**(base.to_dict() if base else {}), **flags, "out": out})
        if args.address and args.engine != "ray":
            raise DataError("--address: only with --engine ray")
        if args.engine == "ray":
            summary = collect_ray(config, resume=args.resume, address=args.address, warn=warn)
        else:
            summary = collect(config, resume=args.resume, warn=warn)
    except FieldError as e:
        raise _as_flag(e) from None
    except KeyboardInterrupt:
        if stage is None:
            print(f"metagrasp collect: stopped; run it again with --resume to finish {args.out}", file=sys.stderr)
        raise
    report = summary.report()
    if stage is not None:
        files, sent, seconds = publish(stage)
        report = report.replace(stage.folder, args.out)  # the stage was only where the files waited
    print(report)
    if stage is not None:
        print(f"  uploaded {files} files ({sent / 2**20:.1f} MiB) to {args.out} in {seconds:.1f} s")
    return 0


def _collect_checkpoint(path: str, policy: str | None) -> str:
    """``collect --checkpoint``: the resolved path of a network checkpoint, checked before any trial by
    building the evaluation's network policy from it (the file exists, loads, and is of its arch)."""
    from mgmodel.pretrained import resolve_checkpoint

    resolved = resolve_checkpoint(path, arch=_pretrained_arch(policy or "network")).resolve()
    make_policy(policy or "network", checkpoint=resolved)
    return str(resolved)


def _checkpoints(policies: list[str], given: list[str]) -> dict[str, str]:
    """Map each network policy to its checkpoint path from ``--checkpoint [POLICY=]PATH`` flags
    (``pretrained``: the shipped network)."""
    from mgmodel.pretrained import resolve_checkpoint

    wanted = [p for p in dict.fromkeys(policies) if p in NETWORK_POLICIES]
    plain, named = [], {}
    for item in given:
        name, sep, path = item.partition("=")
        if sep and name in NETWORK_POLICIES:
            named[name] = path
        else:
            plain.append(item)
    if len(plain) > 1:
        raise DataError(f"--checkpoint: {len(plain)} plain paths given; name them as POLICY=PATH")
    stray = [n for n in named if n not in wanted] + (["(plain)"] if plain and not wanted else [])
    if stray:
        raise DataError(f"--checkpoint given for {', '.join(stray)} but no such --policy is listed")
    out = {}
    for name in wanted:
        path = named.get(name) or (plain[0] if plain else None)
        if not path:
            raise DataError(f"--policy {name} needs a checkpoint: pass --checkpoint PATH")
        resolved = resolve_checkpoint(path, arch=_pretrained_arch(name))
        if not resolved.is_file():
            raise DataError(f"--checkpoint {path}: no such file")
        out[name] = str(resolved)
    return out


def _pretrained_arch(policy: str) -> str:
    """The arch whose shipped network ``--checkpoint pretrained`` means for ``policy`` (mag: mag-bg's)."""
    from mgmodel.pretrained import SHIPPED

    return next((arch for arch in NETWORK_POLICIES.get(policy, ()) if arch in SHIPPED), "metagrasp")


def _claim_evaluation_outputs(args, inputs: list[str]) -> None:
    """--out and --record checked from the arguments alone, so a bad one fails before the first scene."""
    from mgdata.files.outputs import same_path

    from mgrobot.replay.maps import maps_path

    if args.out:
        claim_output(args.out, inputs, force=True, folder=True)  # an existing folder takes new results
        for name in (RESULTS_NAME, PLOT_NAME, CONFIG_FILE):
            claim_output(Path(args.out) / name, inputs, force=args.force)
    if args.record:
        if args.out and same_path(args.record, args.out):
            raise DataError(f"--record {args.record}: is the --out folder; give the recording a file name")
        claim_output(args.record, inputs, force=args.force)
        claim_output(maps_path(args.record), inputs, force=args.force)


def _evaluate(args) -> int:
    if args.address and args.engine != "ray":
        raise DataError("--address: only with --engine ray")
    if args.record and args.engine == "ray":
        raise DataError("--record: not with --engine ray (the attempts stay on the nodes); record a local run")
    run, scenario = _evaluation_options(args)
    paths = _checkpoints(list(run.policy), list(run.checkpoint))
    with removed_if_failed(args.out, Path(args.record).parent if args.record else None):
        _claim_evaluation_outputs(args, [*paths.values(), *(s for s in run.objects if s not in SET_NAMES),
                                         *([args.config] if args.config else [])])
        return _run_evaluation(args, run, scenario, paths)


def _evaluation_options(args) -> tuple[EvaluationRun, dict]:
    """The run's and its scenarios' options: --config's, with the flags given over them; checked
    before any work (the image size may still be left to the checkpoint's)."""
    loaded = read_config(args.config, (EvaluationRun, ScenarioConfig)) if args.config else {}
    values = {**loaded, **given(args, EvaluationRun), **given(args, ScenarioConfig)}
    mine = {f.name for f in fields(EvaluationRun)}
    try:
        run = EvaluationRun(**{k: v for k, v in values.items() if k in mine})
        scenario = {k: v for k, v in values.items() if k not in mine}
        ScenarioConfig(**scenario)
    except FieldError as e:
        raise _as_flag(e) from None
    vars(args).update({**asdict(run), **scenario})  # results.json records the options as resolved
    return run, scenario


def _run_evaluation(args, run: EvaluationRun, scenario: dict, paths: dict) -> int:
    from contextlib import nullcontext

    from mgrobot.evaluation import TrialRecorder, evaluate_all, format_table, write_results
    from mgrobot.sim.objects import resolve_sets

    models = {name: load_model(path) for name, path in paths.items()}
    sets = resolve_sets(list(run.objects), skip_bad=True, units=run.units, collision=run.collision)
    trained_at = {name: m.config.input_size for name, m in models.items() if hasattr(m, "config")}
    image_size = scenario.get("image_size") or next(iter(trained_at.values()), IMAGE_SIZE)
    for name, size in trained_at.items():
        if size != image_size:
            print(f"metagrasp evaluate: note: {name} was trained on {size}² images, evaluated on {image_size}²",
                  file=sys.stderr)
    try:
        config = ScenarioConfig(**{**scenario, "image_size": image_size})
    except FieldError as e:
        raise _as_flag(e) from None
    policies, scenarios = list(run.policy), list(run.scenario)
    if args.engine == "ray":
        from mgrobot.evaluation.engine_ray import evaluate_all_ray

        results = evaluate_all_ray(policies, scenarios, sets, config, checkpoints=paths, address=args.address)
    else:
        with TrialRecorder(args.record, args.record_maps) if args.record else nullcontext() as recorder:
            results = evaluate_all(policies, scenarios, sets, config, models=models, checkpoints=paths,
                                   recorder=recorder)
    print(format_table(results))
    if args.out:
        json_path, plot_path = write_results(results, args.out, {k: v for k, v in vars(args).items() if k != "func"})
        resolved = {**asdict(run), "checkpoint": tuple(f"{n}={p}" for n, p in paths.items()), **asdict(config)}
        config_path = write_config(Path(args.out) / CONFIG_FILE, resolved)
        print(f"wrote {json_path}, {plot_path} and {config_path}")
    for r in results:
        print(f"{r.policy} {r.scenario} {r.set}: {r.attempts_per_s:.1f} attempts/s "
              f"({r.run_s:.1f} s, set-up {r.setup_s:.1f} s)", file=sys.stderr)
    return 0


def _claim_rrd(save: str | None, inputs: list[str], force: bool) -> None:
    """``--save``: a new ``.rrd`` file (an existing one only with ``--force``), never an input."""
    from mgdata.files.outputs import same_path

    if save is None:
        return
    for src in inputs:
        if same_path(save, src):
            raise DataError(f"{save}: is the input {src}; choose another output, the input is never overwritten")
    if Path(save).suffix.lower() != ".rrd":
        raise DataError(f"--save {save}: give a .rrd file name (Rerun's recording format)")
    claim_output(save, inputs, force=force)


def _view(args) -> int:
    import contextlib

    from mgdata.datasets.dataset import expand_inputs
    from mgdata.formats import format_of, iter_episodes
    from mgdata.files.remote import is_remote, local_copy

    from mgrobot.replay.view import view

    from mgrobot.replay.meshes import recorded_meshes

    selection = resolve_into(args, ViewOptions).selection()
    if args.connect:
        require_listener(args.connect)
    paths = expand_inputs(args.paths, kind="zarr")
    _claim_rrd(args.save, [*args.paths, *paths], args.force)
    with contextlib.ExitStack() as copies:  # a log whose reader seeks is read (episodes, meshes) from a local copy
        paths = [copies.enter_context(local_copy(p)) if is_remote(p) and format_of(p).seeks else p for p in paths]
        meshes = recorded_meshes(paths)  # the objects in 3D when the files carry their meshes

        def show(connect: str | None) -> str:
            n = view(iter_episodes(paths), save=args.save, limit=args.limit,
                     meshes=meshes if meshes.meshes else None, connect=connect, selection=selection)
            return f"logged {n} episodes to {args.save or connect or 'the Rerun viewer'}"

        return _show(args, show)


def _replay(args) -> int:
    from mgdata.datasets.dataset import expand_inputs

    from mgrobot.replay.trials import load_meshes, load_trials, replay

    selection = resolve_into(args, ReplayOptions).selection()
    if args.connect:
        require_listener(args.connect)
    expand_inputs([args.run], kind="mcap")  # a collection folder missing a part its manifest names: refused here
    _claim_rrd(args.save, [args.run], args.force)
    if args.frames:
        frames = Path(args.frames)
        empty = frames.is_dir() and not any(frames.iterdir())
        claim_output(frames, [args.run], force=args.force or empty, folder=True)
    meshes = load_meshes(args.run)  # first: a damaged mesh is named, not found as the file's bad checksum
    episodes, maps = load_trials(args.run, args.trials, selection)
    if args.frames:
        from mgrobot.replay.frames import write_frames

        written = write_frames(episodes, args.frames, maps, meshes=meshes)
        print(f"rendered {len(written)} trials to {args.frames}/")
    if args.save or args.connect or args.serve or not args.frames:
        def show(connect: str | None) -> str:
            n = replay(episodes, save=args.save, maps=maps, meshes=meshes, connect=connect)
            return f"replayed {n} trials " + (f"to {args.save or connect}" if args.save or connect else
                                               "in the Rerun viewer")

        return _show(args, show)
    return 0


def _register_objects(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("objects", help="list an object set (and draw it)",
                       description="List the objects of SPEC — one line each: id, size in its rest pose (cm), mass, "
                                   "convex collision parts — and with --sheet render them with SAPIEN into a grid "
                                   "picture (one scene, an oblique camera framed to each object, its id and size "
                                   "under it).")
    p.add_argument("spec", metavar="SPEC",
                   help=f"an embedded set ({', '.join(SET_NAMES)}), {PROCEDURAL}[:N[:SEED]], or a mesh folder")
    p.add_argument("--sheet", metavar="OUT.png", help="also write the picture here (whole or not at all)")
    p.add_argument("--force", action="store_true", help="replace an existing --sheet file")
    add_options(p, ObjectsOptions)
    p.set_defaults(func=_objects)
    one_line_errors(p)


def _objects(args) -> int:
    from mgrobot.sim.objects import resolve_objects

    resolve_into(args, ObjectsOptions)
    if args.sheet:
        claim_output(args.sheet, [args.spec], force=args.force)
    name, models = resolve_objects(args.spec, skip_bad=True, units=args.units, collision=args.collision)
    chosen = models[:args.limit] if args.limit else models
    print(f"{'id':<34} {'size (cm)':>18} {'mass (g)':>9} {'parts':>6}")
    for m in chosen:
        e = m.extents * 100
        print(f"{m.id:<34} {f'{e[0]:.1f} x {e[1]:.1f} x {e[2]:.1f}':>18} {m.mass * 1000:>9.0f} {len(m.parts):>6}")
    print(f"{len(chosen)} of {len(models)} objects of {name}", file=sys.stderr)
    if args.sheet:
        from mgrobot.sim.gallery import write_gallery

        write_gallery(args.sheet, chosen)
        print(f"picture of {len(chosen)} objects: {args.sheet}", file=sys.stderr)
    return 0
