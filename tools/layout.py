"""The house's import rules, checked, and its picture: packages → rooms → modules, arrows for imports.

    python tools/layout.py --check            # exit 1 and one line per broken rule
    python tools/layout.py --png docs/layout.png

Rules (docs/DESIGN.md §2): mgdata imports neither torch, sapien, mgmodel, mgrobot nor metagrasp;
mgmodel never imports mgrobot, sapien or metagrasp; mgrobot never imports metagrasp; no module
imports an underscore name of another module; no cycle among the imports a module runs when it is
imported (the top-level ones); and no late import (one inside a function, run when it is called)
of another room that closes a loop between rooms: a late import may put off loading a heavy
room (torch, SAPIEN), never hide that two rooms need each other.
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mgdata", "mgmodel", "mgrobot", "metagrasp")
#: Used by nearly every room; the picture names them instead of drawing their arrows.
FOUNDATION = ("mgdata.errors", "mgdata.episode", "mgdata.files", "mgdata.cliargs", "mgdata.progress")
FORBIDDEN = {
    "mgdata": ("torch", "sapien", "mgmodel", "mgrobot", "metagrasp"),
    "mgmodel": ("sapien", "mgrobot", "metagrasp"),
    "mgrobot": ("metagrasp",),
}
#: Late imports known to close a loop between two rooms, (importer, imported), while they are taken apart.
KNOWN_LATE_LOOPS: set[tuple[str, str]] = set()


@dataclass
class Module:
    name: str
    path: Path
    imports: dict[str, bool] = field(default_factory=dict)  # imported module -> at top level
    private: list[tuple[str, str, int]] = field(default_factory=list)  # (module, name, line)


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(mod: Module, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = mod.name.split(".")
    if mod.path.name != "__init__.py":
        base = base[:-1]
    base = base[: len(base) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def scan(root: Path = ROOT) -> dict[str, Module]:
    modules = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            mod = Module(module_name(path, root), path.relative_to(root))
            tree = ast.parse((root / path).read_text(), str(path))
            top = {id(n) for n in tree.body}
            top |= {id(c) for n in tree.body if isinstance(n, (ast.If, ast.Try)) for c in ast.walk(n)}
            for node in ast.walk(tree):
                at_top = id(node) in top
                if isinstance(node, ast.Import):
                    for a in node.names:
                        mod.imports[a.name] = mod.imports.get(a.name, False) or at_top
                elif isinstance(node, ast.ImportFrom):
                    target = _resolve(mod, node)
                    for a in node.names:  # `from pkg import sub` imports the module pkg.sub
                        name = f"{target}.{a.name}"
                        mod.imports[name] = mod.imports.get(name, False) or at_top
                        if a.name.startswith("_") and not a.name.startswith("__") and target != mod.name:
                            mod.private.append((target, a.name, node.lineno))
            modules[mod.name] = mod
    return modules


def _top(name: str) -> str:
    return name.split(".")[0]


def _owner(name: str, modules: dict[str, Module]) -> str | None:
    """The project module an import names (``mgdata.zarr.ZarrWriter`` style names resolve to their module)."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def problems(modules: dict[str, Module]) -> list[str]:
    out = []
    for mod in modules.values():
        rel = mod.path
        for target in mod.imports:
            if _top(target) in FORBIDDEN.get(_top(mod.name), ()):
                out.append(f"{rel}: {_top(mod.name)} must not import {target}")
        for target, name, line in mod.private:
            if _top(target) in PACKAGES:
                out.append(f"{rel}:{line}: imports the private name {name} of {target}")
    graph = {m.name: {o for t, top in m.imports.items() if top and (o := _owner(t, modules)) and o != m.name}
             for m in modules.values()}
    out += [f"import cycle: {' → '.join(c)}" for c in _cycles(graph)]
    return out + _late_loops(modules)


def _late_loops(modules: dict[str, Module]) -> list[str]:
    """Each late import of another room from whose room, through any imports, the importer's room is reached."""
    rooms: dict[str, set[str]] = defaultdict(set)
    late = []
    for m in modules.values():
        for target, at_top in m.imports.items():
            o = _owner(target, modules)
            if o and room(o) != room(m.name):
                rooms[room(m.name)].add(room(o))
                if not at_top:
                    late.append((m, o))
    out = []
    for m, o in late:
        path = _path(rooms, room(o), room(m.name))
        if path and (m.name, o) not in KNOWN_LATE_LOOPS:
            out.append(f"{m.path}: the late import of {o} hides a loop between rooms: "
                       f"{' → '.join([room(m.name)] + path)}")
    return sorted(set(out))


def _path(graph: dict[str, set[str]], start: str, goal: str) -> list[str] | None:
    """The rooms of a shortest import path from ``start`` to ``goal`` (both included), or None."""
    came, frontier = {start: None}, [start]
    while frontier:
        nxt = []
        for v in frontier:
            if v == goal:
                path = []
                while v is not None:
                    path.append(v)
                    v = came[v]
                return path[::-1]
            for w in sorted(graph.get(v, ())):
                if w not in came:
                    came[w] = v
                    nxt.append(w)
        frontier = nxt
    return None


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One representative cycle per strongly connected component with more than one module (Tarjan)."""
    index, low, stack, on, comps, n = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = n[0]
        n[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(sorted(comp) + [sorted(comp)[0]])

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return comps


def room(name: str) -> str:
    """``mgdata.zarr.episodes`` → ``mgdata.zarr``; a module directly in a package is its own room."""
    parts = name.split(".")
    return ".".join(parts[:2]) if len(parts) > 2 else name


def draw(modules: dict[str, Module], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

    rooms: dict[str, list[str]] = defaultdict(list)
    for name in sorted(modules):
        if name not in PACKAGES:
            rooms[room(name)].append(name)
    edges = defaultdict(int)
    for mod in modules.values():
        for target in mod.imports:
            o = _owner(target, modules)
            if (o and o not in PACKAGES and room(o) != room(mod.name) and mod.name not in PACKAGES
                    and room(o) not in FOUNDATION):
                edges[(room(mod.name), room(o))] += 1
    colours = {"mgdata": "#d8ecf7", "mgmodel": "#fbe3c9", "mgrobot": "#dcefd6", "metagrasp": "#ece0f5"}
    order = ("metagrasp", "mgrobot", "mgmodel", "mgdata")
    col_x = {pkg: i * 4.2 for i, pkg in enumerate(order)}
    pos, height = {}, {}
    fig_h = 0.0
    for pkg in order:
        y = 0.0
        for r in sorted(k for k in rooms if _top(k) == pkg):
            mods = rooms[r]
            h = 0.42 + (0.27 * len(mods) if r.count(".") == 1 and any(m != r for m in mods) else 0)
            pos[r] = (col_x[pkg], -y)
            height[r] = h
            y += h + 0.25
        fig_h = max(fig_h, y)
    fig, ax = plt.subplots(figsize=(17, max(6.0, fig_h * 0.72)))
    for pkg in order:
        ax.text(col_x[pkg] + 1.5, 0.55, pkg + "/", ha="center", fontsize=14, weight="bold")
    for r, (x, y) in pos.items():
        h = height[r]
        ax.add_patch(FancyBboxPatch((x, y - h), 3.0, h, boxstyle="round,pad=0.02", fc=colours[_top(r)], ec="#555"))
        sub = [m for m in rooms[r] if m != r]
        title = r.split(".", 1)[1] + ("/" if sub else ".py")
        ax.text(x + 0.1, y - 0.28, title, fontsize=10, weight="bold", va="baseline")
        for i, m in enumerate(sub):
            ax.text(x + 0.3, y - 0.55 - 0.27 * i, m.rsplit(".", 1)[1] + ".py", fontsize=8.5, va="baseline",
                    family="monospace")
    for (a, b), count in edges.items():
        (xa, ya), (xb, yb) = pos[a], pos[b]
        same = _top(a) == _top(b)
        start = (xa + (0 if same or xb < xa else 3.0), ya - 0.2)
        end = (xb + (0 if xb > xa or same else 3.0), yb - 0.2)
        style = f"arc3,rad={0.35 if ya > yb else -0.35}" if same else "arc3,rad=0.05"
        ax.add_patch(FancyArrowPatch(start, end, connectionstyle=style, arrowstyle="-|>", mutation_scale=9,
                                     lw=0.4 + 0.15 * min(count, 6), color="#333" if not same else "#999", alpha=0.55))
    ax.set_xlim(-1.0, col_x[order[-1]] + 3.6)
    ax.set_ylim(-fig_h - 0.2, 1.0)
    ax.axis("off")
    ax.set_title("Where each concern lives: packages → rooms → modules. Arrows: a room imports another "
                 "(grey: inside one package);\nnot drawn: " + ", ".join(FOUNDATION) + ", which nearly every room uses",
                 fontsize=11)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(ROOT))
    from mgdata.files.atomic import atomic_path

    with atomic_path(png) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="check the import rules; exit 1 if any is broken")
    ap.add_argument("--png", type=Path, help="draw the layout picture to this PNG")
    args = ap.parse_args(argv)
    if not (args.check or args.png):
        ap.error("give --check and/or --png")
    modules = scan()
    rc = 0
    if args.check:
        found = problems(modules)
        for line in found:
            print(line)
        print(f"{len(modules)} modules, {len(found)} broken rules")
        rc = 1 if found else 0
    if args.png:
        draw(modules, args.png)
        print(f"wrote {args.png}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
