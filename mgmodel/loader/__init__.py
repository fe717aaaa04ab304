"""The torch side of training data: :class:`GraspDataset` over Zarr shards, batches, and the trainer's split.

One concern a module: :mod:`~mgmodel.loader.index` the per-sample columns read once (which items
an epoch holds is :mod:`mgdata.datasets.sampler`'s index math over them), :mod:`~mgmodel.loader.decode`
a block's images to label maps, :mod:`~mgmodel.loader.batches` the tensor layout and how it
crosses processes, :mod:`~mgmodel.loader.dataset` the torch ``IterableDataset`` (order, workers,
batches), :mod:`~mgmodel.loader.frame` padding and crop windows, :mod:`~mgmodel.loader.training`
what the trainer opens.

:class:`GraspDataset` is a ``torch.utils.data.IterableDataset`` over one or many shards of kind
"episodes" or "augmented" (local paths or fsspec URLs). It never indexes at random: each epoch
it shuffles the order of the blocks (a block = one shard file), deals them out to the DataLoader
workers round-robin, so every sample comes exactly once per epoch and no two workers read the
same block, reads ``buffer_blocks`` blocks at a time and shuffles the items of that window (the
index math is :mod:`mgdata.datasets.sampler`). Each worker opens its own stores on first use: the dataset
pickles with no open handle.

On episode shards, ``augment`` picks the items: ``False`` (default) one per trainable episode;
``"random"`` (or ``True``) one random variant of the 22 per episode and epoch, drawn among those
that keep the grasp in the image; ``"flip"`` the same draw between the sample and its vertical
flip only (:data:`mgdata.augment.FLIP_VARIANTS`, the ablation without the ±5° rotations);
``"all"`` every item of :class:`mgdata.augment.AugmentedView`, the same items with the same index
as a store written by ``metagrasp augment``. The lazy path is the better shuffle for the memory: a
window holds source images, each worth 22 items, while a materialized store keeps the 22 variants
of a source next to each other, so its window of ``buffer_blocks`` (default 16 there) blocks mixes
only ~``buffer_blocks·block/22`` sources.

Each item (or batch, stacked along a first dimension) is a dict of tensors:

- ``image`` float32 (3, H, W) in [0, 1], rotated so the closing direction is horizontal; with
  ``image_dtype="uint8"`` the same pixels as uint8 (3, H, W), for a model that normalises on its
  device (4× fewer bytes through the worker queues);
- ``cls`` int64 (H, W) class codes and ``weight`` float32 (H, W) loss weights (:mod:`mgdata.episode.labels`);
  with ``targets="compact"`` cls is uint8 and weight absent, for :func:`expand` on the device;
- ``label`` int64; ``centre`` int64 (2,) = (u', v') and ``residual`` float64 (closing direction,
  radians) after the alignment; ``clipped`` int64 segment pixels lost at the border;
- ``angle`` float64: the grasp angle before the alignment; provenance ``index`` (int64: the item's
  index — j of the augmented set for ``"all"`` and augmented shards, the episode's index in the
  dataset otherwise), ``episode_id``, ``flip`` (bool), ``degrees`` (float64).

The label maps use ``LabelConfig()``, whose default ``align="bin"`` keeps an augmentation's
±5° as a residual tilt against the horizontal segment (the official release).

``batch_size`` makes the dataset yield whole batches (use ``DataLoader(ds, batch_size=None)``):
one allocation per field, filled in place, in shared memory inside a worker (no copy on the way
to the main process), small fields packed (:class:`Packed`). This is the fast path: the bytes a
worker hands over cost more than their computing here (measured: a 1.2 MB float32/int64/float32
sample crosses at ~1,000–1,200 samples/s with no work at all), so ``image_dtype="uint8"`` with
``targets="compact"`` (cls uint8, no weight: 200 KB a sample) and :func:`expand` on the training
device is the layout for speed.

``balanced=True`` makes every batch half positives, half negatives (8 + 8 at ``batch_size=16``,
as the authors): within each window the minority class is cycled in fresh random orders until
the majority is used up, so every item still comes at least once an epoch; a window with no item
of one class is dropped with a warning.

Threads: a worker forked from a process whose cv2 thread pool has run works single-threaded
(cv2's pool does not survive a fork, and ``cv2.setNumThreads`` in such a child hangs, so this
module never calls it); a worker forked before any cv2 call starts a pool of its own. For a
predictable one thread per worker, call ``cv2.setNumThreads(1)`` in the main process before the
first cv2 call (as ``tools/bench_loader.py`` does).

What the trainer takes from the shards is :func:`open_training_data`: ``train`` batches of the
training objects (uint8 images, optionally augmented and balanced), ``val`` the held-out
objects' label maps, unaugmented, in order (split by :func:`mgdata.datasets.splits.split_by_object`: no
validation sample shares an object with a training sample), ``predict_samples`` held-out
positives as unrotated training samples for the 16-rotation check, and ``info`` for the
checkpoint. Validation reads episode shards: the given ones, or for augmented shards the source
shards their attributes name (where those are gone: all variants of the held-out objects,
warned). ``image_size`` larger than the shards' pads every image (table grey; background class
and weight) to that square, centred, as the official release pads its 200² crop to 288²;
smaller is refused (cropping would cut grasps away).
"""

from mgdata.datasets.sampler import AUGMENT_MODES

from mgmodel.loader.batches import Packed, expand, labeled_batch, labeled_item
from mgmodel.loader.dataset import BUFFER_BLOCKS, GraspDataset
from mgmodel.loader.frame import crop_batch, pad_image, pad_sample
from mgmodel.loader.training import COLLECTION_FILE, TrainingData, open_training_data, resolve_shards

__all__ = ["AUGMENT_MODES", "BUFFER_BLOCKS", "COLLECTION_FILE", "GraspDataset", "Packed", "TrainingData", "crop_batch",
           "expand", "labeled_batch", "labeled_item", "open_training_data", "pad_image", "pad_sample", "resolve_shards"]
