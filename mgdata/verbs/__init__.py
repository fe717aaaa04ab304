"""The data verbs: ``validate``, ``inspect``, ``convert``, ``migrate`` and ``augment``
(:mod:`~mgdata.verbs.cli`), with the checks of :mod:`~mgdata.verbs.validate` and the statistics and
contact sheets of :mod:`~mgdata.verbs.inspect`. Import the module you need; this package loads none of
them."""

__all__: list[str] = []
