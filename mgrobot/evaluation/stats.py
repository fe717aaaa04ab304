"""Success statistics: rates with Wilson intervals, and what one evaluation run adds up to.

Success rates pool the attempts of a cell. The 95 % interval is Wilson's score interval, which
keeps its coverage at rates near 0 or 1 and at the small counts of a per-object row, where the
normal approximation does not. Attempts on one object are not independent (a bad pose stays
bad), so the pooled interval is optimistic; ``object_sd`` in results.json shows the spread
between objects.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Iterable

from mgrobot.policy.base import sensor_seen

if TYPE_CHECKING:
    from mgrobot.evaluation.scenarios import Attempt, Round, ScenarioConfig

__all__ = ["EvalResult", "Rate", "rate_of", "wilson_closed_form", "wilson_interval"]


def wilson_interval(successes: int, attempts: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; (nan, nan) for no attempts."""
    if not 0 <= successes <= attempts:
        raise ValueError(f"successes {successes} not within 0..attempts ({attempts})")
    if attempts == 0:
        return math.nan, math.nan
    try:
        from scipy.stats import binomtest
    except ImportError:
        return wilson_closed_form(successes, attempts, confidence)
    ci = binomtest(successes, attempts).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def wilson_closed_form(k: int, n: int, confidence: float) -> tuple[float, float]:
    """The same interval from its formula, where scipy is missing (and to check scipy against)."""
    from statistics import NormalDist

    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _num(x: float) -> float | None:
    return None if math.isnan(x) else round(x, 6)


def _mean(xs: list[float]) -> float:
    return sum(xs) / len(xs) if xs else math.nan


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


def rate_of(attempts: Iterable[Attempt]) -> Rate:
    """The success rate of some attempts."""
    attempts = list(attempts)
    return Rate(sum(a.success for a in attempts), len(attempts))


def _grouped(attempts: list[Attempt], key) -> dict[str, Rate]:
    groups = defaultdict(list)
    for a in attempts:
        groups[key(a)].append(a)
    return {k: rate_of(v) for k, v in groups.items()}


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
    unplaceable: dict[str, int] = field(default_factory=dict)  # attempts not made per object: never came into view
    unplaceable_why: dict[str, str] = field(default_factory=dict)
    oracle: bool = False  # the policy read the simulator's exact images and masks, whatever config.sensor

    @property
    def sensor(self) -> str:
        """The camera the policy really saw through (:func:`mgrobot.policy.base.sensor_seen`)."""
        return sensor_seen(self.config.sensor, self.oracle)

    @property
    def overall(self) -> Rate:
        return rate_of(self.attempts)

    @property
    def unplaceable_total(self) -> int:
        """Attempts not made because their object could not be brought into view (not in any rate)."""
        return sum(self.unplaceable.values())

    def unplaceable_note(self) -> str:
        """What the table's ``n =`` line adds for attempts not made: ``, 5 not made (unplaceable: scissors 5)``."""
        if not self.unplaceable:
            return ""
        each = ", ".join(f"{k} {n}" for k, n in sorted(self.unplaceable.items()))
        return f", {self.unplaceable_total} not made (unplaceable: {each})"

    def per_object(self) -> dict[str, Rate]:
        """Each object's rate; an attempt that charged no object (a multi-object round's ``unseen``: the
        policy found nothing to grasp) counts in the overall rate only."""
        charged = [a for a in self.attempts if a.object_id]
        return dict(sorted(_grouped(charged, lambda a: a.object_id).items()))

    def per_texture(self) -> dict[str, Rate]:
        return _grouped(self.attempts, lambda a: a.texture)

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

    def _per_object_dict(self) -> dict[str, dict]:
        """Each object's rate, with its attempts not made (``unplaceable``) where it had any; an object
        never placed has a row of 0 attempts."""
        rows = {k: r.to_dict() for k, r in self.per_object().items()}
        for k, n in self.unplaceable.items():
            rows.setdefault(k, Rate(0, 0).to_dict())["unplaceable"] = n
        return dict(sorted(rows.items()))

    def to_dict(self, with_attempts: bool = True) -> dict:
        mean, sd = self.object_spread()
        d = {
            "policy": self.policy, "scenario": self.scenario, "set": self.set, "checkpoint": self.checkpoint,
            "oracle": self.oracle, "sensor": self.sensor,
            "objects_in_set": self.objects,
            "success": self.overall.to_dict(),
            "object_mean": _num(mean), "object_sd": _num(sd),
            "per_object": self._per_object_dict(),
            "per_texture": {k: r.to_dict() for k, r in self.per_texture().items()},
            "declutter": self.declutter.to_dict() if self.declutter else None,
            "attempts_per_object": _num(self.attempts_per_object),
            "reasons": dict(Counter(a.reason for a in self.attempts)),
            "replaced_lost": self.replaced_lost,
            "unplaceable": {"attempts": self.unplaceable_total, "per_object": dict(sorted(self.unplaceable.items())),
                            "why": dict(sorted(self.unplaceable_why.items()))},
            "timing": {"setup_s": round(self.setup_s, 3), "run_s": round(self.run_s, 3),
                       "attempts_per_s": _num(self.attempts_per_s),
                       "plan_s_mean": _num(_mean([a.plan_s for a in self.attempts])),
                       "grasp_s_mean": _num(_mean([a.grasp_s for a in self.attempts]))},
            "rounds": [r.to_dict() for r in self.rounds],
        }
        if with_attempts:
            d["attempts"] = [a.to_dict() for a in self.attempts]
        return d
