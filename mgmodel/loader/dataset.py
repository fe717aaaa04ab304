"""The torch ``IterableDataset`` over Zarr shards: which process reads which blocks, in which order,
and how items become batches (:mod:`mgmodel.loader` for the whole story)."""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable, Iterator, Sequence

import numpy as np
import torch
import torch.utils.data

from mgdata.datasets import sampler
from mgdata.augment import AUGMENTED_KIND, FLIP_VARIANTS, VARIANTS, AugmentedShard, shard_kind
from mgdata.errors import DataError
from mgdata.episode.labels import LabelConfig
from mgdata.datasets.sampler import AUGMENT_MODES
from mgdata.zarr import ZarrShard

from mgmodel.loader.batches import labeled_batch, labeled_item
from mgmodel.loader.decode import labeled_sample, read_block
from mgmodel.loader.index import ShardIndex, require_depth

__all__ = ["BUFFER_BLOCKS", "GraspDataset"]

#: Default window, in blocks: episode blocks are worth 22 items each under "all"; augmented ones are not.
BUFFER_BLOCKS = {"episodes": 4, AUGMENTED_KIND: 16}


class GraspDataset(torch.utils.data.IterableDataset):
    """Label-mapped training samples of Zarr shards, read block by block (:mod:`mgmodel.loader`).

    ``paths``: shards of one kind. ``augment``: False, True/"random", "flip" or "all" (episode shards).
    ``variants``: the (flip, degrees) pairs. ``label_config``: the label maps. ``shuffle``/``seed``:
    block order and window shuffle. ``buffer_blocks``: blocks per window (memory vs. mixing).
    ``batch_size``/``drop_last``/``balanced``: yield whole batches. ``image_dtype``/``targets``:
    the output layout. ``objects``: keep only samples whose objects are all in this set (one side
    of :func:`mgdata.datasets.splits.split_by_object`; ``split`` says which objects of a scene count).
    ``depth``: each item also carries ``depth``, its heights above the table (m) aligned with its image
    (:mod:`mgmodel.loader.decode`); shards without depth are refused, named.
    """

    def __init__(self, paths, *, augment=False, variants: Sequence = VARIANTS,
                 label_config: LabelConfig = LabelConfig(), shuffle: bool = True, seed: int = 0,
                 buffer_blocks: int | None = None, batch_size: int | None = None, balanced: bool = False,
                 drop_last: bool = False, image_dtype: str = "float32", targets: str = "full",
                 objects: Iterable[str] | None = None, split: str = "scene", depth: bool = False):
        self.paths = [os.fspath(p) for p in ([paths] if isinstance(paths, (str, os.PathLike)) else paths)]
        if not self.paths:
            raise DataError("GraspDataset: no shard paths given")
        self.augment = "random" if augment is True else augment
        if self.augment == "flip":  # a random draw among the two flip variants
            self.augment, variants = "random", FLIP_VARIANTS
        if self.augment not in AUGMENT_MODES:
            raise DataError(f"GraspDataset: augment={augment!r} is not one of False, True/'random', 'flip', 'all'")
        if image_dtype not in ("float32", "uint8"):
            raise DataError(f"GraspDataset: image_dtype {image_dtype!r} is not 'float32' or 'uint8'")
        if targets not in ("full", "compact"):
            raise DataError(f"GraspDataset: targets {targets!r} is not 'full' or 'compact'")
        self.targets = targets
        if batch_size is not None and batch_size < 1:
            raise DataError(f"GraspDataset: batch_size {batch_size} must be at least 1")
        if balanced and (batch_size is None or batch_size % 2):
            raise DataError("GraspDataset: balanced batches need an even batch_size (16 → 8 positive + 8 negative)")
        kinds = {shard_kind(p) for p in self.paths}
        if len(kinds) > 1:
            raise DataError(f"GraspDataset: shards mix kinds {sorted(kinds)}; use one kind per dataset")
        self.kind = kinds.pop()
        if self.kind == AUGMENTED_KIND and self.augment:
            raise DataError("GraspDataset: augmented shards are augmented already; use augment=False")
        self.label_config, self.shuffle, self.seed = label_config, bool(shuffle), int(seed)
        self.buffer_blocks = int(BUFFER_BLOCKS[self.kind] if buffer_blocks is None else buffer_blocks)
        if self.buffer_blocks < 1:
            raise DataError(f"GraspDataset: buffer_blocks {buffer_blocks} must be at least 1")
        self.batch_size, self.balanced, self.drop_last, self.image_dtype = batch_size, bool(balanced), drop_last, \
            image_dtype
        self._epoch: int | None = None
        self._iterations = 0
        self.rank, self.world = 0, 1
        self._open: tuple[int, list] | None = None
        self.index = ShardIndex.episodes(self.paths, variants, self.augment) if self.kind == "episodes" else \
            ShardIndex.augmented(self.paths)
        self.depth = bool(depth)
        if self.depth:
            require_depth(self.paths)
        if objects is not None:
            self.index.restrict(objects, split)
        self.variants, self.height, self.width = self.index.variants, self.index.height, self.index.width
        self._view = self.index.view
        self._units = self.index.units(self.augment)

    # ---- public ----

    @property
    def num_samples(self) -> int:
        """Items in one epoch, before batching (balanced batches repeat some of the minority class)."""
        return self.index.num_samples(self.augment)

    def __len__(self) -> int:
        if self.batch_size is not None:
            raise TypeError("GraspDataset yields batches; the batch count depends on the workers, "
                            "use .num_samples for the items per epoch")
        return self.num_samples

    def set_epoch(self, epoch: int) -> None:
        """Fix the epoch's shuffle: call it before each epoch for orders that depend on the seed and
        the epoch alone. Without it, each DataLoader iterator draws its order from torch's RNG
        (reproducible under ``torch.manual_seed``). Persistent workers keep the value they started
        with and count their epochs on top of it, so their epochs differ either way."""
        if int(epoch) < 0:
            raise DataError(f"set_epoch: {epoch} must be a non-negative integer")
        self._epoch = int(epoch)

    def share(self, rank: int, world: int) -> None:
        """Yield this rank's slice ``batch[rank::world]`` of every global batch (DDP): every rank walks
        the same item order, which costs next to nothing, and augments and labels only its own items,
        which is most of a sample's cost. A last partial batch too small to give every rank an item
        is dropped on every rank, so all ranks take the same number of steps."""
        if self.batch_size is None or not 0 <= rank < world:
            raise DataError(f"GraspDataset.share({rank}, {world}): needs batches and 0 <= rank < world")
        self.rank, self.world = int(rank), int(world)

    def object_ids(self) -> list[tuple[str, ...]]:
        """Per sample of the shards (object filter or not), the ids of its scene's objects."""
        return list(self.index.objects)

    def labels(self) -> np.ndarray:
        """Per sample of the shards, the label."""
        return self.index.label

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_open": None}

    # ---- iteration ----

    def _shards(self) -> list:
        """This process's open stores: opened on first use, again after a fork, never pickled."""
        if self._open is None or self._open[0] != os.getpid():
            opener = ZarrShard if self.kind == "episodes" else AugmentedShard
            self._open = (os.getpid(), [opener(p) for p in self.paths])
        return self._open[1]

    def _epoch_key(self, info) -> list[int]:
        """The seed of this epoch's order, the same in every worker of one DataLoader iterator."""
        self._iterations += 1  # per copy: a persistent worker's copy counts its epochs
        return sampler.epoch_key(self._epoch, self._iterations - 1,
                                 None if info is None else int(info.seed - info.id))  # the iterator's base seed

    def _sample(self, unit, data, pos: int, index: int, var: int):
        return labeled_sample(self.index, unit, data, pos, index, var, self.label_config)

    def _order(self, labels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The window's item order: shuffled, or balanced batches of half positives, half negatives."""
        order = sampler.window_order(labels, rng, self.shuffle, self.batch_size // 2 if self.balanced else None)
        if self.balanced and not len(order):
            warnings.warn(f"GraspDataset: a window of {len(labels)} items holds only "
                          f"{'positives' if (labels == 1).any() else 'negatives'}; its items are dropped from "
                          f"balanced batches (raise buffer_blocks)", stacklevel=2)
        return order

    def _stream(self, info) -> Iterator[tuple]:
        """The epoch's items in order, as the arguments of :meth:`_sample` (labelled by the caller)."""
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        key = self._epoch_key(info)
        rng = np.random.default_rng([self.seed, 0, *key])
        order = sampler.shuffled(len(self._units), rng, self.shuffle)
        choice = sampler.choose_variants(self._view.inside, np.random.default_rng([self.seed, 1, *key])) \
            if self.augment == "random" else None
        local = np.random.default_rng([self.seed, 2, wid, *key])
        mine = [self._units[u] for u in sampler.deal(order, wid, nw)]
        for window in sampler.windows(mine, self.buffer_blocks):
            datas, parts = [], []
            for w, unit in enumerate(window):
                index, pos, var = self.index.items(unit, self.augment, choice)
                datas.append(read_block(self.index, self._shards()[unit[0]], unit, self.depth))
                parts.append((np.full(len(index), w), pos, index, var, self.index.labels_of(unit, pos, index)))
            which, pos, index, var, labels = (np.concatenate(x) for x in zip(*parts))
            for q in self._order(labels, local):
                w = int(which[q])
                yield window[w], datas[w], int(pos[q]), int(index[q]), int(var[q])

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        stream = self._stream(info)
        if self.batch_size is None:
            for args in stream:
                lab, meta, heights = self._sample(*args)
                yield labeled_item(lab, meta, self.image_dtype, self.targets, heights)
            return
        labs, metas, depths, place = [], [], [], 0  # place: position in the global batch
        for args in stream:
            if place % self.world == self.rank:
                lab, meta, heights = self._sample(*args)
                labs.append(lab)
                metas.append(meta)
                depths.append(heights)
            place += 1
            if place == self.batch_size:
                yield labeled_batch(labs, metas, self.image_dtype, self.targets, info is not None,
                                    depths if self.depth else None)
                labs, metas, depths, place = [], [], [], 0
        if place >= self.world and not self.drop_last and not self.balanced:
            yield labeled_batch(labs, metas, self.image_dtype, self.targets, info is not None,
                                depths if self.depth else None)
