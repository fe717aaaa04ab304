"""Grasp evaluation with honest statistics: success rates with Wilson intervals, tables, plots, the verb.

:func:`evaluate` runs one policy through one scenario on one object set and returns an
:class:`EvalResult`; :func:`format_table` lays several results out as the paper's Table I (rows
sets, columns policies); :func:`write_results` writes ``results.json`` and a bar plot with the
intervals. ``metagrasp evaluate`` (:func:`register_evaluate`) does all three from the shell.

Success rates pool the attempts of a cell. The 95 % interval is Wilson's score interval, which
keeps its coverage at rates near 0 or 1 and at the small counts of a per-object row, where the
normal approximation does not. Attempts on one object are not independent (a bad pose stays
bad), so the pooled interval is optimistic; ``object_sd`` in results.json shows the spread
between objects.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from mgdata.errors import DataError

from mgrobot.evaluation.scenarios import SCENARIOS, UNSEEN_TEXTURES, Attempt, Round, ScenarioConfig
from mgdata.cliargs import at_least, one_line_errors

RESULTS_SCHEMA = "metagrasp.eval_results"
RESULTS_VERSION = "1.0"
PLOT_NAME = "success_rate.png"


def wilson_interval(successes: int, attempts: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; (nan, nan) for no attempts."""
    if not 0 <= successes <= attempts:
        raise ValueError(f"successes {successes} not within 0..attempts ({attempts})")
    if attempts == 0:
        return math.nan, math.nan
    try:
        from scipy.stats import binomtest
    except ImportError:
        return _wilson_closed_form(successes, attempts, confidence)
    ci = binomtest(successes, attempts).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def _wilson_closed_form(k: int, n: int, confidence: float) -> tuple[float, float]:
    from statistics import NormalDist

    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass(frozen=True)
class Rate:
    """k successes of n with its 95 % Wilson interval."""

    successes: int
    attempts: int

    @property
    def rate(self) -> float:
        return self.successes / self.attempts if self.attempts else math.nan

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.attempts)

    def cell(self) -> str:
        """The table cell: ``93.0 % [88.1, 96.2]``."""
        if not self.attempts:
            return "–"
        low, high = self.interval
        return f"{100 * self.rate:.1f} % [{100 * low:.1f}, {100 * high:.1f}]"

    def to_dict(self) -> dict:
        low, high = self.interval
        return {"successes": self.successes, "attempts": self.attempts, "rate": _num(self.rate),
                "ci95": [_num(low), _num(high)]}


def _num(x: float) -> float | None:
    return None if math.isnan(x) else round(x, 6)


def _rate(attempts: list[Attempt]) -> Rate:
    return Rate(sum(a.success for a in attempts), len(attempts))


@dataclass
class EvalResult:
    """Everything one (policy, scenario, set) run produced, and the statistics of it."""

    policy: str
    scenario: str
    set: str
    config: ScenarioConfig
    attempts: list[Attempt]
    rounds: list[Round] = field(default_factory=list)
    objects: int = 0  # models in the set
    setup_s: float = 0.0  # scene building and shader compile, outside the timed attempts
    run_s: float = 0.0
    replaced_lost: int = 0
    checkpoint: str | None = None

    @property
    def overall(self) -> Rate:
        return _rate(self.attempts)

    def per_object(self) -> dict[str, Rate]:
        groups = defaultdict(list)
        for a in self.attempts:
            groups[a.object_id].append(a)
        return {k: _rate(v) for k, v in sorted(groups.items())}

    def per_texture(self) -> dict[str, Rate]:
        groups = defaultdict(list)
        for a in self.attempts:
            groups[a.texture].append(a)
        return {k: _rate(v) for k, v in groups.items()}

    def columns(self) -> dict[str, Rate]:
        """Table columns this result fills: the policy, or one per texture (the paper's T1–T3)."""
        if self.scenario == "texture":
            return {f"{self.policy} {t}": r for t, r in self.per_texture().items()}
        return {self.policy: self.overall}

    @property
    def declutter(self) -> Rate | None:
        """Objects removed by grasps / objects placed, over all rounds (multi-object scenarios)."""
        if not self.rounds:
            return None
        return Rate(sum(r.removed for r in self.rounds), sum(r.placed for r in self.rounds))

    @property
    def attempts_per_object(self) -> float:
        placed = sum(r.placed for r in self.rounds) if self.rounds else len(self.per_object())
        return len(self.attempts) / placed if placed else math.nan

    @property
    def attempts_per_s(self) -> float:
        return len(self.attempts) / self.run_s if self.run_s > 0 else math.nan

    def object_spread(self) -> tuple[float, float]:
        """Mean and standard deviation of the per-object success rates (the paper averages objects)."""
        rates = [r.rate for r in self.per_object().values() if r.attempts]
        if not rates:
            return math.nan, math.nan
        mean = sum(rates) / len(rates)
        sd = math.sqrt(sum((x - mean) ** 2 for x in rates) / (len(rates) - 1)) if len(rates) > 1 else 0.0
        return mean, sd

    def to_dict(self, with_attempts: bool = True) -> dict:
        mean, sd = self.object_spread()
        d = {
            "policy": self.policy, "scenario": self.scenario, "set": self.set, "checkpoint": self.checkpoint,
            "objects_in_set": self.objects,
            "success": self.overall.to_dict(),
            "object_mean": _num(mean), "object_sd": _num(sd),
            "per_object": {k: r.to_dict() for k, r in self.per_object().items()},
            "per_texture": {k: r.to_dict() for k, r in self.per_texture().items()},
            "declutter": self.declutter.to_dict() if self.declutter else None,
            "attempts_per_object": _num(self.attempts_per_object),
            "reasons": dict(Counter(a.reason for a in self.attempts)),
            "replaced_lost": self.replaced_lost,
            "timing": {"setup_s": round(self.setup_s, 3), "run_s": round(self.run_s, 3),
                       "attempts_per_s": _num(self.attempts_per_s),
                       "plan_s_mean": _num(_mean([a.plan_s for a in self.attempts])),
                       "grasp_s_mean": _num(_mean([a.grasp_s for a in self.attempts]))},
            "rounds": [r.to_dict() for r in self.rounds],
        }
        if with_attempts:
            d["attempts"] = [a.to_dict() for a in self.attempts]
        return d


def _mean(xs: list[float]) -> float:
    return sum(xs) / len(xs) if xs else math.nan


def evaluate(policy, scenario: str, objects, *, config: ScenarioConfig | None = None, set_name: str | None = None,
             on_attempt=None, on_episode=None, checkpoint: str | None = None) -> EvalResult:
    """Run ``policy`` (a :class:`mgrobot.evaluation.policies.Policy`) through ``scenario`` on ``objects``.

    ``objects``: a set name, a mesh folder, or a list of :class:`mgrobot.sim.objects.ObjectModel`
    (named ``set_name``, default the first model's set); ``config`` defaults to the paper's
    protocol. ``on_attempt(attempt)`` and ``on_episode(episode)`` are called after every attempt.
    """
    from mgrobot.evaluation.scenarios import ScenarioRun, resolve_objects

    if isinstance(objects, (str, Path)):
        set_name, models = resolve_objects(str(objects))
    else:
        models = list(objects)
        if not models:
            raise DataError("objects: the list of models is empty")
        set_name = set_name or models[0].set
    config = config or ScenarioConfig()
    run = ScenarioRun(policy, scenario, models, set_name, config, on_attempt, on_episode).run()
    return EvalResult(policy.name, scenario, set_name, config, run.attempts, run.rounds, len(models),
                      run.setup_s, run.run_s, run.replaced_lost, checkpoint)


# ---------------------------------------------------------------- tables and plots

_TITLES = {"singular": "Singular-object grasp success rate",
           "isolated": "Multiple isolated objects: grasp success rate",
           "clutter": "Clutter: grasp success rate",
           "texture": "Unseen workspace textures: grasp success rate"}


def _cells(results: list[EvalResult], columns) -> dict[str, dict[str, Rate]]:
    """set → column → rate, merging the results that share a set (one per policy)."""
    cells: dict[str, dict[str, Rate]] = defaultdict(dict)
    for r in results:
        cells[r.set].update(columns(r))
    return dict(cells)


def format_table(results: list[EvalResult]) -> str:
    """Table I layout per scenario: rows = object sets, columns = policies (× textures), 95 % Wilson cells."""
    blocks = []
    for scenario in dict.fromkeys(r.scenario for r in results):
        rs = [r for r in results if r.scenario == scenario]
        columns = list(dict.fromkeys(c for r in rs for c in r.columns()))
        lines = [f"{_TITLES[scenario]} (95 % Wilson interval)", _grid(_cells(rs, EvalResult.columns), columns)]
        if scenario in ("isolated", "clutter"):
            lines += ["Declutter rate (objects removed / placed)",
                      _grid(_cells(rs, lambda r: {r.policy: r.declutter}), list(dict.fromkeys(r.policy for r in rs)))]
        counts = ", ".join(f"{r.set}/{r.policy}: {r.overall.attempts} attempts ({r.attempts_per_object:.1f}/object)"
                           for r in rs)
        lines.append(f"n = {counts}")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def _grid(cells: dict[str, dict[str, Rate]], columns: list[str]) -> str:
    rows = list(cells)
    body = [[row] + [cells[row][c].cell() if cells[row].get(c) else "–" for c in columns] for row in rows]
    header = ["Set"] + columns
    widths = [max(len(x) for x in col) for col in zip(header, *body)]

    def line(items):
        return " | ".join(x.ljust(w) for x, w in zip(items, widths)).rstrip()

    rule = "-+-".join("-" * w for w in widths)
    return "\n".join([line(header), rule] + [line(b) for b in body])


def plot_results(results: list[EvalResult], path: str | Path) -> Path:
    """Grouped bars per scenario (sets on x, one bar per column) with the Wilson intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = []
    for scenario in dict.fromkeys(r.scenario for r in results):
        rs = [r for r in results if r.scenario == scenario]
        panels.append((_TITLES[scenario], "success rate (%)", _cells(rs, EvalResult.columns)))
        if scenario in ("isolated", "clutter"):
            panels.append((f"{scenario.capitalize()}: objects removed / placed", "declutter rate (%)",
                           _cells(rs, lambda r: {r.policy: r.declutter})))
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(max(5.0, 4.6 * cols + 0.5), 4.4 * rows), squeeze=False)
    for ax, (title, ylabel, cells) in zip(axes.flat, panels):
        _bars(ax, cells, title, ylabel)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    fig.suptitle("bars: rate; whiskers: 95 % Wilson interval; label: successes/attempts", fontsize=8, y=0.995)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _bars(ax, cells: dict[str, dict[str, Rate]], title: str, ylabel: str):
    sets = list(cells)
    columns = list(dict.fromkeys(c for row in cells.values() for c in row))
    width = 0.8 / max(1, len(columns))
    for j, column in enumerate(columns):
        xs, rates = [], []
        for i, s in enumerate(sets):
            rate = cells[s].get(column)
            if rate is not None and rate.attempts:
                xs.append(i - 0.4 + width * (j + 0.5))
                rates.append(rate)
        ys = [100 * r.rate for r in rates]
        err = [[100 * (r.rate - r.interval[0]) for r in rates], [100 * (r.interval[1] - r.rate) for r in rates]]
        ax.bar(xs, ys, width * 0.92, yerr=err, capsize=3, label=column, error_kw={"elinewidth": 1})
        for x, r in zip(xs, rates):
            ax.text(x, 100 * r.interval[1] + 1.5, f"{100 * r.rate:.0f}\n{r.successes}/{r.attempts}", ha="center",
                    va="bottom", fontsize=6.5)
    ax.set_xticks(range(len(sets)), sets)
    ax.set_ylim(0, 125)
    ax.set_yticks(range(0, 101, 20))
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", ncol=min(len(columns), 3), frameon=False)


def write_results(results: list[EvalResult], out: str | Path, options: dict | None = None) -> tuple[Path, Path]:
    """``results.json`` (summaries, per-object rows, rounds, every attempt) and the plot, in ``out``.
    ``options``: the settings the results came from, stored beside them."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config = results[0].config if results else ScenarioConfig()
    doc = {"schema": RESULTS_SCHEMA, "schema_version": RESULTS_VERSION, "options": options,
           "config": dataclasses.asdict(config),
           "table": format_table(results), "results": [r.to_dict() for r in results]}
    json_path = out / "results.json"
    tmp = json_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(json_path)
    return json_path, plot_results(results, out / PLOT_NAME)


# ---------------------------------------------------------------- the verb


def register_evaluate(sub: argparse._SubParsersAction) -> None:
    """Define ``metagrasp evaluate`` on the CLI's subparsers."""
    from mgrobot.evaluation.policies import POLICIES

    p = sub.add_parser(
        "evaluate", help="evaluate grasp policies in simulation (success rates with 95 %% intervals)",
        description="Run grasp policies through the paper's evaluation scenarios and print a table shaped like its "
                    "Table I (rows object sets, columns policies, cells 'rate [95 % Wilson interval]'). With --out, "
                    "write DIR/results.json (summaries, per-object rows, every attempt) and DIR/" + PLOT_NAME + ". "
                    "The same --seed gives the same scenes for every policy.")
    p.add_argument("--policy", nargs="+", required=True, choices=POLICIES, metavar="POLICY",
                   help=f"one or more of {', '.join(POLICIES)}")
    p.add_argument("--checkpoint", action="append", default=[], metavar="[POLICY=]PATH",
                   help="checkpoint for network/mag; a plain PATH serves every network policy listed, "
                        "POLICY=PATH only that one (repeat the flag)")
    p.add_argument("--scenario", nargs="+", default=["singular"], choices=SCENARIOS, metavar="SCENARIO",
                   help=f"one or more of {', '.join(SCENARIOS)} (default singular)")
    p.add_argument("--objects", nargs="+", default=["household"], metavar="SET|DIR",
                   help="embedded object sets (household, adversarial, blocks, train) or folders of .obj/.stl/.glb "
                        "meshes (default household)")
    p.add_argument("--grasps", type=at_least(1), default=20, metavar="N",
                   help="singular/texture: attempts per object (default 20, the paper's)")
    p.add_argument("--rounds", type=at_least(1), default=10, metavar="N",
                   help="isolated/clutter: rounds (default 10, the paper's)")
    p.add_argument("--textures", nargs="+", default=list(UNSEEN_TEXTURES), metavar="TEXTURE",
                   help=f"texture scenario: workspace textures (default {' '.join(UNSEEN_TEXTURES)})")
    p.add_argument("--image-size", type=at_least(32), metavar="PX",
                   help="square image side (default: the network checkpoint's input size, else 224)")
    p.add_argument("--profile", choices=("default", "fast"), default="default",
                   help="physics and motion profile (default: default)")
    p.add_argument("--seed", type=at_least(0), default=0, metavar="S", help="seed of scenes and policies (default 0)")
    p.add_argument("--out", metavar="DIR", help="write results.json and the plot here")
    p.add_argument("--record", metavar="FILE.mcap",
                   help="also log every attempt as an episode (collector 'eval') to this MCAP file, and the "
                        "network policies' 16 affordance maps of the first --record-maps attempts to FILE.maps.npz; "
                        "play them back with `metagrasp replay FILE.mcap`")
    p.add_argument("--record-maps", type=at_least(0), default=8, metavar="N",
                   help="attempts per network policy whose maps are kept (default 8; float16, ~5 MB each at 224²)")
    p.set_defaults(func=_evaluate)
    one_line_errors(p)






def maps_path(record: str | Path) -> Path:
    """Where a recording evaluation keeps the affordance maps beside its MCAP file."""
    record = Path(record)
    return record.with_name(record.stem + ".maps.npz")


def _checkpoints(policies: list[str], given: list[str]) -> dict[str, str]:
    """Map each network policy to its checkpoint path from ``--checkpoint [POLICY=]PATH`` flags."""
    from mgrobot.evaluation.policies import NETWORK_POLICIES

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
        if not Path(path).is_file():
            raise DataError(f"--checkpoint {path}: no such file")
        out[name] = path
    return out


def _evaluate(args) -> int:
    from tqdm import tqdm

    from mgrobot.evaluation.policies import load_model, make_policy
    from mgrobot.evaluation.scenarios import resolve_objects

    paths = _checkpoints(args.policy, args.checkpoint)
    models = {name: load_model(path) for name, path in paths.items()}
    sets = [resolve_objects(spec) for spec in dict.fromkeys(args.objects)]
    if args.record and not Path(args.record).resolve().parent.is_dir():
        raise DataError(f"--record {args.record}: its folder does not exist")
    trained_at = {name: m.config.input_size for name, m in models.items() if hasattr(m, "config")}
    image_size = args.image_size or next(iter(trained_at.values()), 224)
    for name, size in trained_at.items():
        if size != image_size:
            print(f"metagrasp evaluate: note: {name} was trained on {size}² images, evaluated on {image_size}²",
                  file=sys.stderr)
    try:
        config = ScenarioConfig(grasps=args.grasps, rounds=args.rounds, textures=tuple(args.textures),
                                image_size=image_size, profile=args.profile, seed=args.seed)
    except DataError as e:  # "textures: ..." → "--textures: ...": name the flag the user typed
        name, sep, rest = str(e).partition(": ")
        raise DataError(f"--{name.replace('_', '-')}: {rest}" if sep else str(e)) from None
    writer = None
    maps: dict[str, object] = {}
    if args.record:
        from mgdata.mcap import McapWriter

        writer = McapWriter(args.record)

    def record(policy, episode):
        from mgrobot.replay.rerun_log import trial_key

        writer.write(episode)
        kept = getattr(policy, "last_maps", None)
        if kept is not None and sum(k.startswith(episode.shard + "/") for k in maps) < args.record_maps:
            maps[trial_key(episode)] = kept.astype("float16")

    results = []
    try:
        for scenario in dict.fromkeys(args.scenario):
            for set_name, set_models in sets:
                for name in dict.fromkeys(args.policy):
                    policy = make_policy(name, args.seed, model=models.get(name))
                    if writer is not None and hasattr(policy, "keep_maps"):
                        policy.keep_maps = args.record_maps > 0
                    total = len(set_models) * config.grasps * (len(config.textures) if scenario == "texture" else 1)
                    bar = tqdm(total=total if scenario in ("singular", "texture") else None, unit="grasp",
                               desc=f"{name} {scenario} {set_name}", leave=True, disable=None, file=sys.stderr)
                    with bar:
                        results.append(evaluate(policy, scenario, set_models, config=config, set_name=set_name,
                                                checkpoint=paths.get(name),
                                                on_attempt=lambda a, bar=bar: bar.update(1),
                                                on_episode=(lambda ep, p=policy: record(p, ep)) if writer else None))
    finally:
        if writer is not None:
            writer.close()
            if maps:
                import numpy as np

                np.savez_compressed(maps_path(args.record), **maps)
    print(format_table(results))
    if args.out:
        json_path, plot_path = write_results(results, args.out, {k: v for k, v in vars(args).items() if k != "func"})
        print(f"wrote {json_path} and {plot_path}")
    for r in results:
        print(f"{r.policy} {r.scenario} {r.set}: {r.attempts_per_s:.1f} attempts/s "
              f"({r.run_s:.1f} s, set-up {r.setup_s:.1f} s)", file=sys.stderr)
    return 0

