"""Collector throughput: the bare simulator loop against the full collector with recording.

Both run in the same warm worker processes, interleaved round by round (bare, full, then full,
bare, ...) on the same episode ids, so they run the very same trials and the machine's drift
(up to 2x over minutes here) hits both alike. "bare" is :meth:`Collector.episode` alone (trials,
unconfirmed ones re-drawn, nothing written); "full" is the collector's own loop
(:func:`mgrobot.collect.worker.fill`) into one MCAP log and one Zarr shard per worker, kept open
across rounds as in a real session. Worker processes that a worker count leaves out sit idle.

    .venv/bin/python tools/bench_collect.py                 # 1 and 2 workers, 224 px
    .venv/bin/python tools/bench_collect.py --workers 2 --trials 96 --rounds 4
    .venv/bin/python tools/bench_collect.py --engine ray   # whole collections: Ray tasks against the local pool

``--collision-vs-hull`` compares collision shapes instead: collecting from a mesh folder (default
the KIT scans) with decomposed meshes (``--collision``, default auto; the cache is warmed first and
that time reported, not counted) against ``hull``, two sets of warm workers alternated round by
round on the same episode ids; every model's bodies are cooked before the first round.

    .venv/bin/python tools/bench_collect.py --collision-vs-hull --workers 2 --trials 48 --rounds 4

``--policy-vs-random`` compares on-policy collection (``collect --policy network``: the shipped
network, or ``--checkpoint``, picks every grasp) with the random rule the same way.

    .venv/bin/python tools/bench_collect.py --policy-vs-random --objects procedural --workers 2 --trials 48 --rounds 4
    .venv/bin/python tools/bench_collect.py --policy-vs-random --tta flip --rule clear --objects procedural \
        --workers 2 --trials 16 --rounds 3

``--engine ray`` compares engines instead: whole collections (``collect`` and ``collect_ray`` on
one local Ray runtime started once, as a cluster would be), alternated round by round on the same
seed, so both run the very same trials. "steady" is trials over the slowest worker's collecting
time (after its scene is built and its first frame rendered), the throughput a long run sees;
"end to end" adds process start, scene build and shader compile.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mgdata.datasets.recording import ShardSink, shard_name  # noqa: E402
from mgmodel.choices import TTA  # noqa: E402
from mgrobot.collect import CollectConfig, Collector, WorkerStats, fill  # noqa: E402
from mgrobot.policy import RULES  # noqa: E402
from mgrobot.sim.constants import COLLISIONS, SET_NAMES  # noqa: E402

KIT = Path(__file__).resolve().parents[2] / "shared" / "objects" / "kit"


def _worker(conn, config: dict, worker: int, out: str, precook: bool = False) -> None:
    """A warm worker: builds its scene and its sink once, then runs (mode, count) commands until told to stop.

    "full" records the next ``count`` ids of its range; "bare" runs the ``count`` ids that "full"
    records next ("bare-next") or has just recorded ("bare-last"), so both run the same trials.
    """
    os.environ.setdefault("LP_NUM_THREADS", "1")
    cfg = CollectConfig.from_dict(config)
    collector = Collector(cfg, shard_name(worker))
    if precook:  # every model's collision bodies built now, not in the first trial that draws it
        for model in collector.models:
            collector.scene.remove_object(collector.scene.add_object(model))
    conn.send({"warm_up_s": collector.warm_up()})
    ids = range(worker * 10**6, (worker + 1) * 10**6)
    with ShardSink(out, worker, ids, image_size=cfg.image_size, block=cfg.block,
                   has_depth=not collector.sensor.ideal) as sink:
        while (command := conn.recv()) is not None:
            mode, count = command
            stats, before = WorkerStats(), collector.sim_totals()
            cpu, t = time.process_time(), time.perf_counter()
            if mode == "full":
                before_positives = sink.positives
                fill(collector, sink, stats, stop=sink.done + count)
                positives = sink.positives - before_positives
            else:
                first = sink.done if mode == "bare-next" else sink.done - count
                episodes = [collector.episode(i, stats) for i in ids[first:first + count]]
                positives = sum(e.label for e in episodes)
            wall, cpu = time.perf_counter() - t, time.process_time() - cpu
            after = collector.sim_totals()
            conn.send({"trials": stats.trials, "positives": positives, "wall_s": wall, "cpu_s": cpu,
                       "physics_s": after["physics_s"] - before["physics_s"],
                       "render_s": after["render_s"] - before["render_s"], "record_s": stats.record_s})
    conn.close()


def _round(conns, mode: str, count: int) -> dict:
    """All ``conns`` run ``count`` episodes in ``mode`` at once; wall time measured here."""
    t = time.perf_counter()
    for conn in conns:
        conn.send((mode, count))
    replies = [conn.recv() for conn in conns]
    total = {k: sum(r[k] for r in replies) for k in replies[0]}
    total["round_wall_s"] = time.perf_counter() - t
    return total


def _add(into: dict, more: dict) -> None:
    for k, v in more.items():
        into[k] = into.get(k, 0) + v


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Trials/s of the bare simulator loop and of the full collector "
                                             "(MCAP + Zarr), interleaved in one run, per worker count.")
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts (default 1,2)")
    ap.add_argument("--trials", type=int, default=48, help="episodes per worker per round and mode (default 48)")
    ap.add_argument("--rounds", type=int, default=3, help="bare/full pairs per worker count (default 3)")
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--profile", choices=("default", "fast"), default="default")
    ap.add_argument("--objects", default="train")
    ap.add_argument("--collector", choices=("cgs", "random"), default="cgs")
    ap.add_argument("--block", type=int, default=CollectConfig.block)
    ap.add_argument("--engine", choices=("pool", "ray"), default="pool",
                    help="pool: bare loop against full collector (default); ray: Ray tasks against the local pool")
    ap.add_argument("--collision-vs-hull", action="store_true",
                    help="compare collecting from a mesh folder (--objects, default the KIT scans) with --collision "
                         "against hull instead")
    ap.add_argument("--collision", choices=COLLISIONS, default="auto",
                    help="--collision-vs-hull: the collision compared with hull (default auto)")
    ap.add_argument("--policy-vs-random", action="store_true",
                    help="compare on-policy collection (collect --policy network, --checkpoint) with the random rule")
    ap.add_argument("--checkpoint", default="pretrained",
                    help="--policy-vs-random: the network (default pretrained, the shipped one)")
    ap.add_argument("--tta", choices=TTA, default="none", help="--policy-vs-random: the network's --tta (default none)")
    ap.add_argument("--rule", choices=RULES, default="argmax",
                    help="--policy-vs-random: the network's --rule (default argmax)")
    args = ap.parse_args(argv)
    counts = sorted({int(x) for x in args.workers.split(",")})
    if args.engine == "ray":
        return _engines(args, counts)
    if args.collision_vs_hull:
        return _collisions(args, counts)
    if args.policy_vs_random:
        return _policies(args, counts)
    config = CollectConfig(objects=args.objects, samples=10**9, workers=max(counts), collector=args.collector,
                           image_size=args.image_size, profile=args.profile, block=args.block).to_dict()

    ctx = mp.get_context("spawn")
    pipes = [ctx.Pipe() for _ in range(max(counts))]
    out = Path(tempfile.mkdtemp(prefix="bench-collect-"))
    procs = [ctx.Process(target=_worker, args=(child, config, w, str(out)), daemon=True)
             for w, (_, child) in enumerate(pipes)]
    for p in procs:
        p.start()
    conns = [parent for parent, _ in pipes]
    warm = [conn.recv()["warm_up_s"] for conn in conns]
    load0 = os.getloadavg()
    print(f"{os.cpu_count()} cores, load average {load0[0]:.2f} at start; image {args.image_size} px, "
          f"profile {args.profile}, collector {args.collector}, block {args.block}; "
          f"first render (shader compile) {max(warm):.1f} s per process, not counted")
    rows = []
    try:
        for n in counts:
            totals, ratios = {"bare": {}, "full": {}}, []
            for r in range(args.rounds):
                order = (("bare-next", "bare"), ("full", "full")) if r % 2 == 0 else \
                    (("full", "full"), ("bare-last", "bare"))
                pair = {}
                for mode, kind in order:
                    pair[kind] = _round(conns[:n], mode, args.trials)
                    _add(totals[kind], pair[kind])
                ratios.append((pair["full"]["round_wall_s"] / pair["bare"]["round_wall_s"],
                               pair["full"]["cpu_s"] / pair["bare"]["cpu_s"]))
            rows.append((n, totals, ratios))
    finally:
        for conn in conns:
            conn.send(None)
        for p in procs:
            p.join()
        shutil.rmtree(out, ignore_errors=True)

    head = (f"{'workers':>7} {'mode':>5} {'trials':>6} {'wall s':>7} {'trials/s':>8} {'/core':>6} {'cpu ms':>7} "
            f"{'physics':>7} {'render':>7} {'record':>7} {'wall +':>7} {'cpu +':>7}")
    print(head)
    print("-" * len(head))
    for n, totals, ratios in rows:
        for mode in ("bare", "full"):
            t = totals[mode]
            rate = t["trials"] / t["round_wall_s"]
            per = 1e3 / t["trials"]
            over = ["", ""]
            if mode == "full":
                over = [f"{100 * (statistics.median(r[k] for r in ratios) - 1):+.1f}%" for k in (0, 1)]
            print(f"{n:>7} {mode:>5} {t['trials']:>6} {t['round_wall_s']:>7.1f} {rate:>8.1f} {rate / n:>6.1f} "
                  f"{t['cpu_s'] * per:>7.1f} {t['physics_s'] * per:>7.1f} {t['render_s'] * per:>7.1f} "
                  f"{t['record_s'] * per:>7.1f} {over[0]:>7} {over[1]:>7}")
    load1 = os.getloadavg()
    print("ms per trial: cpu = worker process CPU (all its threads), physics/render = GraspScene.stats, record = "
          "MCAP + Zarr writes in the loop. wall + / cpu +: what recording adds to the bare loop's wall time / "
          "CPU time over the same trials, median over the rounds (CPU time is the steadier figure on a shared "
          "machine)")
    print(f"load average {load1[0]:.2f} at the end (1 min), {load1[1]:.2f} (5 min)")
    return 0


def _engines(args, counts: list[int]) -> int:
    """Whole collections with the local pool and as Ray tasks, alternated, per worker count; ratios and scaling."""
    import logging

    from mgrobot.collect import collect, collect_ray
    from mgrobot.engine import import_ray

    ray = import_ray()
    t = time.perf_counter()
    ray.init(address="local", _node_ip_address="127.0.0.1", num_cpus=max(counts), include_dashboard=False,
             logging_level=logging.WARNING, log_to_driver=False)
    ray_start_s = time.perf_counter() - t
    load0 = os.getloadavg()
    print(f"{os.cpu_count()} cores, load average {load0[0]:.2f} at start; image {args.image_size} px, profile "
          f"{args.profile}, {args.trials} episodes per worker per collection; local Ray runtime started in "
          f"{ray_start_s:.1f} s (once, not counted)")
    root = Path(tempfile.mkdtemp(prefix="bench-engines-"))
    rows = {}
    try:
        for n in counts:
            for r in range(args.rounds):
                for engine in (("local", "ray") if r % 2 == 0 else ("ray", "local")):
                    cfg = CollectConfig(objects=args.objects, samples=args.trials * n, workers=n,
                                        collector=args.collector, image_size=args.image_size, profile=args.profile,
                                        block=args.block, seed=r, out=str(root / f"{engine}-{n}-{r}"))
                    run = collect_ray if engine == "ray" else collect
                    s = run(cfg, show_progress=False, warn=lambda text: None)
                    steady = max(w["collect_s"] for w in s.workers)
                    rows.setdefault((n, engine), []).append((s.total("trials"), steady, s.wall_s))
                    shutil.rmtree(cfg.out, ignore_errors=True)
    finally:
        ray.shutdown()
        shutil.rmtree(root, ignore_errors=True)

    def rate(n: int, engine: str, k: int) -> float:
        runs = rows[(n, engine)]
        return sum(x[0] for x in runs) / sum(x[k] for x in runs)

    head = f"{'workers':>7} {'engine':>6} {'trials':>6} {'steady/s':>8} {'end-to-end/s':>12} {'ray/local steady':>16}"
    print(head)
    print("-" * len(head))
    for n in counts:
        for engine in ("local", "ray"):
            ratio = ""
            if engine == "ray":
                per_round = [a[0] / a[1] / (b[0] / b[1]) for a, b in zip(rows[(n, "ray")], rows[(n, "local")])]
                ratio = f"{rate(n, 'ray', 1) / rate(n, 'local', 1):.2f}x (median {statistics.median(per_round):.2f})"
            print(f"{n:>7} {engine:>6} {sum(x[0] for x in rows[(n, engine)]):>6} {rate(n, engine, 1):>8.1f} "
                  f"{rate(n, engine, 2):>12.1f} {ratio:>16}")
    if len(counts) > 1:
        lo, hi = counts[0], counts[-1]
        print("scaling " + ", ".join(f"{engine} {lo} -> {hi} workers: {rate(hi, engine, 1) / rate(lo, engine, 1):.2f}x"
                                     for engine in ("local", "ray")) + " (steady)")
    load1 = os.getloadavg()
    print(f"load average {load1[0]:.2f} at the end (1 min), {load1[1]:.2f} (5 min)")
    return 0


def _paired(args, counts: list[int], configs: dict[str, dict], precook: bool) -> list:
    """One set of warm workers per variant (``configs``: name → CollectConfig dict), alternated round
    by round on the same episode ids (A B, then B A, ...); per worker count the totals per variant and
    each round's (trials/s, physics ms per trial) of the first variant over the second's."""
    variants = list(configs)
    ctx = mp.get_context("spawn")
    out = Path(tempfile.mkdtemp(prefix="bench-paired-"))
    conns, procs = {}, []
    for v, config in configs.items():
        pipes = [ctx.Pipe() for _ in range(max(counts))]
        procs += [ctx.Process(target=_worker, args=(child, config, w, str(out / v), precook), daemon=True)
                  for w, (_, child) in enumerate(pipes)]
        conns[v] = [parent for parent, _ in pipes]
    for p in procs:
        p.start()
    for v in variants:
        for conn in conns[v]:
            conn.recv()
    rows = []
    try:
        for n in counts:
            totals, ratios = {v: {} for v in variants}, []
            for r in range(args.rounds):
                pair = {}
                for v in (variants if r % 2 == 0 else variants[::-1]):
                    pair[v] = _round(conns[v][:n], "full", args.trials)
                    _add(totals[v], pair[v])
                a, b = (pair[v] for v in variants)
                ratios.append(((a["trials"] / a["round_wall_s"]) / (b["trials"] / b["round_wall_s"]),
                               (a["physics_s"] / a["trials"]) / (b["physics_s"] / b["trials"])))
            rows.append((n, totals, ratios))
    finally:
        for v in variants:
            for conn in conns[v]:
                conn.send(None)
        for p in procs:
            p.join()
        shutil.rmtree(out, ignore_errors=True)
    return rows


def _print_paired(rows: list, label: str, baseline: str, note: str) -> None:
    head = (f"{'workers':>7} {label:>9} {'trials':>6} {'wall s':>7} {'trials/s':>8} {'cpu ms':>7} "
            f"{'physics':>7} {'render':>7} {'rate vs ' + baseline:>14} {'physics vs ' + baseline:>17}")
    print(head)
    print("-" * len(head))
    for n, totals, ratios in rows:
        for v, t in totals.items():
            per = 1e3 / t["trials"]
            rel = ["", ""]
            if v != baseline:
                rel = [f"{statistics.median(r[k] for r in ratios):.2f}x" for k in (0, 1)]
            print(f"{n:>7} {v:>9} {t['trials']:>6} {t['round_wall_s']:>7.1f} {t['trials'] / t['round_wall_s']:>8.1f} "
                  f"{t['cpu_s'] * per:>7.1f} {t['physics_s'] * per:>7.1f} {t['render_s'] * per:>7.1f} "
                  f"{rel[0]:>14} {rel[1]:>17}")
    print(f"ms per trial: cpu = worker process CPU, physics/render = GraspScene.stats. rate vs {baseline}: trials/s "
          f"over {baseline}'s, physics vs {baseline}: physics ms per trial over {baseline}'s, medians over the "
          f"rounds{note}")
    load1 = os.getloadavg()
    print(f"load average {load1[0]:.2f} at the end (1 min), {load1[1]:.2f} (5 min)")


def _collisions(args, counts: list[int]) -> int:
    """Full collection from a mesh folder with ``args.collision`` against ``hull``: one set of warm workers
    per collision, alternated round by round on the same episode ids; trials/s and physics per trial."""
    from mgrobot.sim.objects import resolve_objects

    objects = str(KIT) if args.objects == "train" else args.objects
    if objects in SET_NAMES:
        print(f"--collision-vs-hull: {objects} is an embedded set (exact convex parts); give a mesh folder",
              file=sys.stderr)
        return 2
    t = time.perf_counter()
    parts = [len(m.parts) for m in resolve_objects(objects, collision=args.collision)[1]]
    warm_s = time.perf_counter() - t  # CoACD for the cache's misses, or reading its hits
    configs = {v: CollectConfig(objects=objects, samples=10**9, workers=max(counts), collector=args.collector,
                                image_size=args.image_size, profile=args.profile, block=args.block,
                                collision=v).to_dict() for v in (args.collision, "hull")}
    load0 = os.getloadavg()
    print(f"{os.cpu_count()} cores, load average {load0[0]:.2f} at start; {objects}: {len(parts)} meshes, "
          f"{args.collision}: {statistics.median(parts):.0f} parts median, {max(parts)} max, {sum(parts)} in all "
          f"(loaded in {warm_s:.1f} s, cache warmed, not counted); image {args.image_size} px, profile "
          f"{args.profile}, collector {args.collector}")
    _print_paired(_paired(args, counts, configs, precook=True), "collision", "hull", " (target rate >= 0.8x)")
    return 0


def _policies(args, counts: list[int]) -> int:
    """On-policy collection (the network picks every grasp) against the random rule: one set of warm
    workers per policy, alternated round by round on the same episode ids."""
    from mgmodel.pretrained import resolve

    checkpoint = str(resolve(args.checkpoint).resolve())
    configs = {p: CollectConfig(objects=args.objects, samples=10**9, workers=max(counts), collector=args.collector,
                                image_size=args.image_size, profile=args.profile, block=args.block, policy=p,
                                checkpoint=checkpoint if p == "network" else "",
                                **({"tta": args.tta, "rule": args.rule} if p == "network" else {})).to_dict()
               for p in ("network", "random")}
    load0 = os.getloadavg()
    print(f"{os.cpu_count()} cores, load average {load0[0]:.2f} at start; objects {args.objects}, network "
          f"{checkpoint} (tta {args.tta}, rule {args.rule}); image {args.image_size} px, profile {args.profile}, "
          f"collector {args.collector}")
    _print_paired(_paired(args, counts, configs, precook=False), "policy", "random", "")
    return 0


if __name__ == "__main__":
    sys.exit(main())
