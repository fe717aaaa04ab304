"""``metagrasp recipe``: the headline network from a fresh clone — collect, train, export.

collect (CGS on the procedural object set, random poses, randomized scenes) →
train (small preset, 22× augmentation on the fly, on 128² windows around each grasp — 2.7× the
samples a second of whole images —, held-out objects) → ``DIR/metagrasp.pt``, the
best checkpoint without optimizer state and with its provenance (this command, the data seed, the
commit): what ``tools/ship_pretrained.py`` turns into the shipped ``--checkpoint pretrained``.
Every step resumes: running the recipe again continues a killed run. ``--evaluate`` adds the
development yardstick (network against antipodal on household, singular).
"""

from __future__ import annotations

import argparse
import datetime
import shlex
import sys
import time
from pathlib import Path

from metagrasp.demo import TRAIN_RECIPE, run_step

#: The window side the recipe trains on (``train --crop``): 2.7x the samples/s of whole 224² images.
CROP = 128


def train_settings(crop: int = CROP) -> tuple[str, ...]:
    """The demo's measured training settings (metagrasp.demo.TRAIN_RECIPE) on the small network, on
    ``crop``-px windows: what the recipe trains with, and the data-efficiency curve at each size."""
    return ("--preset", "small", "--arch", "metagrasp", "--augment", "random", "--crop", str(crop), *TRAIN_RECIPE)


TRAIN_SETTINGS = train_settings()
#: ``--scale``: (episodes, training steps, evaluation grasps per object). ``full`` fits in
#: 90 minutes on 2 cores; ``tiny`` is the end-to-end test.
SCALES = {"full": (20000, 10000, 10), "paper": (6370, 10000, 10), "tiny": (64, 4, 1)}


def register(sub: argparse._SubParsersAction) -> None:
    from mgdata.cliargs import at_least, one_line_errors

    p = sub.add_parser("recipe", help="collect + train the headline network and export it (≈ 90 min on 2 cores)",
                       description="Collect grasp episodes with the corrective grasp strategy, train the small "
                                   "network with 22x augmentation on held-out objects, and export DIR/metagrasp.pt "
                                   "(the best checkpoint with its provenance: this command, the data seed, the "
                                   "commit), which tools/ship_pretrained.py makes the shipped --checkpoint "
                                   "pretrained. Running it again continues a killed run.")
    p.add_argument("--out", default="metagrasp-recipe", metavar="DIR", help="run folder (default ./metagrasp-recipe)")
    p.add_argument("--scale", choices=SCALES, default="full",
                   help="full (default: " + ", ".join(f"{k} = {v[0]} episodes / {v[1]} steps"
                                                        for k, v in SCALES.items()) + ")")
    p.add_argument("--objects", default="procedural", metavar="SET|DIR",
                   help="training objects (default procedural: the generated set of 2,000)")
    p.add_argument("--samples", type=at_least(16), metavar="N", help="episodes to collect (default: the scale's)")
    p.add_argument("--steps", type=at_least(1), metavar="S", help="training steps of batch 8 (default: the scale's)")
    p.add_argument("--workers", type=at_least(1), default=2, metavar="N", help="collector processes (default 2)")
    p.add_argument("--seed", type=at_least(0), default=0, metavar="S", help="seed of every step (default 0)")
    p.add_argument("--evaluate", action="store_true",
                   help="then evaluate the network against antipodal on household (singular)")
    p.set_defaults(func=run_recipe)
    one_line_errors(p)


def _step(title: str, argv: list[str]) -> None:
    run_step("recipe", title, argv)


def run_recipe(args) -> int:
    from mgdata import __version__
    from mgmodel.pretrained import current_commit, export_weights

    samples, steps, grasps = SCALES[args.scale]
    samples, steps = args.samples or samples, args.steps or steps
    objects = args.objects
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data, run = out / "data", out / "run"
    started = time.perf_counter()
    resume = ["--resume"] if (data / "collect.json").exists() else []
    _step("1/3 collect grasp episodes (corrective grasp strategy)",
          ["collect", "--objects", objects, "--samples", str(samples), "--workers", str(args.workers),
           "--seed", str(args.seed), "--out", str(data), *resume])
    resume = ["--resume"] if (run / "last.pt").exists() else []
    _step("2/3 train the affordance interpreter network",
          ["train", "--data", str(data), "--out", str(run), "--steps", str(steps), "--seed", str(args.seed),
           *TRAIN_SETTINGS, *resume])
    best = run / "best.pt" if (run / "best.pt").exists() else run / "last.pt"
    command = (f"metagrasp recipe --scale {args.scale} --objects {shlex.quote(objects)} --samples {samples} "
               f"--steps {steps} --workers {args.workers} --seed {args.seed}")
    provenance = {"command": command, "data_seed": args.seed, "commit": current_commit(),
                  "software_version": __version__, "created": datetime.date.today().isoformat(),
                  "objects": objects, "samples": samples, "steps": steps, "checkpoint": best.name}
    weights = export_weights(best, out / "metagrasp.pt", provenance)
    print(f"\n== 3/3 exported {weights} ({weights.stat().st_size / 2**20:.1f} MB)", file=sys.stderr)
    if args.evaluate:
        _step("evaluate: network against antipodal on household (singular)",
              ["evaluate", "--policy", "network", "antipodal", "--checkpoint", str(weights), "--objects",
               "household", "--grasps", str(grasps), "--seed", str(args.seed), "--out", str(out / "eval"),
               "--force"])
    minutes = (time.perf_counter() - started) / 60
    print(f"recipe finished in {minutes:.1f} min: {weights}; ship it with "
          f"`python tools/ship_pretrained.py {shlex.quote(str(weights))}`")
    return 0
