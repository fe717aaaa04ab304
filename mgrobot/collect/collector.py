"""Dataset collection: many trials → episodes → one MCAP log and one Zarr shard per worker.

A run lives in one folder ``DIR``: ``collect.json`` (the :class:`CollectConfig` and one line per
session), ``shard-WWW.zarr`` per worker and ``shard-WWW.part-KKK.mcap`` per worker and session (a
closed or killed MCAP file cannot be appended to, so every session starts a new part).

Determinism: global episode ids 0..samples-1 are split into one contiguous range per worker, and
each trial's randomness (object, placement, pixel, angle) comes from ``(seed, episode id,
attempt)`` alone, with the object placed afresh for every trial. The same configuration gives the
same dataset bit for bit; after an interruption (a worker whose scene saw other trials before) the
same trials and images — measured: 200 ids run in another order kept every image and grasp, and one
trajectory differed by PhysX float noise (micrometres at the fingers). Pile trials (``pile``) are
the same bit for bit in an uninterrupted run, but after an interruption a pile comes to rest
differently: its many contacts amplify that noise (the objects drawn for it stay the same).

Durability: an episode goes to the MCAP log first (flushed at once), then to the Zarr writer (which
commits whole blocks). A killed worker loses only the episode in flight; ``resume`` appends to the
shard what the logs hold beyond its committed count, then carries on from there.

:func:`collect_worker` is a plain function of plain arguments so any engine (the local process pool
of :func:`collect`, Ray tasks) can run it.
"""

from __future__ import annotations

import ctypes
import datetime
import json
import multiprocessing as mp
import os
import queue as queue_mod
import re
import signal
import sys
import time
import warnings
from collections import Counter
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Callable

from mgdata import __version__
from mgdata.errors import DataError
from mgdata.zarr import DEFAULT_BLOCK

COLLECT_FILE = "collect.json"
COLLECTORS = ("cgs", "random")
PROFILES = ("default", "fast")
MAX_PILE = 20
MAX_ATTEMPTS = 1000  # per episode id; only a pathological setup drops this many unconfirmed grasps in a row
_PART = re.compile(r"^shard-(\d{3})\.part-(\d{3})\.mcap$")

Progress = Callable[[dict], None]


@dataclass(frozen=True)
class CollectConfig:
    """Everything that decides what a collection contains (``out`` only says where it goes)."""

    objects: str = "train"  # an embedded set name or a folder of meshes
    samples: int = 6370
    workers: int = 1
    collector: str = "cgs"
    seed: int = 0
    confirm: bool = True  # re-run a CGS success on the corrected pose; keep it only if it holds
    image_size: int = 224
    profile: str = "default"  # "fast": fewer solver iterations and quicker motions (sapien-notes)
    continuous_angle: bool = False
    block: int = DEFAULT_BLOCK
    pile: int = 0  # 0: one object per trial (the paper); N ≥ 2: a fresh pile of 2..N objects per trial
    out: str = ""

    def __post_init__(self):
        checks = [
            (bool(self.objects), "objects: give a set name or a mesh folder"),
            (self.samples >= 1, f"samples: {self.samples} must be at least 1"),
            (self.workers >= 1, f"workers: {self.workers} must be at least 1"),
            (self.workers <= self.samples, f"workers: {self.workers} is more than samples ({self.samples})"),
            (self.collector in COLLECTORS, f"collector: {self.collector!r} is not one of {', '.join(COLLECTORS)}"),
            (self.seed >= 0, f"seed: {self.seed} must be non-negative"),
            (16 <= self.image_size <= 1024, f"image_size: {self.image_size} is outside 16..1024"),
            (self.profile in PROFILES, f"profile: {self.profile!r} is not one of {', '.join(PROFILES)}"),
            (self.block >= 1, f"block: {self.block} must be at least 1"),
            (self.pile == 0 or 2 <= self.pile <= MAX_PILE, f"pile: {self.pile} must be 0 (one object) or 2..{MAX_PILE}"),
        ]
        for ok, message in checks:
            if not ok:
                raise DataError(message)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "CollectConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise DataError(f"collect config: unknown keys {', '.join(unknown)} (written by a newer metagrasp?)")
        return cls(**data)

    def worker_ids(self, worker: int) -> range:
        """Worker ``worker``'s contiguous share of the global ids 0..samples-1 (the first ones get the remainder)."""
        base, extra = divmod(self.samples, self.workers)
        start = worker * base + min(worker, extra)
        return range(start, start + base + (worker < extra))

    def differences(self, other: "CollectConfig") -> list[str]:
        """``name=value`` of this config for every field (but ``out``) where ``other`` differs."""
        return [f"{f.name}={getattr(self, f.name)!r}" for f in fields(self)
                if f.name != "out" and getattr(self, f.name) != getattr(other, f.name)]


def shard_name(worker: int) -> str:
    return f"shard-{worker:03d}"


def load_objects(objects: str) -> list:
    """The object models of a set name or a mesh folder."""
    from mgrobot.sim.objects import SET_NAMES, load_mesh_folder, object_set

    if objects not in SET_NAMES and Path(objects).is_dir():
        return load_mesh_folder(objects)
    return object_set(objects)  # its error names the sets and the mesh-folder alternative


# ---------------------------------------------------------------- one worker


class Collector:
    """One simulated workspace that turns an episode id into a trial, deterministically.

    Sapien is imported here, not at module level, so ``LP_NUM_THREADS`` set by the worker applies.
    """

    def __init__(self, config: CollectConfig, shard: str = ""):
        from mgrobot.sim.gripper import build_workspace

        self.config, self.shard = config, shard
        self.models = load_objects(config.objects)
        self.scene, self.gripper = build_workspace(config.image_size, config.profile)
        self._base = replace(self.scene.stats)

    def warm_up(self) -> float:
        """Render once (the first frame compiles shaders: seconds) and start the time totals after it."""
        t = time.perf_counter()
        self.scene.observe()
        self._base = replace(self.scene.stats)
        return time.perf_counter() - t

    def sim_totals(self) -> dict:
        """Physics and render time and counts since :meth:`warm_up`."""
        now, base = self.scene.stats, self._base
        return {"physics_s": now.step_s - base.step_s, "render_s": now.render_s - base.render_s,
                "steps": now.steps - base.steps, "renders": now.renders - base.renders}

    def trial(self, episode_id: int, attempt: int = 0):
        """Attempt ``attempt`` at episode ``episode_id``: pick an object (or a pile), drop it afresh, run one trial."""
        import numpy as np

        from mgrobot.sim.trial import run_trial

        c = self.config
        rng = np.random.default_rng([c.seed, episode_id, attempt])
        if c.pile:
            from mgrobot.sim.layouts import clear, drop_pile, instances, remove_lost

            for _ in range(4):  # a pile whose every object rolled out of view is dropped again
                clear(self.scene)
                drop_pile(self.scene, instances(self.models, int(rng.integers(2, c.pile + 1)), rng), rng)
                remove_lost(self.scene)
                if self.scene.objects:
                    break
            obj = None
        else:
            model = self.models[int(rng.integers(len(self.models)))]
            obj = self.scene.set_object(model)
            self.scene.place_object(obj, rng)
        return run_trial(self.scene, self.gripper, obj, rng, c.collector, c.confirm, episode_id=episode_id,
                         shard=self.shard, seed=c.seed, continuous_angle=c.continuous_angle, replace=False)

    def episode(self, episode_id: int, stats: "WorkerStats", progress: Progress | None = None):
        """The first trainable trial for ``episode_id``; unconfirmed first successes are dropped and counted."""
        for attempt in range(MAX_ATTEMPTS):
            episode = self.trial(episode_id, attempt)
            stats.trials += 1
            stats.reasons[episode.grasp.reason] += 1
            kept = episode.trainable
            if not kept:
                stats.dropped_unconfirmed += 1
            if progress is not None:
                progress({"event": "trial", "label": episode.label if kept else None})
            if kept:
                return episode
        raise DataError(f"episode {episode_id}: {MAX_ATTEMPTS} unconfirmed grasps in a row; "
                        "check the objects and the gripper profile")

    def camera_attrs(self) -> dict:
        cam = self.scene.camera_record()
        return {"K": cam.K.tolist(), "world_T_camera": cam.world_T_camera.tolist(),
                "width": cam.width, "height": cam.height}


@dataclass
class WorkerStats:
    trials: int = 0
    dropped_unconfirmed: int = 0
    reasons: Counter = field(default_factory=Counter)
    record_s: float = 0.0


class ShardSink:
    """Where one worker's episodes go: its MCAP log (durable per episode) and Zarr shard (durable per block).

    Opening it recovers: the shard keeps its committed samples, and the episodes the MCAP parts
    hold beyond them are appended, so :attr:`done` episodes of ``ids`` are in the shard.
    """

    def __init__(self, out_dir: str | os.PathLike, worker: int, ids: range, config: CollectConfig,
                 attrs: dict | None = None):
        from mgdata.zarr import ZarrShard, ZarrWriter

        self.dir, self.worker, self.ids = Path(out_dir), worker, ids
        self.name = shard_name(worker)
        self.path = self.dir / f"{self.name}.zarr"
        size = config.image_size
        self.zarr = ZarrWriter(self.path, block=config.block, attrs=attrs, image_size=(size, size))
        self.committed = self.zarr.count
        self.positives = 0
        if self.committed:
            shard = ZarrShard(self.path)
            stored = shard.episode_ids()
            if stored.tolist() != list(ids[:self.committed]):
                raise DataError(f"{self.path}: holds episode ids {stored[0]}..{stored[-1]}, not worker {worker}'s "
                                f"{ids.start}..{ids.stop - 1}; it was collected with other settings")
            self.positives = int(shard.labels().sum())
        self.done = self.committed
        self.truncated_parts = 0
        self._recover()
        self.recovered = self.done - self.committed
        self.mcap = None
        self.mcap_path: Path | None = None

    def parts(self) -> list[Path]:
        """This worker's MCAP parts in session order."""
        found = []
        for p in self.dir.iterdir():
            m = _PART.match(p.name)
            if m and int(m.group(1)) == self.worker:
                found.append((int(m.group(2)), p))
        return [p for _, p in sorted(found)]

    def _recover(self) -> None:
        """Append to the shard, in id order, the logged episodes it has not committed; stop at a gap."""
        from mgdata.mcap import McapReader, TruncatedMcapWarning

        for part in self.parts():
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", TruncatedMcapWarning)
                for episode in McapReader(part).episodes():
                    position = episode.episode_id - self.ids.start
                    if position < self.done:
                        continue
                    if position > self.done:  # a missing log: the ids from here on are collected again
                        return
                    self.zarr.append(episode)
                    self.positives += episode.label
                    self.done += 1
            self.truncated_parts += any(issubclass(w.category, TruncatedMcapWarning) for w in caught)

    @property
    def negatives(self) -> int:
        return self.done - self.positives

    def open_log(self) -> Path:
        """Start this session's MCAP part; :meth:`write` does so at the first episode, so a session
        with nothing left to collect adds no part."""
        from mgdata.mcap import McapWriter

        parts = self.parts()
        k = int(_PART.match(parts[-1].name).group(2)) + 1 if parts else 0
        self.mcap_path = self.dir / f"{self.name}.part-{k:03d}.mcap"
        self.mcap = McapWriter(self.mcap_path)
        return self.mcap_path

    def write(self, episode) -> None:
        """Log ``episode`` (on disk when this returns), then hand it to the shard."""
        if self.mcap is None:
            self.open_log()
        self.mcap.write(episode)
        self.zarr.append(episode)
        self.positives += episode.label
        self.done += 1

    def close(self) -> None:
        """Commit the shard's tail and finish the log (summary and footer)."""
        try:
            self.zarr.close()
        finally:
            if self.mcap is not None:
                self.mcap.close()

    def __enter__(self) -> "ShardSink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def fill(collector: Collector, sink: ShardSink, stats: WorkerStats, progress: Progress | None = None,
         stop: int | None = None) -> None:
    """Collect the sink's remaining ids (up to position ``stop``), one trainable episode each."""
    for k in range(sink.done, len(sink.ids) if stop is None else min(stop, len(sink.ids))):
        episode = collector.episode(sink.ids[k], stats, progress)
        t = time.perf_counter()
        sink.write(episode)
        stats.record_s += time.perf_counter() - t


def collect_worker(config: dict, worker: int, ids: range, out_dir: str, progress: Progress | None = None) -> dict:
    """Fill ``out_dir``/shard-``worker`` with one episode per id of ``ids``, resuming what is there.

    ``progress`` (optional) receives small dicts: one ``start`` event, then one ``trial`` event
    per trial (``label`` 1/0, or None for a dropped unconfirmed grasp). Returns the worker's totals.
    """
    os.environ.setdefault("LP_NUM_THREADS", "1")  # lavapipe threads only fight the other workers
    cfg = CollectConfig.from_dict(config)
    t0 = time.perf_counter()
    stats = WorkerStats()
    collector = Collector(cfg, shard_name(worker))
    settings = {k: v for k, v in cfg.to_dict().items() if k != "out"}  # the shard may move; its contents do not
    attrs = {"collector": {**settings, "worker": worker, "ids": [ids.start, ids.stop]},
             "object_set": cfg.objects, "camera": collector.camera_attrs()}
    with ShardSink(out_dir, worker, ids, cfg, attrs) as sink:
        if progress is not None:
            progress({"event": "start", "done": sink.done, "positives": sink.positives,
                      "negatives": sink.negatives, "recovered": sink.recovered})
        if sink.done < len(ids):
            collector.warm_up()
        started = time.perf_counter()
        fill(collector, sink, stats, progress)
        collect_s = time.perf_counter() - started
    return {"worker": worker, "shard": str(sink.path), "logs": [str(p) for p in sink.parts()],
            "episodes": sink.done, "positives": sink.positives, "negatives": sink.negatives,
            "committed_before": sink.committed, "recovered": sink.recovered,
            "collected": sink.done - sink.committed - sink.recovered, "truncated_logs": sink.truncated_parts,
            "trials": stats.trials, "dropped_unconfirmed": stats.dropped_unconfirmed,
            "reasons": dict(stats.reasons), "startup_s": started - t0, "collect_s": collect_s,
            **collector.sim_totals(), "record_s": stats.record_s}


# ---------------------------------------------------------------- the local process pool


def _die_with_parent(parent_pid: int) -> None:
    """Ask Linux to SIGKILL this process when its parent dies, so a killed collect leaves no writers behind."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent died before the request took effect
        os._exit(1)


def _process_main(events, config: dict, worker: int, ids: range, out_dir: str, parent_pid: int) -> None:
    """Entry point of one local worker process: run :func:`collect_worker`, report through ``events``."""
    _die_with_parent(parent_pid)

    def progress(event: dict) -> None:
        if os.getppid() != parent_pid:  # where PR_SET_PDEATHSIG does not exist
            os._exit(1)
        events.put({**event, "worker": worker})

    try:
        result = collect_worker(config, worker, ids, out_dir, progress)
        events.put({"event": "done", "worker": worker, "result": result})
    except KeyboardInterrupt:  # Ctrl-C reaches every process of the group; the writers closed cleanly
        events.put({"event": "error", "worker": worker, "error": "interrupted"})
    except Exception as e:  # the parent reports it as one line and stops the other workers
        first = (str(e).splitlines() or [""])[0]
        events.put({"event": "error", "worker": worker,
                    "error": first if isinstance(e, DataError) else f"{type(e).__name__}: {first}"})


@dataclass
class CollectSummary:
    config: CollectConfig
    workers: list[dict]
    wall_s: float

    def total(self, key: str) -> int:
        return sum(w[key] for w in self.workers)

    @property
    def trials_per_s(self) -> float:
        return self.total("trials") / self.wall_s if self.wall_s > 0 else 0.0

    def report(self) -> str:
        c, t = self.config, self.total
        episodes, pos, neg = t("episodes"), t("positives"), t("negatives")
        sim = t("physics_s") + t("render_s") + t("record_s")
        per = 1e3 / max(t("trials"), 1)
        lines = [
            f"collected {episodes} episodes into {c.out} ({c.collector}, objects {c.objects}, seed {c.seed}, "
            f"{c.workers} worker{'s' * (c.workers > 1)})",
            f"  positives {pos}, negatives {neg} ({100 * pos / max(episodes, 1):.1f} % positive)",
            f"  this session: {t('collected')} new, {t('recovered')} recovered from the logs, {t('trials')} trials, "
            f"{t('dropped_unconfirmed')} unconfirmed first successes dropped; wall {self.wall_s:.1f} s",
        ]
        if t("trials"):
            lines.append(f"  {self.trials_per_s:.1f} trials/s; per trial: physics {t('physics_s') * per:.1f} ms, "
                         f"render {t('render_s') * per:.1f} ms, recording {t('record_s') * per:.1f} ms "
                         f"({100 * t('record_s') / sim:.0f} % of the workers' loop)")
        for w in self.workers:
            lines.append(f"  {w['shard']} ({w['episodes']} episodes) + {len(w['logs'])} MCAP part(s)")
        return "\n".join(lines)


def stored_config(out_dir: str | os.PathLike) -> CollectConfig | None:
    """The configuration recorded in ``out_dir``/collect.json, or None where there is none."""
    path = Path(out_dir) / COLLECT_FILE
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
        return CollectConfig.from_dict({**doc["config"], "out": str(out_dir)})
    except (ValueError, KeyError, TypeError) as e:
        raise DataError(f"{path}: unreadable ({type(e).__name__}: {e})") from None


def _write_record(out: Path, config: CollectConfig, sessions: list[dict]) -> None:
    """collect.json, replaced atomically so a kill never leaves half of it."""
    doc = {"software_version": __version__, "config": {k: v for k, v in config.to_dict().items() if k != "out"},
           "sessions": sessions}
    tmp = out / f".{COLLECT_FILE}.{os.getpid()}"
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    os.replace(tmp, out / COLLECT_FILE)


def _prepare(config: CollectConfig, resume: bool) -> list[dict]:
    """Check ``config.out`` for this run and record the config; returns the earlier sessions."""
    out = Path(config.out)
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: exists and is not a folder; choose another --out")
    busy = out.is_dir() and any(out.iterdir())
    if busy and not resume:
        raise DataError(f"{out}: not empty; pass --resume to continue the collection there, or choose a new --out")
    sessions: list[dict] = []
    if busy:
        stored = stored_config(out)
        if stored is None:
            raise DataError(f"{out}: not empty and holds no {COLLECT_FILE}, so it is no collection to resume; "
                            "choose a new --out")
        changed = stored.differences(config)
        if changed:
            raise DataError(f"{out} was collected with {', '.join(changed)}; --resume cannot change that "
                            "(drop those flags, or collect into a new --out)")
        sessions = json.loads((out / COLLECT_FILE).read_text()).get("sessions", [])
    out.mkdir(parents=True, exist_ok=True)
    _write_record(out, config, sessions)
    return sessions


def collect(config: CollectConfig, resume: bool = False, show_progress: bool = True) -> CollectSummary:
    """Run ``config.workers`` local worker processes into ``config.out`` and wait for all of them.

    ``resume`` continues a collection in a non-empty ``config.out`` (whose collect.json must hold
    the same configuration); without it such a folder is refused.
    """
    from tqdm import tqdm

    if not config.out:
        raise DataError("out: give the folder to collect into")
    load_objects(config.objects)  # a bad set name or mesh folder fails here, once, not in every worker
    sessions = _prepare(config, resume)
    started_at = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    ctx = mp.get_context("spawn")  # SAPIEN's Vulkan and PhysX state does not survive a fork
    events = ctx.Queue()
    procs = {w: ctx.Process(target=_process_main, name=f"metagrasp-collect-{w}", daemon=True,
                            args=(events, config.to_dict(), w, config.worker_ids(w), config.out, os.getpid()))
             for w in range(config.workers)}
    t0 = time.perf_counter()
    for p in procs.values():
        p.start()
    bar = tqdm(total=config.samples, desc="collecting", unit="ep", disable=None if show_progress else True,
               smoothing=0.05)
    results: dict[int, dict] = {}
    counts = Counter()
    try:
        while len(results) < len(procs):
            event = _next_event(events, procs, results)
            w, kind = event["worker"], event["event"]
            if kind == "error":
                raise DataError(f"worker {w}: {event['error']}; fix that, then run again with --resume")
            if kind == "done":
                results[w] = event["result"]
                continue
            if kind == "start":
                bar.update(event["done"])
                counts.update(positives=event["positives"], negatives=event["negatives"])
            elif kind == "trial":
                counts["trials"] += 1
                if event["label"] is None:
                    counts["dropped"] += 1
                else:
                    counts["positives" if event["label"] else "negatives"] += 1
                    bar.update(1)
            rate = counts["trials"] / max(time.perf_counter() - t0, 1e-9)
            bar.set_postfix_str(f"{rate:.1f} trials/s, +{counts['positives']} -{counts['negatives']}, "
                                f"{counts['dropped']} dropped", refresh=False)
    except KeyboardInterrupt:
        _stop(procs, graceful=True)
        raise
    except BaseException:
        _stop(procs, graceful=False)
        raise
    finally:
        bar.close()
    for p in procs.values():
        p.join()
    summary = CollectSummary(config, [results[w] for w in sorted(results)], time.perf_counter() - t0)
    sessions.append({"started": started_at, "wall_s": round(summary.wall_s, 2), "trials": summary.total("trials"),
                     "collected": summary.total("collected"), "recovered": summary.total("recovered"),
                     "episodes": summary.total("episodes")})
    _write_record(Path(config.out), config, sessions)
    return summary


def _next_event(events, procs: dict, results: dict) -> dict:
    """The next worker event; a worker that vanished without a word becomes an error event."""
    while True:
        try:
            return events.get(timeout=1.0)
        except queue_mod.Empty:
            pass
        for w, p in procs.items():
            if w not in results and not p.is_alive():
                try:  # its last words may have arrived while we looked
                    return events.get(timeout=1.0)
                except queue_mod.Empty:
                    return {"event": "error", "worker": w, "error": f"died with exit code {p.exitcode}"}


def _stop(procs: dict, graceful: bool) -> None:
    """End the workers. On Ctrl-C they are closing their writers already, so give them a moment;
    otherwise kill them: what they logged survives, and --resume picks it up."""
    deadline = time.monotonic() + (10.0 if graceful else 0.0)
    for p in procs.values():
        p.join(timeout=max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join()


__all__ = ["CollectConfig", "CollectSummary", "Collector", "ShardSink", "WorkerStats", "collect", "collect_worker",
           "fill", "load_objects", "shard_name", "stored_config", "COLLECT_FILE"]

