"""Evaluation results for people and for files: the paper's Table I, results.json and a bar plot.

:func:`format_table` lays results out per scenario as Table I (rows object sets, columns
policies, cells "rate [95 % Wilson interval]"); :func:`write_results` writes ``results.json``
(summaries, per-object rows, rounds, every attempt) and :func:`plot_results`' bars beside it.
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from pathlib import Path

from mgdata.files.atomic import atomic_path, write_json
from mgdata.files.outputs import removed_if_failed

from mgrobot.evaluation.scenarios import ScenarioConfig
from mgrobot.evaluation.stats import EvalResult, Rate

__all__ = ["PLOT_NAME", "RESULTS_NAME", "RESULTS_SCHEMA", "RESULTS_VERSION", "format_table", "plot_results",
           "sensing", "write_results"]

RESULTS_SCHEMA = "metagrasp.eval_results"
RESULTS_VERSION = "1.0"
RESULTS_NAME = "results.json"
PLOT_NAME = "success_rate.png"

_TITLES = {"singular": "Singular-object grasp success rate",
           "isolated": "Multiple isolated objects: grasp success rate",
           "clutter": "Clutter: grasp success rate",
           "texture": "Unseen workspace textures: grasp success rate"}
_MULTI_OBJECT = ("isolated", "clutter")


def _cells(results: list[EvalResult], columns) -> dict[str, dict[str, Rate]]:
    """set → column → rate, merging the results that share a set (one per policy)."""
    cells: dict[str, dict[str, Rate]] = defaultdict(dict)
    for r in results:
        cells[r.set].update(columns(r))
    return dict(cells)


def _declutter(r: EvalResult) -> dict[str, Rate]:
    return {r.policy: r.declutter}


def _by_scenario(results: list[EvalResult]) -> dict[str, list[EvalResult]]:
    """The results of each scenario, scenarios in the order they first appear."""
    return {s: [r for r in results if r.scenario == s] for s in dict.fromkeys(r.scenario for r in results)}


def format_table(results: list[EvalResult]) -> str:
    """Table I layout per scenario: rows = object sets, columns = policies (× textures), 95 % Wilson cells."""
    blocks = []
    for scenario, rs in _by_scenario(results).items():
        columns = list(dict.fromkeys(c for r in rs for c in r.columns()))
        lines = [f"{_TITLES[scenario]} (95 % Wilson interval)", _grid(_cells(rs, EvalResult.columns), columns)]
        if scenario in _MULTI_OBJECT:
            lines += ["Declutter rate (objects removed / placed)",
                      _grid(_cells(rs, _declutter), list(dict.fromkeys(r.policy for r in rs)))]
        counts = ", ".join(f"{r.set}/{r.policy}: {r.overall.attempts} attempts ({r.attempts_per_object:.1f}/object)"
                           f"{r.unplaceable_note()}"
                           for r in rs)
        lines.append(f"n = {counts}")
        blocks.append("\n".join(lines))
    if results:
        blocks.append(sensing(results))
    return "\n\n".join(blocks)


def sensing(results: list[EvalResult]) -> str:
    """What the policies saw: the sensor, and which of them are oracles (read the simulator's exact
    images and object masks whatever the sensor), so no table passes an oracle off as deployable."""
    line = f"Sensor: {results[0].config.sensor}"
    oracles = list(dict.fromkeys(r.policy for r in results if r.oracle))
    if oracles:
        line += f"; ORACLE (the simulator's exact images and object masks): {', '.join(oracles)}"
    return line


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
    for scenario, rs in _by_scenario(results).items():
        panels.append((_TITLES[scenario], "success rate (%)", _cells(rs, EvalResult.columns)))
        if scenario in _MULTI_OBJECT:
            panels.append((f"{scenario.capitalize()}: objects removed / placed", "declutter rate (%)",
                           _cells(rs, _declutter)))
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(max(5.0, 4.6 * cols + 0.5), 4.4 * rows), squeeze=False)
    marked = {r.policy for r in results if r.oracle}
    for ax, (title, ylabel, cells) in zip(axes.flat, panels):
        _bars(ax, cells, title, ylabel, marked)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    oracles = ", ".join(dict.fromkeys(r.policy for r in results if r.oracle))
    seen = f"sensor {results[0].config.sensor}" + (f"; ORACLE (exact simulator perception): {oracles}" if oracles
                                                     else "") if results else ""
    fig.suptitle(f"bars: rate; whiskers: 95 % Wilson interval; label: successes/attempts\n{seen}", fontsize=8,
                 y=0.995)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=120)
    finally:
        plt.close(fig)
    return path


def _bars(ax, cells: dict[str, dict[str, Rate]], title: str, ylabel: str, oracles: set[str]):
    """One panel; an oracle policy's bars (and its texture columns) are hatched and labelled as such."""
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
        oracle = column.split(" ")[0] in oracles
        label = f"{column} (ORACLE)" if oracle and "oracle" not in column else column
        ax.bar(xs, ys, width * 0.92, yerr=err, capsize=3, label=label, hatch="//" if oracle else None,
               error_kw={"elinewidth": 1})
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
    config = results[0].config if results else ScenarioConfig()
    doc = {"schema": RESULTS_SCHEMA, "schema_version": RESULTS_VERSION, "options": options,
           "config": dataclasses.asdict(config),
           "table": format_table(results), "results": [r.to_dict() for r in results]}
    json_path = out / RESULTS_NAME
    # both or neither: the results stay a temporary until the plot is in place (a full disk, a bad plot)
    with removed_if_failed(out), atomic_path(json_path) as tmp:
        write_json(tmp, doc, indent=1)
        plot_path = plot_results(results, out / PLOT_NAME)
    return json_path, plot_path
