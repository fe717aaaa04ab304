"""A bad setting that names its field, so each front end can name its own spelling of it (a CLI flag)."""

from __future__ import annotations

from mgdata.errors import DataError

__all__ = ["FieldError"]


class FieldError(DataError):
    """``field``: ``problem`` — the one-line message, with both parts kept for whoever reports it."""

    def __init__(self, field: str, problem: str):
        super().__init__(f"{field}: {problem}")
        self.field, self.problem = field, problem

    def __reduce__(self):
        return type(self), (self.field, self.problem)
