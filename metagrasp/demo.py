"""``metagrasp demo``: the whole pipeline on a fresh machine, through the same verbs a user runs.

collect (CGS, embedded train set) → inspect (contact sheet) → train (small preset, on-the-fly
22× augmentation, held-out objects) → predict (affordance maps of one held-out image) →
evaluate on household (network vs random vs antipodal, trials recorded), and the shipped
pretrained network on the same scenes beside it, under its own rule (flip and the clear rule, as
the headline evaluates it) → Rerun recordings of
the dataset and of the evaluation trials, and the first trials' replays rendered to PNG. Every
step is resumable: running the demo again continues where a killed run stopped and redoes only
the evaluation.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from mgdata.options import CONFIG_FILE, add_config_flag, add_options, check, option, resolve_into, write_config


#: What the demo trains with beyond ``train``'s defaults (the recipe's optimizer, which trains from
#: scratch at 224² in minutes where the paper's plain SGD at lr 1e-3 with the probability clip stalls):
#: whole images, as its measured run did.
TRAIN_RECIPE = ("--crop", "0")
#: The network's own rule, as the headline evaluates it: the demo's shipped network and the recipe's
#: on-policy rounds pick with it.
OWN_RULE = ("--tta", "flip", "--rule", "clear")


@dataclass(frozen=True)
class DemoOptions:
    """What a demo run is; each field declares its flag (:func:`mgdata.options.option`), and the run
    records them in DIR/config.json, which ``--config`` reads back."""

    out: str = option("metagrasp-demo", metavar="DIR", default_text="./metagrasp-demo", help="report folder")
    samples: int = option(1500, metavar="N", low=64, help="episodes to collect")
    steps: int = option(1500, metavar="S", low=1, help="training steps of batch 8")
    grasps: int = option(5, metavar="G", low=1, help="evaluation grasps per household object")
    workers: int = option(2, metavar="N", low=1, help="collector processes")
    seed: int = option(0, metavar="S", low=0, help="seed of every step")

    def __post_init__(self):
        check(self)


def register(sub: argparse._SubParsersAction) -> None:
    from mgdata.cliargs import one_line_errors

    p = sub.add_parser("demo", help="the whole pipeline in one command (≈ 6 min on 2 cores)",
                       description="Collect a small dataset on the embedded train set, train the small network with "
                                   "augmentation, evaluate it on household against the random and antipodal baselines, "
                                   f"and write a report folder (table, plots, contact sheet, affordance maps, .rrd, "
                                   f"and {CONFIG_FILE}: the options, for --config).")
    add_options(p, DemoOptions)
    add_config_flag(p, f"a demo's DIR/{CONFIG_FILE}")
    p.set_defaults(func=recorded(DemoOptions, run_demo))
    one_line_errors(p)


def recorded(options, run):
    """The handler of a multi-verb job (the demo, the recipe, the reproduction): ``run`` with its
    ``options`` resolved (``--config``, the flags given over it) and written to DIR/config.json
    before its first step, so a killed or finished job can be run again from that file."""
    def handler(args) -> int:
        resolved = resolve_into(args, options)
        Path(resolved.out).mkdir(parents=True, exist_ok=True)
        write_config(Path(resolved.out) / CONFIG_FILE, asdict(resolved))
        return run(args)
    return handler


def run_step(job: str, title: str, argv: list[str]) -> None:
    """One step of a multi-verb job (the demo, the recipe): the verb's command line shown, then run in
    this process; a failed step stops the job with a one-line error that says how to continue."""
    import shlex

    from metagrasp.cli import main

    print(f"\n== {title}\n   metagrasp {shlex.join(argv)}", file=sys.stderr, flush=True)
    code = main(argv)
    if code:
        from mgdata.errors import DataError

        raise DataError(f"{job} step '{title}' failed (exit {code}); fix it and run the {job} again to continue")


def _step(title: str, argv: list[str]) -> None:
    run_step("demo", title, argv)


def run_demo(args) -> int:
    from mgdata.files.atomic import write_text

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data, run, ev, ev_pre = out / "data", out / "run", out / "eval", out / "eval-pretrained"
    started = time.perf_counter()
    resume = ["--resume"] if (data / "collect.json").exists() else []
    _step("1/6 collect grasp episodes in SAPIEN (corrective grasp strategy)",
          ["collect", "--objects", "train", "--samples", str(args.samples), "--workers", str(args.workers),
           "--seed", str(args.seed), "--out", str(data), *resume])
    shards = sorted(str(p) for p in data.glob("shard-*.zarr"))
    _step("2/6 inspect the dataset",
          ["inspect", *shards, "--grid", str(out / "contact_sheet.png"), "--seed", str(args.seed), "--force"])
    resume = ["--resume"] if (run / "last.pt").exists() else []
    _step("3/6 train the affordance interpreter network (small preset, 22× augmentation on the fly)",
          ["train", "--data", *shards, "--out", str(run), "--steps", str(args.steps), "--seed", str(args.seed),
           *TRAIN_RECIPE, *resume])
    checkpoint = run / "best.pt" if (run / "best.pt").exists() else run / "last.pt"
    image = _held_out_image(data, checkpoint, out / "held_out.png")
    if image is not None:
        _step("4/6 predict the affordance maps of a held-out image",
              ["predict", str(image), "--checkpoint", str(checkpoint), "--out", str(out / "affordance.png"),
               "--force"])
    trials = ev / "trials.mcap"
    # --force below: a second run of the demo redoes these steps over its own earlier outputs
    _step("5/6 evaluate on household: network vs random vs antipodal (singular objects)",
          ["evaluate", "--policy", "network", "random", "antipodal", "--checkpoint", str(checkpoint),
           "--scenario", "singular", "--objects", "household", "--grasps", str(args.grasps),
           "--seed", str(args.seed), "--out", str(ev), "--record", str(trials), "--force"])
    _step("   the shipped pretrained network on the same scenes, under its own rule (--checkpoint pretrained)",
          ["evaluate", "--policy", "network", "--checkpoint", "pretrained", *OWN_RULE, "--scenario", "singular",
           "--objects", "household", "--grasps", str(args.grasps), "--seed", str(args.seed), "--out", str(ev_pre),
           "--force"])
    _step("6/6 Rerun recordings: the dataset and the evaluation trials",
          ["view", *shards, "--limit", "200", "--save", str(out / "dataset.rrd"), "--force"])
    _step("   replay", ["replay", str(trials), "--trials", "30", "--save", str(out / "trials.rrd"),
                        "--frames", str(out / "frames"), "--force"])
    minutes = (time.perf_counter() - started) / 60
    table = json.loads((ev / "results.json").read_text())["table"]
    pretrained = json.loads((ev_pre / "results.json").read_text())["table"]
    table = (f"Trained here ({args.samples} episodes, {args.steps} steps):\n{table}\n\n"
             f"The shipped pretrained network under its own rule ({' '.join(OWN_RULE)}), same scenes:\n"
             f"{pretrained}")
    made = sorted([out / "contact_sheet.png", out / "affordance.png", run / "curves.png", ev / "success_rate.png",
                   ev / "results.json", ev_pre / "results.json", out / "dataset.rrd", out / "trials.rrd",
                   out / "frames", data, run])
    listing = "\n".join(f"- `{p.relative_to(out)}`" for p in made if p.exists())
    write_text(out / "REPORT.md", f"# MetaGrasp demo\n\n```\n{table}\n```\n\n{listing}\n")
    print(f"\n{table}\n\ndemo finished in {minutes:.1f} min; everything is in {out}/:")
    for name, what in (("REPORT.md", "the table and this list"), ("contact_sheet.png", "64 collected samples"),
                       ("run/curves.png", "training loss and held-out metrics"),
                       ("affordance.png", "affordance maps of a held-out image"),
                       ("eval/success_rate.png", "success rates with 95 % intervals"),
                       ("dataset.rrd", "rerun dataset.rrd"), ("trials.rrd", "rerun trials.rrd (3D replay)"),
                       ("frames", "the first trials' replays rendered to PNG")):
        if (out / name).exists():
            print(f"  {str(out / name):<40} {what}")
    return 0


def _held_out_image(data: Path, checkpoint: Path, dest: Path) -> Path | None:
    """The pre-grasp image of an episode whose object the training run held out."""
    from mgdata.files.atomic import write_png
    from mgdata.zarr import open_dataset
    from mgmodel.checkpoint import load_checkpoint

    held = set(load_checkpoint(checkpoint)["data"].get("val_objects") or [])
    dataset = open_dataset(sorted(str(p) for p in data.glob("shard-*.zarr")))
    for i in range(len(dataset)):
        ep = dataset.episode(i)
        if not held or ep.objects[0].id in held:
            write_png(dest, ep.pre_rgb)
            return dest
    return None
