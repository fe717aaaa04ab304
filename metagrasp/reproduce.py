"""``metagrasp reproduce``: the paper's Table I and II comparisons and the augmentation ablation, one command.

collect CGS episodes and as many with the random rule (the paper's "no CGS") on the procedural training
set → train, on one budget (the recipe's settings: :func:`metagrasp.recipe.train_settings`, with each
arch's :data:`TRAIN_FLAGS`), the AIN on each, MAG (``mag-bg``, the variant that learns)
on the CGS data, and for the ablation the AIN on the same CGS data with flip-only and no augmentation →
evaluate the paper's protocol through ``metagrasp
evaluate`` (same seed, so every network meets the same scenes) → ``DIR/table1.md``, ``table2.md``,
``ablation.md`` and ``results.json``: the paper's number beside ours in every cell, 95 % Wilson
intervals, and a verdict per claim of the paper. Every step resumes: a finished step is skipped, a killed one continued.

The paper's sensing throughout: the RGB-only network, collected and evaluated with ``--sensor ideal``
(the rendered image and the simulator's masks). The paper's T1/T2/T3 are real workspace textures; ours are the three
unseen procedural ones of ``--scenario texture`` (checker, wood, cloth), in that order.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

from mgdata.options import CONFIG_FILE, add_config_flag, add_options, check, option

from metagrasp.demo import recorded, run_step
from metagrasp.recipe import CROP, train_settings

__all__ = ["CLAIMS", "PAPER", "SCALES", "TABLES", "TRAIN_FLAGS", "ReproduceOptions", "Scale", "cells_of", "register",
           "report", "verdict"]

#: Household and adversarial: the paper's two test sets.
SETS = ("household", "adversarial")
#: Workspace textures standing for the paper's T1, T2, T3 (``evaluate --scenario texture``).
TEXTURES = {"T1": "checker", "T2": "wood", "T3": "cloth"}
#: The training object set: the procedural stand-in for the paper's 35 3DNet objects, never an evaluation set.
OBJECTS = "procedural"
SENSING = ("RGB-only network; collected and evaluated with `--sensor ideal` (rendered RGB image, the simulator's "
           "object masks)")
#: Each arch's training flags beyond the recipe's, passed explicitly. The AIN trains with the recipe's
#: own settings, which learn by 10,000 steps on the small scale's 1,000 CGS episodes (held-out graspable
#: accuracy 0.19; at 1,500 steps every loss normalisation tried stayed near 0); MAG keeps Zeng et al.'s
#: weighted mean, which made it learn (docs/results.md).
TRAIN_FLAGS = {"metagrasp": (), "mag-bg": ("--reduction", "weight")}


class Scale(NamedTuple):
    samples: int  # episodes of each collection (CGS, random rule)
    steps: int  # training steps of batch 8, every network
    grasps: int  # singular/texture: attempts per object
    rounds: int  # isolated/clutter: rounds
    image_size: int  # collected and evaluated image side
    crop: int  # train --crop (0: whole images)
    minutes: str  # wall time on this machine's 2 cores, measured or estimated


#: ``paper`` is the paper's 6,370 episodes and protocol; ``small`` a scaled-down run; ``tiny`` the end-to-end
#: test (as small as the tools allow: 64² images, whole-image training, one grasp per object, one round).
SCALES = {
    "tiny": Scale(16, 4, 1, 1, 64, 0, "≈ 5-7 min (measured at load 10-12)"),
    "small": Scale(1000, 10000, 5, 3, 224, CROP, "≈ 1.5 h idle (estimated: ≈ 15 min per network); measured "
                                                 "1 h 49 min on cores shared with other work (load 4-14)"),
    "paper": Scale(6370, 10000, 20, 10, 224, CROP, "≈ 2.5 h idle (estimated: the small run's trainings, 6.4x its "
                                                   "collections, 4x its evaluations)"),
}

#: The paper's numbers (metagrasp-paper.tex, Table I and §V): (rate %, ± %) or (successes, attempts).
PAPER = {
    "mag/singular/household": "77 ± 0 %", "mag/singular/adversarial": "80 ± 6 %",
    "nocgs/singular/household": "85 ± 6 %", "nocgs/singular/adversarial": "89 ± 8 %",
    "ours/T1/household": "93 ± 6 %", "ours/T2/household": "92 ± 3 %", "ours/T3/household": "90 ± 4 %",
    "ours/T1/adversarial": "91 ± 3 %", "ours/T2/adversarial": "92 ± 7 %", "ours/T3/adversarial": "94 ± 1 %",
    "ours/isolated/household": "90 % (60/67)", "ours/isolated/adversarial": "94 % (60/64)",
    "ours/clutter/household": "87 % (93/107)",
}

#: The claims checked, each (text, better cell, worse cell, kind): "order" claims the first is higher;
#: "no cost" that the first (a texture) is not lower than the second (the grey workspace).
CLAIMS = (
    *((f"ours > no CGS ({s})", f"ours/singular/{s}", f"nocgs/singular/{s}", "order") for s in SETS),
    *((f"ours > MAG ({s})", f"ours/singular/{s}", f"mag/singular/{s}", "order") for s in SETS),
    *((f"MAG > random grasps ({s})", f"mag/singular/{s}", f"random/singular/{s}", "order") for s in SETS),
    *((f"texture {t} ({name}) costs nothing ({s})", f"ours/{t}/{s}", f"ours/singular/{s}", "no cost")
      for s in SETS for t, name in TEXTURES.items()),
    ("22x > flip only (household + adversarial)", "ours/singular/all", "flip/singular/all", "order"),
    ("flip only > none (household + adversarial)", "flip/singular/all", "none/singular/all", "order"),
)
TABLE_OF_CLAIM = {"ours > no CGS": "1", "ours > MAG": "1", "MAG > random": "1", "texture": "1", "22x": "ablation",
                  "flip only": "ablation"}


#: What ``--table`` may ask for.
TABLES = ("1", "2", "ablation")


def _scales_help() -> str:
    return "; ".join(f"{k} = {v.samples} + {v.samples} episodes, {v.steps} steps per network, {v.grasps} "
                     f"grasp(s)/object, {v.rounds} round(s), {v.image_size}² images: {v.minutes}"
                     for k, v in SCALES.items())


@dataclass(frozen=True)
class ReproduceOptions:
    """What a reproduction is; each field declares its flag (:func:`mgdata.options.option`), and the
    run records them in DIR/config.json, which ``--config`` reads back."""

    table: tuple[str, ...] = option(TABLES, nargs="+", choices=TABLES, default_text="all three: 1 2 ablation",
                                    help="which to produce")
    scale: str = option("small", choices=SCALES, help=_scales_help())
    out: str = option("metagrasp-reproduce", metavar="DIR", default_text="./metagrasp-reproduce", help="run folder")
    workers: int = option(2, metavar="N", low=1, help="collector processes")
    seed: int = option(0, metavar="S", low=0, help="seed of every step")

    def __post_init__(self):
        check(self)


def register(sub: argparse._SubParsersAction) -> None:
    from mgdata.cliargs import one_line_errors

    p = sub.add_parser("reproduce", help="the paper's Table I/II comparisons and the augmentation ablation",
                       description="Collect CGS and random-rule (no CGS) episodes on the procedural training set, "
                                   "train the AIN on each and MAG on the CGS data (and, for the ablation, the AIN "
                                   "with flip-only and no augmentation) on one budget, evaluate the paper's "
                                   "protocol (Table I: singular, household and adversarial, three unseen "
                                   "textures; Table II: isolated 6 objects, clutter 10 household objects) with the "
                                   "ideal sensor, and write DIR/table1.md, table2.md, ablation.md and results.json: "
                                   "the paper's number beside ours, 95 % Wilson intervals, a verdict per claim; "
                                   f"the options go to DIR/{CONFIG_FILE}, for --config. "
                                   "Running it again continues a killed run. Wall time on 2 cores: " + _scales_help())
    add_options(p, ReproduceOptions)
    add_config_flag(p, f"a reproduction's DIR/{CONFIG_FILE}")
    p.set_defaults(func=recorded(ReproduceOptions, run_reproduce))
    one_line_errors(p)


class _Run:
    """The steps of one reproduction: each a verb run in this process, skipped once its output is complete."""

    def __init__(self, args, scale: Scale):
        self.args, self.scale, self.out = args, scale, Path(args.out)
        self.steps_file = self.out / "steps.json"  # seconds per step, kept across resumed runs
        self.timings: dict[str, float] = json.loads(self.steps_file.read_text()) if self.steps_file.exists() else {}

    def step(self, name: str, title: str, argv: list[str], done: Path | None = None) -> None:
        if done is not None and done.exists():
            print(f"\n== {title}: done already ({done})", file=sys.stderr)
            return
        started = time.perf_counter()
        from mgdata.files.atomic import write_text

        run_step("reproduce", title, argv)
        self.timings[name] = round(self.timings.get(name, 0) + time.perf_counter() - started, 1)
        write_text(self.steps_file, json.dumps(self.timings, indent=1) + "\n")

    def collect(self, collector: str) -> Path:
        data = self.out / f"data-{collector}"
        resume = ["--resume"] if (data / "collect.json").exists() else []
        self.step(f"collect-{collector}", f"collect {self.scale.samples} episodes ({collector})",
                  ["collect", "--objects", OBJECTS, "--collector", collector, "--samples", str(self.scale.samples),
                   "--image-size", str(self.scale.image_size), "--workers", str(self.args.workers),
                   "--sensor", "ideal", "--seed", str(self.args.seed), "--out", str(data), *resume])
        return data

    def train(self, name: str, data: Path, arch: str = "metagrasp", augment: str = "random") -> Path:
        run = self.out / f"train-{name}"
        settings = [*train_settings(self.scale.crop), "--arch", arch, "--augment", augment]
        resume = ["--resume"] if (run / "last.pt").exists() else []
        self.step(f"train-{name}", f"train {arch} on {data.name} (augment {augment}, {self.scale.steps} steps)",
                  ["train", "--data", str(data), "--out", str(run), "--steps", str(self.scale.steps),
                   "--seed", str(self.args.seed), *settings, *TRAIN_FLAGS[arch], *resume])
        # the budget's end: best.pt is picked by grasp-point precision on a few dozen held-out positives,
        # noise that picked MAG's step 420 of 1,500 (docs/results.md)
        return run / "last.pt"

    def evaluate(self, name: str, policy: str, checkpoint: Path | None, scenarios: list[str],
                 sets: tuple[str, ...]) -> dict:
        ev = self.out / "eval" / name
        results = ev / "results.json"
        network = ["--checkpoint", str(checkpoint)] if checkpoint is not None else []
        self.step(f"eval-{name}", f"evaluate {name}: {' '.join(scenarios)} on {' '.join(sets)}",
                  ["evaluate", "--policy", policy, *network, "--scenario", *scenarios,
                   "--objects", *sets, "--grasps", str(self.scale.grasps), "--rounds", str(self.scale.rounds),
                   "--sensor", "ideal", "--seed", str(self.args.seed), "--out", str(ev), "--force"], done=results)
        return json.loads(results.read_text())


def cells_of(method: str, results: dict) -> dict:
    """``metagrasp evaluate``'s results.json as cells ``method/column/set`` → :class:`Rate`: singular and
    isolated/clutter by scenario, the texture scenario by T1/T2/T3, and ``method/singular/all`` pooled."""
    from mgrobot.evaluation.stats import Rate

    names = {v: k for k, v in TEXTURES.items()}
    cells = {}
    for r in results["results"]:
        if r["scenario"] == "texture":
            for texture, rate in r["per_texture"].items():
                cells[f"{method}/{names.get(texture, texture)}/{r['set']}"] = Rate(rate["successes"], rate["attempts"])
        else:
            cells[f"{method}/{r['scenario']}/{r['set']}"] = Rate(r["success"]["successes"], r["success"]["attempts"])
    singular = [cells[k] for k in cells if k.startswith(f"{method}/singular/")]
    if singular:
        cells[f"{method}/singular/all"] = Rate(sum(c.successes for c in singular), sum(c.attempts for c in singular))
    return cells


def verdict(first, second, kind: str = "order") -> str:
    """A claim's verdict from two :class:`Rate` s: "order" (first > second) holds where the first's interval
    lies above the second's, does not hold where below, and is inside the noise where they overlap; "no
    cost" (first not below second) holds unless the first's interval lies wholly below."""
    if not (first.attempts and second.attempts):
        return "not measured"
    (lo1, hi1), (lo2, hi2) = first.interval, second.interval
    overlap = lo1 <= hi2 and lo2 <= hi1
    if kind == "no cost":
        if hi1 < lo2:
            return "does not hold"
        return "holds (inside the noise)" if overlap and first.rate < second.rate else "holds"
    if overlap:
        return "inside the noise"
    return "holds" if first.rate > second.rate else "does not hold"


def _row(label: str, cells: dict, keys: list[str]) -> str:
    return f"| {label} | " + " | ".join(f"{cells[k].cell() if k in cells else '–'} (paper {PAPER.get(k, '–')})"
                                        for k in keys) + " |"


def report(cells: dict, header: str) -> dict[str, str]:
    """The markdown of table1.md, table2.md and ablation.md from the cells at hand (a table none of whose
    cells were measured is left out), each under ``header``, with its claims' verdicts."""
    out = {}
    claims = [(text, verdict(cells[a], cells[b], kind)) for text, a, b, kind in CLAIMS if a in cells and b in cells]

    def lines(table: str) -> str:
        mine = [f"- {text}: **{v}**" for text, v in claims
                if next(t for p, t in TABLE_OF_CLAIM.items() if text.startswith(p)) == table]
        return "\n".join(["", "", "Claims of the paper (95 % intervals; overlapping intervals: inside the noise):",
                          *mine]) if mine else ""

    head = "| method | household | adversarial |\n|---|---|---|"
    if any(k.startswith(("ours/singular/", "ours/T", "nocgs/", "mag/")) for k in cells):
        rows = [_row("Random grasps (no learning)", cells, [f"random/singular/{s}" for s in SETS]),
                _row("MAG (mag-bg, CGS data)", cells, [f"mag/singular/{s}" for s in SETS]),
                _row("Ours, no CGS (random rule)", cells, [f"nocgs/singular/{s}" for s in SETS]),
                _row("Ours, grey workspace (the training's)", cells, [f"ours/singular/{s}" for s in SETS]),
                *(_row(f"Ours, {t} ({name})", cells, [f"ours/{t}/{s}" for s in SETS]) for t, name in TEXTURES.items())]
        note = ("\nThe paper's T1/T2/T3 are real workspace textures, ours the three unseen procedural ones; our "
                "random, MAG, no-CGS and grey-workspace rows meet the same scenes (same seed). Dex-Net 2.0 "
                "(paper: 93 % adversarial) is not reproduced.")
        out["table1.md"] = "\n".join([f"# Table I: singular-object grasp success\n\n{header}\n", head, *rows]) + \
            "\n" + note + lines("1") + "\n"
    if any(k.startswith(("ours/isolated/", "ours/clutter/")) for k in cells):
        rows = [_row("Isolated, 6 objects", cells, [f"ours/isolated/{s}" for s in SETS]),
                _row("Clutter, 10 household objects", cells, ["ours/clutter/household", "ours/clutter/adversarial"])]
        out["table2.md"] = "\n".join([f"# Table II: multiple objects (grasp success)\n\n{header}\n", head,
                                      *rows]) + "\n"
    if any(k.startswith(("flip/", "none/")) for k in cells):
        head3 = "| augmentation | household | adversarial | both |\n|---|---|---|---|"
        rows = [f"| {label} | " + " | ".join(cells[k].cell() if k in cells else "–"
                                             for k in (f"{m}/singular/household", f"{m}/singular/adversarial",
                                                       f"{m}/singular/all")) + " |"
                for label, m in (("22x (flip x -5..+5 deg)", "ours"), ("flip only", "flip"), ("none", "none"))]
        out["ablation.md"] = "\n".join([f"# Augmentation ablation: singular, same CGS episodes, same steps\n\n"
                                        f"{header} The paper reports no number for this ablation.\n", head3,
                                        *rows]) + lines("ablation") + "\n"
    return out


def run_reproduce(args) -> int:
    from mgdata.files.atomic import write_text

    scale = SCALES[args.scale]
    tables = set(args.table)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    run = _Run(args, scale)
    started = time.perf_counter()
    cgs = run.collect("cgs")
    ours = run.train("ours", cgs)
    cells = {}
    if tables & {"1", "ablation"}:
        cells |= cells_of("ours", run.evaluate("ours-singular", "network", ours, ["singular"], SETS))
    if "1" in tables:
        cells |= cells_of("ours", run.evaluate("ours-texture", "network", ours, ["texture"], SETS))
        nocgs = run.train("nocgs", run.collect("random"))
        cells |= cells_of("nocgs", run.evaluate("nocgs-singular", "network", nocgs, ["singular"], SETS))
        mag = run.train("mag", cgs, arch="mag-bg")  # Fig. 6b: without the background loss MAG never learns the table
        cells |= cells_of("mag", run.evaluate("mag-singular", "mag", mag, ["singular"], SETS))
        cells |= cells_of("random", run.evaluate("random-singular", "random", None, ["singular"], SETS))
    if "2" in tables:
        cells |= cells_of("ours", run.evaluate("ours-isolated", "network", ours, ["isolated"], SETS))
        cells |= cells_of("ours", run.evaluate("ours-clutter", "network", ours, ["clutter"], ("household",)))
    if "ablation" in tables:
        for mode in ("flip", "none"):
            net = run.train(f"augment-{mode}", cgs, augment=mode)
            cells |= cells_of(mode, run.evaluate(f"augment-{mode}-singular", "network", net, ["singular"], SETS))
    command = f"metagrasp reproduce --table {' '.join(args.table)} --scale {args.scale} --seed {args.seed}"
    losses = ", ".join(f"{arch}: the recipe's settings" + (f" and `{' '.join(flags)}`" if flags else "")
                       for arch, flags in TRAIN_FLAGS.items())
    header = (f"`{command}`: {scale.samples} episodes per collection, {scale.steps} steps per network "
              f"({losses}), {scale.grasps} grasp(s) per object, {scale.rounds} round(s); {SENSING}.")
    pages = report(cells, header)
    for name, text in pages.items():
        write_text(run.out / name, text)
    results = {"command": command, "scale": scale._asdict(), "sensing": SENSING, "textures": TEXTURES,
               "cells": {k: {**c.to_dict(), "paper": PAPER.get(k)} for k, c in sorted(cells.items())},
               "claims": {text: verdict(cells[a], cells[b], kind) for text, a, b, kind in CLAIMS
                          if a in cells and b in cells},
               "step_seconds": run.timings, "steps_seconds_total": round(sum(run.timings.values()), 1)}
    write_text(run.out / "results.json", json.dumps(results, indent=1) + "\n")
    for name, text in pages.items():
        print(f"\n{text}")
    print(f"reproduce finished in {(time.perf_counter() - started) / 60:.1f} min: "
          f"{', '.join(shlex.quote(str(run.out / n)) for n in [*pages, 'results.json'])}")
    return 0
