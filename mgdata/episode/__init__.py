"""What a grasp episode is: the record and its training sample (:mod:`~mgdata.episode.records`), the
JSON Schemas they are checked against (:mod:`~mgdata.episode.schema`), the per-pixel label map
(:mod:`~mgdata.episode.labels`), object meshes as bytes (:mod:`~mgdata.episode.meshes`) and synthetic
episodes for tests and benchmarks (:mod:`~mgdata.episode.synthetic`). Import the module you need: each
keeps its own ``__all__``, and this package loads none of them, so ``import mgdata.episode.records``
stays light."""

__all__: list[str] = []
