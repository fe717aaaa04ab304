"""Running evaluations: one policy through one scenario on one set, or every combination at once.

:func:`evaluate` runs one policy through one scenario on one object set and returns an
:class:`~mgrobot.evaluation.stats.EvalResult`; :func:`evaluate_all` runs every (scenario, set,
policy) of a study with progress bars and, when asked, records every attempt for the replay
(:class:`TrialRecorder`). :mod:`~mgrobot.evaluation.report` turns the results into the table,
results.json and the plot.
"""

from __future__ import annotations

import os
from pathlib import Path

from mgdata.files.atomic import remove_stale, temporary_name
from mgdata.errors import DataError
from mgdata.episode.records import Episode

from mgrobot.evaluation.scenarios import ScenarioConfig, ScenarioRun
from mgrobot.evaluation.stats import EvalResult
from mgrobot.policy import Policy, make_policy
from mgrobot.replay.maps import maps_path, save_maps, trial_key

__all__ = ["TrialRecorder", "evaluate", "evaluate_all"]


def evaluate(policy: Policy, scenario: str, objects, *, config: ScenarioConfig | None = None,
             set_name: str | None = None, on_attempt=None, on_episode=None,
             checkpoint: str | None = None) -> EvalResult:
    """Run ``policy`` (a :class:`mgrobot.policy.Policy`) through ``scenario`` on ``objects``.

    ``objects``: a set name, a mesh folder, or a list of :class:`mgrobot.sim.objects.ObjectModel`
    (named ``set_name``, default the first model's set); ``config`` defaults to the paper's
    protocol. ``on_attempt(attempt)`` and ``on_episode(episode)`` are called after every attempt.
    """
    if isinstance(objects, (str, Path)):
        from mgrobot.sim.objects import resolve_objects

        set_name, models = resolve_objects(str(objects), skip_bad=True)
    else:
        models = list(objects)
        if not models:
            raise DataError("objects: the list of models is empty")
        set_name = set_name or models[0].set
    config = config or ScenarioConfig()
    run = ScenarioRun(policy, scenario, models, set_name, config, on_attempt, on_episode).run()
    return EvalResult(policy.name, scenario, set_name, config, run.attempts, run.rounds, len(models),
                      run.setup_s, run.run_s, run.replaced_lost, checkpoint, run.unplaceable, run.unplaceable_why,
                      policy.oracle)


class TrialRecorder:
    """Every attempt's episode into one MCAP file (collector "eval"), and the 16 affordance maps of
    the first ``keep_maps`` attempts of each network policy's run beside it, for the replay.

    The file carries the meshes of the objects its trials show (each once, an MCAP attachment), so
    the replay needs nothing else: :meth:`add_models` names the models before their trials are written.

    The file is written under a temporary name in its folder and renamed by :meth:`close`, with
    the maps beside it (an older maps file of that name goes, so no stale maps sit beside a new
    recording); :meth:`discard` (or leaving the ``with`` block by an exception) drops it, so a
    failed evaluation leaves no recording. Whether ``path`` may be replaced is decided before.
    """

    def __init__(self, path: str | Path, keep_maps: int = 8):
        from mgdata.mcap import McapWriter

        self.path, self.keep_maps = Path(path), keep_maps
        self.path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale(self.path)
        self._tmp = temporary_name(self.path)
        self.meshes: dict = {}  # content hash → mesh, read by the writer at each trial's first use of one
        self.writer = McapWriter(self._tmp, meshes=self.meshes)
        self.maps: dict[str, object] = {}

    def add_models(self, models) -> None:
        """The object models whose trials may be written (their meshes are attached as they are first used)."""
        from mgrobot.replay.meshes import model_meshes

        self.meshes.update(model_meshes(models))

    def watch(self, policy: Policy) -> None:
        """Ask a network policy to keep the maps of its last plan."""
        if hasattr(policy, "keep_maps"):
            policy.keep_maps = self.keep_maps > 0

    def write(self, policy: Policy, episode: Episode) -> None:
        self.writer.write(episode)
        kept = getattr(policy, "last_maps", None)
        if kept is not None and sum(k.startswith(episode.shard + "/") for k in self.maps) < self.keep_maps:
            self.maps[trial_key(episode)] = kept.astype("float16")

    def close(self) -> None:
        """Finish the recording and put it, and its maps, in place."""
        try:
            self.writer.close()
            if self.maps:
                save_maps(self.path, self.maps)
            else:
                maps_path(self.path).unlink(missing_ok=True)
            os.replace(self._tmp, self.path)
        except BaseException:
            self._tmp.unlink(missing_ok=True)
            raise

    def discard(self) -> None:
        """Drop the recording of a run that did not finish (also when closing it fails, as on a full disk)."""
        try:
            self.writer.close()
        finally:
            self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "TrialRecorder":
        return self

    def __exit__(self, kind, *exc) -> None:
        if kind is None:
            self.close()
        else:
            self.discard()


def evaluate_all(policies: list[str], scenarios: list[str], sets: list[tuple[str, list]], config: ScenarioConfig,
                 *, models: dict | None = None, checkpoints: dict[str, str] | None = None,
                 recorder: TrialRecorder | None = None, progress: bool = True) -> list[EvalResult]:
    """Every scenario × set × policy (names of :func:`~mgrobot.policy.policy_names`), the same
    scenes for every policy (seeded by ``config.seed``). ``models`` holds the network policies'
    trained models and ``checkpoints`` their paths (stored with the results); ``recorder`` gets
    every attempt. A progress bar per run goes to stderr."""
    from mgdata.progress import Progress

    models, checkpoints = models or {}, checkpoints or {}
    results = []
    for scenario in dict.fromkeys(scenarios):
        for set_name, set_models in sets:
            for name in dict.fromkeys(policies):
                policy = make_policy(name, config.seed, model=models.get(name), tta=config.tta,
                                     rule=config.rule)
                if recorder is not None:
                    recorder.watch(policy)
                    recorder.add_models(set_models)
                per_object = scenario in ("singular", "texture")
                total = len(set_models) * config.grasps * (len(config.textures) if scenario == "texture" else 1)
                bar = Progress(total if per_object else None, f"{name} {scenario} {set_name}", "grasp",
                               enabled=progress)
                try:
                    results.append(evaluate(policy, scenario, set_models, config=config, set_name=set_name,
                                            checkpoint=checkpoints.get(name),
                                            on_attempt=lambda a, bar=bar: bar.update(1),
                                            on_episode=(lambda ep, p=policy: recorder.write(p, ep))
                                            if recorder is not None else None))
                    bar.close()
                finally:
                    bar.close(finished=False)
    return results
