"""The local engine: one process per worker, progress on one bar, and the run's record.

A killed worker loses only the episode in flight (see :mod:`mgdata.datasets.recording`); ``resume``
continues a collection from what its folder holds, first closing the logs a kill left cut
(:mod:`mgrobot.collect.repair`). Worker processes ask Linux to die with their parent, so a killed
collect leaves no writers behind. One writer per folder: the run holds the folder's
:class:`~mgdata.files.lock.FolderLock` from its check of the folder to its last record, and every worker
holds the same open lock file, so the kernel frees the folder only when the last of them is gone.
"""

from __future__ import annotations

import ctypes
import datetime
import multiprocessing as mp
import os
import queue as queue_mod
import signal
import sys
import time
import warnings
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

from mgdata.errors import DataError
from mgdata.files.lock import FolderLock

from mgrobot.collect.config import CollectConfig, check_run, pin_checkpoint, prepare_run, write_record
from mgrobot.collect.repair import logged_episodes, repair_cut_logs
from mgrobot.collect.resources import check_resources
from mgrobot.collect.worker import collect_worker

__all__ = ["CollectSummary", "ProgressBar", "collect", "now", "run_collection"]


def _die_with_parent(parent_pid: int) -> None:
    """Ask Linux to SIGKILL this process when its parent dies, so a killed collect leaves no writers behind."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent died before the request took effect
        os._exit(1)


class _HeldLock:
    """The collection lock's open file, handed to a worker process: pickled for the spawn as the
    descriptor itself (passed to the child), so the worker holds the lock as long as it lives.
    The worker never unlocks it (that would free the folder for every holder); its exit closes it."""

    def __init__(self, fd: int):
        self.fd = fd

    def __reduce__(self):
        return _HeldLock._rebuild, (mp.reduction.DupFd(self.fd),)

    @staticmethod
    def _rebuild(dup) -> "_HeldLock":
        return _HeldLock(dup.detach())


def _process_main(events, config: dict, worker: int, ids: range, out_dir: str, parent_pid: int,
                  lock: _HeldLock | None = None) -> None:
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
    repaired: list[dict] = field(default_factory=list)  # the cut logs this session closed before it started
    started: str = ""  # UTC time the workers were started (ISO 8601)
    engine: dict = field(default_factory=dict)  # what another engine than the local pool adds to the session line

    def total(self, key: str) -> int:
        return sum(w[key] for w in self.workers)

    @property
    def trials_per_s(self) -> float:
        return self.total("trials") / self.wall_s if self.wall_s > 0 else 0.0

    def session(self, started: str) -> dict:
        """This session's line in collect.json."""
        t = self.total
        line = {"started": started, "wall_s": round(self.wall_s, 2), "trials": t("trials"),
                "collected": t("collected"), "recovered": t("recovered"), "episodes": t("episodes"), **self.engine}
        if self.unplaceable:
            line["unplaceable"] = self.unplaceable
        if self.unplanned:
            line["unplanned"] = self.unplanned
        return {**line, "repaired_logs": self.repaired} if self.repaired else line

    @property
    def unplaceable(self) -> dict[str, int]:
        """Trials skipped because their object never came into view, per object id."""
        total = Counter()
        for w in self.workers:
            total.update(w.get("unplaceable", {}))
        return dict(sorted(total.items()))

    @property
    def unplanned(self) -> int:
        """Trials skipped because the on-policy choice planned no grasp on their view."""
        return sum(w.get("unplanned", 0) for w in self.workers)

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
        if self.unplaceable:
            each = ", ".join(f"{k} {n}" for k, n in self.unplaceable.items())
            lines.append(f"  {sum(self.unplaceable.values())} trials skipped: the object never came to rest in view "
                         f"({each})")
        if self.unplanned:
            lines.append(f"  {self.unplanned} trials skipped: the {c.policy} policy planned no grasp on their view "
                         f"(a new scene each)")
        for r in self.repaired:
            lines.append(f"  {r['part']}: cut by a kill, {r['action']} ({r['episodes']} complete episodes)")
        for w in self.workers:
            lines.append(f"  {w['shard']} ({w['episodes']} episodes) + {len(w['logs'])} MCAP part(s)")
        return "\n".join(lines)


def now() -> str:
    """UTC now, ISO 8601 to the second: a session's ``started``."""
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def collect(config: CollectConfig, resume: bool = False, show_progress: bool = True,
            warn: Callable[[str], None] | None = None) -> CollectSummary:
    """Run ``config.workers`` local worker processes into ``config.out`` and wait for all of them.

    ``resume`` continues a collection in a non-empty ``config.out`` (whose collect.json must hold
    the same configuration); without it such a folder is refused, and so is a folder another run
    is writing. What the machine cannot hold is refused before anything starts
    (:func:`~mgrobot.collect.resources.check_resources`); its warnings go to ``warn`` (default
    :func:`warnings.warn`). A network policy's checkpoint is recorded with its content hash.
    """
    config = pin_checkpoint(config, resume)
    return run_collection(config, resume, lambda lock: _run_workers(config, _HeldLock(lock.fileno()), show_progress),
                          warn=warn)


def run_collection(config: CollectConfig, resume: bool, run: Callable[[FolderLock], CollectSummary],
                   warn: Callable[[str], None] | None = None, local: bool = True) -> CollectSummary:
    """What every engine does around its workers: check, lock, record, repair; ``run(lock)`` runs them.

    ``local``: the workers run on this machine, so its CPUs and memory are checked too (a cluster's
    are its scheduler's to place). The record naming the session is written last, after ``run``.
    """
    from mgrobot.sim.objects import resolve_objects

    check_run(config, resume)  # refusals that need no lock touch nothing, not even the lock file
    if local:
        for note in check_resources(config, resume):
            (warn or (lambda text: warnings.warn(text, stacklevel=4)))(note)
    # a bad set or mesh fails here, once, not in every worker; CoACD's cache misses are decomposed here, in parallel
    resolve_objects(config.objects, units=config.units, collision=config.collision)
    with FolderLock(config.out) as lock:
        sessions = prepare_run(config, resume)
        repaired = repair_cut_logs(config.out) if resume else []
        if repaired:  # on record at once, a complete line (a kill may end this session too): the logs' count so far
            write_record(config, sessions + [{"started": now(), "episodes": logged_episodes(config.out),
                                              "repaired_logs": repaired, "finished": False}])
        summary = run(lock)
        summary.repaired = repaired + summary.repaired
        write_record(config, sessions + [summary.session(summary.started)])
    return summary


class ProgressBar:
    """The one bar of a run, fed the workers' events: episodes done, trials/s, positives, negatives, dropped.

    A worker's ``start`` event sets its share afresh, so a retried worker (Ray) is not counted twice.
    """

    def __init__(self, config: CollectConfig, show: bool, t0: float | None = None):
        from mgdata.progress import Progress

        self.t0 = time.perf_counter() if t0 is None else t0
        self.bar = Progress(config.samples, "collecting", "episode", enabled=show)
        self.share: dict[int, Counter] = {}
        self.counts = Counter()

    def event(self, event: dict) -> None:
        """Take one ``start`` or ``trial`` event of worker ``event['worker']``; others are ignored."""
        kind, share = event["event"], self.share.setdefault(event["worker"], Counter())
        if kind == "start":
            new = Counter(done=event["done"], positives=event["positives"], negatives=event["negatives"])
            self.counts.update(new)
            self.counts.subtract(share)
            self.bar.update(new["done"] - share["done"], None)
            self.share[event["worker"]] = new
        elif kind == "trial":
            self.counts["trials"] += 1
            if event["label"] is None:
                self.counts["dropped"] += 1
            else:
                key = "positives" if event["label"] else "negatives"
                share.update({key: 1, "done": 1})
                self.counts[key] += 1
                self.bar.update(1, self._postfix())

    def _postfix(self) -> str:
        c = self.counts
        rate = c["trials"] / max(time.perf_counter() - self.t0, 1e-9)
        return f"{rate:.1f} trials/s, +{c['positives']} -{c['negatives']}, {c['dropped']} dropped"

    def close(self, finished: bool = True) -> None:
        """End the bar; a finished run's last line is printed (a failed run ends on its error alone)."""
        self.bar.close(finished)


def _run_workers(config: CollectConfig, lock: _HeldLock, show_progress: bool) -> CollectSummary:
    """Start the workers, follow their events on one bar, wait for all; stop them all on any failure."""
    started_at = now()
    ctx = mp.get_context("spawn")  # SAPIEN's Vulkan and PhysX state does not survive a fork
    events = ctx.Queue()
    procs = {w: ctx.Process(target=_process_main, name=f"metagrasp-collect-{w}", daemon=True,
                            args=(events, config.to_dict(), w, config.worker_ids(w), config.out, os.getpid(), lock))
             for w in range(config.workers)}
    t0 = time.perf_counter()
    try:
        for p in procs.values():
            p.start()
    except BaseException:
        _stop(procs, graceful=False)
        raise
    bar = ProgressBar(config, show_progress, t0)
    results: dict[int, dict] = {}
    try:
        while len(results) < len(procs):
            event = _next_event(events, procs, results)
            w, kind = event["worker"], event["event"]
            if kind == "error":
                raise DataError(f"worker {w}: {event['error']}; fix that, then run again with --resume")
            if kind == "done":
                results[w] = event["result"]
                continue
            bar.event(event)
        bar.close()
    except KeyboardInterrupt:
        _stop(procs, graceful=True)
        raise
    except BaseException:
        _stop(procs, graceful=False)
        raise
    finally:
        bar.close(finished=False)
    for p in procs.values():
        p.join()
    return CollectSummary(config, [results[w] for w in sorted(results)], time.perf_counter() - t0, started=started_at)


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
        if p.pid is None:  # never started
            continue
        p.join(timeout=max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join()
