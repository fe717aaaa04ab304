"""MetaGrasp in simulation, by stage: ``sim`` (the SAPIEN world), ``collect`` (datasets),
``evaluation`` (policies, scenarios, statistics, reports), ``replay`` (Rerun and pictures), and
``cli`` (their verbs). Importing a stage's package starts no simulator."""

__all__ = ["cli", "collect", "errors", "evaluation", "replay", "sim"]
