"""One collection worker: its simulated workspace and its loop over a range of episode ids.

Determinism: each trial's randomness (object, placement, pixel, angle) comes from ``(seed,
episode id, attempt)`` alone, with the object placed afresh for every trial. The same
configuration gives the same dataset bit for bit; after an interruption (a worker whose scene saw
other trials before) the same trials and images — measured: 200 ids run in another order kept
every image and grasp, and one trajectory differed by PhysX float noise (micrometres at the
fingers). Pile trials (``pile``) are the same bit for bit in an uninterrupted run, but after an
interruption a pile comes to rest differently: its many contacts amplify that noise (the objects
drawn for it stay the same).

Sensing: the recorded colour images, and the depth recorded beside them, are what the
collection's ``sensor`` (:mod:`mgrobot.sim.sensor`) gives of the rendered ones, its noise seeded
from the trial like everything else; an on-policy grasp is planned on that same view, the one
frame captured once (:class:`FrameOnce`). Each view's depth is recorded: the pre-grasp one and
the post view's (a CGS positive's corrected pose, the view its training sample shows). The
labels and the stored masks stay the simulator's: they are the teacher, not what a robot sees.
Under the ideal sensor the rendered images are recorded as before, without depth. A policy that
plans no grasp on a trial's view (a realistic sensor's segmentation found no object) gets a new
scene, as an object that never came into view does; :data:`MAX_UNPLANNED` in a row end the id.

:func:`collect_worker` is a plain function of plain arguments so any engine (the local process
pool of :mod:`mgrobot.collect.pool`, Ray tasks) can run it. SAPIEN is imported only when a
:class:`Collector` is built, so ``LP_NUM_THREADS`` set by the worker applies.
"""

from __future__ import annotations

import os
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Callable

from mgdata.errors import DataError
from mgdata.datasets.recording import ShardSink, shard_name

from mgrobot.collect.config import CollectConfig
from mgrobot.policy import Policy, PolicyObservation, make_policy
from mgrobot.sim.sensor import Sensor, sensor_model

__all__ = ["MAX_ATTEMPTS", "MAX_UNPLACEABLE", "MAX_UNPLANNED", "Collector", "FrameOnce", "Progress", "Unplanned",
           "WorkerStats", "collect_worker", "fill"]

MAX_ATTEMPTS = 1000  # per episode id; only a pathological setup drops this many unconfirmed grasps in a row
MAX_UNPLACEABLE = 20  # per episode id: trials in a row whose object never came into view (a set that cannot be seen)
MAX_UNPLANNED = 20  # per episode id: trials in a row on whose view the policy planned nothing (it sees no object)

Progress = Callable[[dict], None]


@dataclass
class WorkerStats:
    trials: int = 0
    dropped_unconfirmed: int = 0
    reasons: Counter = field(default_factory=Counter)
    record_s: float = 0.0
    unplaceable: Counter = field(default_factory=Counter)  # trials skipped, per object: it never came into view
    unplanned: int = 0  # trials skipped: the on-policy choice planned no grasp on the view


class Unplanned(Exception):
    """The on-policy choice planned no grasp on a trial's view (its sensor's perception found no object)."""


class FrameOnce:
    """``sensor`` capturing each rendered frame once between resets: the on-policy choice and the
    recorded episode share the one noisy frame of the pre-grasp view instead of making it twice
    (about 17 ms at 224²). The rendered frame is the scene's cached one, so it is told by identity."""

    def __init__(self, sensor: Sensor):
        self.sensor = sensor
        self._last: tuple | None = None

    @property
    def model(self):
        return self.sensor.model

    @property
    def ideal(self) -> bool:
        return self.sensor.ideal

    def reset(self, seed: int | list[int]) -> None:
        self.sensor.reset(seed)
        self._last = None

    def capture(self, rgb, depth, K):
        """:meth:`Sensor.capture`, or the frame it gave for these very arrays since the last reset."""
        last = self._last
        if last is not None and last[0] is rgb and last[1] is depth:
            return last[2]
        out = self.sensor.capture(rgb, depth, K)
        self._last = (rgb, depth, out)
        return out


class Collector:
    """One simulated workspace that turns an episode id into a trial, deterministically."""

    def __init__(self, config: CollectConfig, shard: str = ""):
        from mgrobot.sim.gripper import build_workspace
        from mgrobot.sim.objects import resolve_objects
        from mgrobot.sim.randomize import parse_randomize

        self.config, self.shard = config, shard
        _, self.models = resolve_objects(config.objects, units=config.units, collision=config.collision)
        self.scene, self.gripper = build_workspace(config.image_size, config.profile, rest=config.rest)
        self.randomization = parse_randomize(config.randomize)
        self.sensor = Sensor(sensor_model(config.sensor))
        self.frames = FrameOnce(self.sensor)
        self.policy = _on_policy(config)
        self.choose = _chooser(self.policy, self.frames) if self.policy is not None else None
        self._base = replace(self.scene.stats)

    def warm_up(self) -> float:
        """Render once (the first frame compiles shaders: seconds) and start the time totals after it."""
        t = time.perf_counter()
        self.scene.observe()
        self._base = replace(self.scene.stats)
        return time.perf_counter() - t

    def sim_totals(self) -> dict:
        """Physics and render time and counts since :meth:`warm_up`, and the random-rest drops that
        fell back to broadest side down."""
        now, base = self.scene.stats, self._base
        return {"physics_s": now.step_s - base.step_s, "render_s": now.render_s - base.render_s,
                "steps": now.steps - base.steps, "renders": now.renders - base.renders,
                "drops": now.drops - base.drops, "rest_fallbacks": now.rest_fallbacks - base.rest_fallbacks}

    def trial(self, episode_id: int, attempt: int = 0):
        """Attempt ``attempt`` at episode ``episode_id``: pick an object (or a pile), drop it afresh, run one trial."""
        import numpy as np

        from mgrobot.sim.randomize import randomize
        from mgrobot.sim.trial import run_trial

        c = self.config
        rng = np.random.default_rng([c.seed, episode_id, attempt])
        if self.policy is not None:  # its own stream, from the trial alone: a resume plans the same grasps
            self.policy.reset([c.seed, episode_id, attempt, 1])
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
            from mgrobot.sim.layouts import place_object

            model = self.models[int(rng.integers(len(self.models)))]
            obj = self.scene.set_object(model)
            place_object(self.scene, obj, rng)
        # its own stream (spawn draws nothing from rng): the objects and poses do not depend on the profile
        randomize(self.scene, self.randomization, rng.spawn(1)[0])
        self.frames.sensor = self.sensor  # the collection's camera, also where one was swapped in
        self.frames.reset([c.seed, episode_id, attempt, 2])  # an on-policy choice sees the frame the episode records
        episode = run_trial(self.scene, self.gripper, obj, rng, c.collector, c.confirm, episode_id=episode_id,
                            shard=self.shard, seed=c.seed, continuous_angle=c.continuous_angle, replace=False,
                            choose=self.choose, with_depth=not self.sensor.ideal)
        return _sensed(episode, self.frames)

    def episode(self, episode_id: int, stats: WorkerStats, progress: Progress | None = None):
        """The first trainable trial for ``episode_id``; unconfirmed first successes are dropped and counted,
        and so are trials whose object could not be brought into view and trials on whose view the policy
        planned nothing (the next attempt draws a new scene)."""
        from mgrobot.sim.layouts import Unplaceable

        skipped = unplanned = 0
        for attempt in range(MAX_ATTEMPTS):
            try:
                episode = self.trial(episode_id, attempt)
            except Unplaceable as e:
                stats.unplaceable[e.object_id] += 1
                skipped += 1
                if skipped >= MAX_UNPLACEABLE:
                    raise DataError(f"episode {episode_id}: {skipped} trials in a row could not place their object; "
                                    f"the last: {e}") from None
                continue
            except Unplanned as e:
                stats.unplanned += 1
                unplanned += 1
                if unplanned >= MAX_UNPLANNED:
                    raise DataError(f"episode {episode_id}: {unplanned} trials, each in a new scene, planned no grasp; "
                                    f"the last: {e}") from None
                continue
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


def _on_policy(config: CollectConfig) -> Policy | None:
    """The registered policy that picks each trial's grasp, or None for ``random``: the paper's rule, drawn
    from the trial's own stream by :func:`~mgrobot.sim.trial.run_trial` (so such data stays as it was).
    A network policy gets the collection's ``checkpoint``, ``tta`` and ``rule``, no retry memory (every
    trial is a fresh scene) and one torch thread per worker."""
    if config.policy == "random":
        return None
    policy = make_policy(config.policy, config.seed, checkpoint=config.checkpoint or None, tta=config.tta,
                         rule=config.rule, retry_memory=False)
    if config.checkpoint:
        import torch  # loaded with the network already: this only limits its threads

        torch.set_num_threads(1)
    return policy


def _sensed(episode, sensor: Sensor | FrameOnce):
    """``episode`` as ``sensor`` records it: its colour images and both views' depth (the rendered ones in
    ``episode.depth`` and ``episode.post_depth``) through the sensor, and the sensor's parameters; masks
    and labels as they were."""
    if sensor.ideal:
        return replace(episode, sensor=sensor.model.to_dict())
    K = episode.camera.K
    pre_rgb, depth = sensor.capture(episode.pre_rgb, episode.depth, K)
    if episode.post_rgb is episode.pre_rgb:  # no corrected view: the sample reuses the pre-grasp one
        post_rgb, post_depth = pre_rgb, depth
    else:
        post_rgb, post_depth = sensor.capture(episode.post_rgb, episode.post_depth, K)
    return replace(episode, pre_rgb=pre_rgb, post_rgb=post_rgb, depth=depth, post_depth=post_depth,
                   sensor=sensor.model.to_dict())


def _chooser(policy: Policy, sensor: FrameOnce):
    """The on-policy grasp choice: ``policy``'s plan on ``sensor``'s view of the scene (an oracle policy's
    on the ideal one); :class:`Unplanned` where it plans none."""

    def choose(scene):
        plan = policy.plan(PolicyObservation.from_scene(scene, policy.sensor_for(sensor)))
        if plan is None:
            raise Unplanned(f"the {policy.name} policy planned no grasp on a view with its object in it (under a "
                            f"realistic sensor: its segmentation found no object)")
        return plan.u, plan.v, plan.angle_index

    return choose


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
    attrs = {"collector": {**cfg.settings(), "worker": worker, "ids": [ids.start, ids.stop]},
             "object_set": cfg.objects, "camera": collector.camera_attrs()}
    from mgrobot.replay.meshes import model_meshes

    meshes = model_meshes(collector.models)  # each MCAP part carries the meshes of its episodes
    with ShardSink(out_dir, worker, ids, image_size=cfg.image_size, block=cfg.block, attrs=attrs,
                   meshes=meshes, has_depth=not collector.sensor.ideal) as sink:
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
            "reasons": dict(stats.reasons), "unplaceable": dict(stats.unplaceable), "unplanned": stats.unplanned,
            "startup_s": started - t0, "collect_s": collect_s,
            **collector.sim_totals(), "record_s": stats.record_s}
