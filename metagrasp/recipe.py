"""``metagrasp recipe``: the headline network from a fresh clone — collect, train, [on-policy rounds,] export.

collect (CGS on the procedural object set, random poses, randomized scenes; then a share of piles
of 8 of them, where CGS grasps one object among others — measured, they take the unseen textures'
loss from 6.2 to 2.7 points at equal yardstick) →
train (small preset, on the sensor's depth alone — ahead of colour and of colour with depth in
clutter, measured —, 22× augmentation on the fly, on 128² windows around each grasp — 2.7× the
samples a second of whole images —, held-out grasped objects: ``--split target``, as piles chain
all objects into one scene group) →
with ``--ensemble N``, N - 1 more trainings on the same data with the next seeds, read as one
network that averages their softmax (:class:`mgmodel.nets.Ensemble`) →
on-policy rounds (DAgger-like): the network itself, under its own rule, picks every grasp of a
new collection (``collect --policy network``), labelled by the same CGS rule, and each member is
fine-tuned on all the data so far (``train --init``) — it learns from the grasps it actually
makes, and where they fail →
``DIR/metagrasp.pt``, the members' best checkpoints as one network, without optimizer state and
with its provenance (this command, the data seed, the commit): what ``tools/ship_pretrained.py`` turns
into the shipped ``--checkpoint pretrained``. Every step resumes: running the recipe again
continues a killed run. ``--evaluate`` adds the development yardstick (network against antipodal
on household, singular). The ``full`` scale runs no round (the paper's method alone) unless
``--rounds R`` asks for them.
"""

from __future__ import annotations

import argparse
import datetime
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

from mgdata.options import CONFIG_FILE, add_config_flag, add_options, check, option

from mgmodel.choices import INPUTS
from mgmodel.options import CROP

from metagrasp.demo import OWN_RULE, recorded, run_step

#: The fine-tuning learning rate of an on-policy round: half the training's.
TUNE_LR = "0.005"
#: Objects in each scene of the pile collection (``collect --pile``).
PILE = 8
#: The pile collection's seed is the recipe's plus this (what was measured: seed 2 beside seed 0);
#: on-policy round r collects with seed + PILE_SEED + r, so no two collections share a seed.
PILE_SEED = 2


def train_settings(crop: int = CROP, lr: str | None = None) -> tuple[str, ...]:
    """What the recipe trains with beyond ``train``'s defaults, which are its own measured settings
    (the small network, 22x augmentation on the fly, 128² windows, momentum 0.9 at lr 0.01, no
    clip): the window side where it is another, and ``lr`` for an on-policy round's fine-tuning."""
    return (*(("--crop", str(crop)) if crop != CROP else ()), *(("--lr", lr) if lr is not None else ()))


class Scale(NamedTuple):
    samples: int  # CGS episodes of the first collection
    pile_samples: int  # CGS episodes of the pile collection beside it (0: none)
    steps: int  # training steps of batch 8
    grasps: int  # --evaluate: attempts per object
    rounds: int  # on-policy rounds
    ensemble: int  # networks trained with seeds seed, seed + 1, ... and shipped as one
    round_samples: int  # episodes each round collects with the network picking the grasps
    round_steps: int  # fine-tuning steps of each round


#: ``--scale``: ``full`` fits in 90 minutes on 2 cores; ``paper`` is the paper's 6,370 single-object
#: episodes; ``tiny`` is the end-to-end test, with one round. Rounds are off by default: measured on the
#: yardstick they stayed inside the noise on single objects and lost in clutter (README, "On-policy rounds").
#: ``full`` ships two networks as one: single seeds of the recipe differ by ten points on household; the
#: ensembles measured inside the noise of the seeds, with a narrower spread between them (README).
SCALES = {"full": Scale(20000, 3000, 10000, 10, 0, 2, 3000, 3000),
          "paper": Scale(6370, 0, 10000, 10, 0, 1, 3000, 3000), "tiny": Scale(64, 16, 4, 1, 1, 1, 16, 2)}


_SCALES_HELP = "; ".join(f"{k} = {v.samples} + {v.pile_samples} pile episodes / {v.steps} steps x {v.ensemble} "
                         f"network(s), rounds of {v.round_samples} episodes / {v.round_steps} steps"
                         for k, v in SCALES.items())


@dataclass(frozen=True)
class RecipeOptions:
    """What a recipe run is; each field declares its flag (:func:`mgdata.options.option`), and the run
    records them in DIR/config.json (None: the scale's), which ``--config`` reads back."""

    out: str = option("metagrasp-recipe", metavar="DIR", default_text="./metagrasp-recipe", help="run folder")
    scale: str = option("full", choices=SCALES, help=_SCALES_HELP)
    objects: str = option("procedural", metavar="SET|DIR", default_text="procedural: the generated set of 2,000",
                          help="training objects")
    samples: int | None = option(metavar="N", low=16, default_text="the scale's", help="episodes to collect")
    pile_samples: int | None = option(metavar="N", low=0, default_text="the scale's; 0: none",
                                      help=f"episodes of piles of {PILE} objects to collect beside them")
    steps: int | None = option(metavar="S", low=1, default_text="the scale's", help="training steps of batch 8")
    rounds: int | None = option(
        metavar="R", low=0, default_text="the scale's — none at full and paper, one at tiny; 0: the paper's method "
                                         "alone",
        help="on-policy rounds after the training: the network picks the grasps of a new collection, then is "
             "fine-tuned on all the data")
    ensemble: int | None = option(
        metavar="N", low=1, default_text="the scale's, 2 at full",
        help="train N networks on the same data with seeds S, S+1, ... and export them as one that averages their "
             "softmax")
    input: str = option("depth", choices=INPUTS,
                        help="what the network sees (train --input): the sensor's depth, alone (the shipped "
                             "network's: measured ahead of rgb and rgbd) or with the colour (rgbd), or rgb, the "
                             "paper's")
    workers: int = option(2, metavar="N", low=1, help="collector processes")
    seed: int = option(0, metavar="S", low=0, help="seed of every step")
    evaluate: bool = option(False, action="store_true",
                            help="then evaluate the network against antipodal on household (singular)")

    def __post_init__(self):
        check(self)


def register(sub: argparse._SubParsersAction) -> None:
    from mgdata.cliargs import one_line_errors

    p = sub.add_parser("recipe", help="collect + train the headline network and export it (≈ 67 min on 2 cores)",
                       description="Collect grasp episodes with the corrective grasp strategy, train the small "
                                   "network on the sensor's depth with 22x augmentation on held-out objects (at the "
                                   "full scale twice, seeds S and S+1, averaged as one network), and export "
                                   "DIR/metagrasp.pt "
                                   "(the best checkpoint with its provenance: this command, the data seed, the "
                                   "commit), which tools/ship_pretrained.py makes the shipped --checkpoint "
                                   f"pretrained. The options are recorded in DIR/{CONFIG_FILE}, for --config. "
                                   "Running it again continues a killed run.")
    add_options(p, RecipeOptions)
    add_config_flag(p, f"a recipe's DIR/{CONFIG_FILE}")
    p.set_defaults(func=recorded(RecipeOptions, run_recipe))
    one_line_errors(p)


def _step(title: str, argv: list[str]) -> None:
    run_step("recipe", title, argv)


def _best(run: Path) -> Path:
    return run / "best.pt" if (run / "best.pt").exists() else run / "last.pt"


def _resume(done: Path) -> list[str]:
    return ["--resume"] if done.exists() else []


def _export(dest: Path, members: list[Path], provenance: dict) -> Path:
    """``members``' best checkpoints as one network (the first alone where there is one) at ``dest``."""
    from mgmodel.pretrained import export_weights

    return export_weights(_best(members[0]), dest, provenance, members=[_best(m) for m in members[1:]])


def _picker(dest: Path, members: list[Path], commit: str, seed: int) -> Path:
    """The ensemble of ``members`` as one network, for a round's collection to pick with; written
    once, so a resumed round finds the same network its collection began with."""
    from mgdata import __version__

    if not dest.exists():
        _export(dest, members, {
            "command": f"metagrasp recipe: the ensemble that picks the grasps of {dest.stem}", "data_seed": seed,
            "commit": commit, "software_version": __version__, "created": datetime.date.today().isoformat()})
    return dest


def run_recipe(args) -> int:
    from mgdata import __version__
    from mgmodel.pretrained import current_commit

    scale = SCALES[args.scale]
    samples, steps = args.samples or scale.samples, args.steps or scale.steps
    piles = scale.pile_samples if args.pile_samples is None else args.pile_samples
    rounds = scale.rounds if args.rounds is None else args.rounds
    ensemble = args.ensemble or scale.ensemble
    objects = args.objects
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data, pile, run = out / "data", out / "pile", out / "run"
    total = 3 + bool(piles) + ensemble - 1 + rounds * (1 + ensemble)
    n = iter(range(1, total + 1))
    started = time.perf_counter()
    commit = current_commit()  # the code that collects and trains, not whatever is checked out at the export
    collect = ["collect", "--objects", objects, "--workers", str(args.workers)]
    _step(f"{next(n)}/{total} collect grasp episodes (corrective grasp strategy)",
          [*collect, "--samples", str(samples), "--seed", str(args.seed), "--out", str(data),
           *_resume(data / "collect.json")])
    collected = [data]
    if piles:
        _step(f"{next(n)}/{total} collect grasp episodes in piles of {PILE} objects",
              [*collect, "--samples", str(piles), "--pile", str(PILE), "--seed", str(args.seed + PILE_SEED),
               "--out", str(pile), *_resume(pile / "collect.json")])
        collected.append(pile)
    split = ["--split", "target"] if piles else []  # piles chain every object into one scene group
    members = [run, *(out / f"run-{k}" for k in range(1, ensemble))]  # run-k trains with seed + k
    for k, member in enumerate(members):
        what = "the affordance interpreter network" + (f" (ensemble member {k + 1} of {ensemble})" if ensemble > 1
                                                       else "")
        _step(f"{next(n)}/{total} train {what}",
              ["train", "--data", *map(str, collected), "--out", str(member), "--steps", str(steps),
               "--seed", str(args.seed + k), "--input", args.input, *split, *_resume(member / "last.pt")])
    for r in range(1, rounds + 1):
        policy_data = out / f"on-policy-{r}"
        picker = _picker(out / f"picker-{r}.pt", members, commit, args.seed) if ensemble > 1 else _best(members[0])
        _step(f"{next(n)}/{total} on-policy round {r}: the network picks every grasp of a new collection "
              "(its own rule)",
              [*collect, "--samples", str(scale.round_samples), "--seed", str(args.seed + PILE_SEED + r),
               "--policy", "network", "--checkpoint", str(picker), *OWN_RULE, "--out", str(policy_data),
               *_resume(policy_data / "collect.json")])
        collected.append(policy_data)
        tuned = [out / (f"tuned-{r}" + (f"-{k}" if k else "")) for k in range(ensemble)]
        for k, (member, fine) in enumerate(zip(members, tuned)):
            what = f" (ensemble member {k + 1} of {ensemble})" if ensemble > 1 else ""
            _step(f"{next(n)}/{total} on-policy round {r}: fine-tune the network{what} on all the data so far",
                  ["train", "--data", *map(str, collected), "--out", str(fine), "--init", str(_best(member)),
                   "--steps", str(scale.round_steps), "--seed", str(args.seed + k), "--eval-every",
                   str(max(1, scale.round_steps // 3)), "--input", args.input, *split,
                   *train_settings(lr=TUNE_LR), *_resume(fine / "last.pt")])
        members = tuned
    best = _best(members[0])
    command = (f"metagrasp recipe --scale {args.scale} --objects {shlex.quote(objects)} --samples {samples} "
               f"--pile-samples {piles} --steps {steps} --rounds {rounds} --ensemble {ensemble} "
               f"--input {args.input} --workers {args.workers} --seed {args.seed}")
    provenance = {"command": command, "data_seed": args.seed, "commit": commit,
                  "software_version": __version__, "created": datetime.date.today().isoformat(),
                  "objects": objects, "samples": samples, "pile_samples": piles, "pile_objects": PILE,
                  "steps": steps, "input": args.input, "checkpoint": str(best.relative_to(out)),
                  "on_policy_rounds": rounds, "on_policy_samples": scale.round_samples * rounds,
                  "on_policy_steps": scale.round_steps * rounds, "ensemble": ensemble,
                  "ensemble_checkpoints": [str(_best(m).relative_to(out)) for m in members[1:]]}
    weights = _export(out / "metagrasp.pt", members, provenance)
    print(f"\n== {total}/{total} exported {weights} ({weights.stat().st_size / 2**20:.1f} MB)", file=sys.stderr)
    if args.evaluate:
        _step("evaluate: network against antipodal on household (singular)",
              ["evaluate", "--policy", "network", "antipodal", "--checkpoint", str(weights), "--objects",
               "household", "--grasps", str(scale.grasps), "--seed", str(args.seed), "--out", str(out / "eval"),
               "--force"])
    minutes = (time.perf_counter() - started) / 60
    print(f"recipe finished in {minutes:.1f} min: {weights}; ship it with "
          f"`python tools/ship_pretrained.py {shlex.quote(str(weights))}`")
    return 0
