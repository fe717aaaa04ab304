"""Collections in, training sets out: a collection folder as one input (:mod:`~mgdata.datasets.dataset`),
the sink a collector streams into (:mod:`~mgdata.datasets.recording`), an epoch's index math
(:mod:`~mgdata.datasets.sampler`) and held-out object splits (:mod:`~mgdata.datasets.splits`). Import the
module you need; this package loads none of them."""

__all__: list[str] = []
