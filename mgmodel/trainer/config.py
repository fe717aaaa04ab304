"""What a training run is, where the trainer has always looked for it: :class:`TrainConfig`, declared
(with its defaults and checks) in :mod:`mgmodel.options`, which ``metagrasp train --help`` reads
without importing torch."""

from __future__ import annotations

from mgmodel.options import (ARCH_DEFAULTS, DEFAULTS, MAX_EPOCHS, MAX_STEPS, PER_CPU, RUN_FIELDS, SESSION_FIELDS,
                             UNRECORDED, TrainConfig)

__all__ = ["ARCH_DEFAULTS", "DEFAULTS", "MAX_EPOCHS", "MAX_STEPS", "PER_CPU", "RUN_FIELDS", "SESSION_FIELDS",
           "UNRECORDED", "TrainConfig"]
