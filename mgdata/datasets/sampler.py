"""Which items an epoch holds and in what order, as index math over numpy arrays (no I/O, no torch).

A random single-sample read of a sharded array costs 0.9–2 ms, a contiguous block ≈ 0.5 ms per
sample (docs/DESIGN.md §4), so a loader never indexes at random: it shuffles the order of the
blocks, deals them to its workers round-robin (every item once an epoch, no block read twice),
reads a window of blocks at a time and shuffles the items of that window, optionally into
balanced batches. ``mgmodel.loader.GraspDataset`` runs these functions; the seeds are its own.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np

__all__ = ["AUGMENT_MODES", "block_items", "block_ranges", "choose_variants", "cycle", "deal", "epoch_key",
           "shuffled", "window_order", "windows"]

#: The items of episode shards: one per sample, one random variant per sample and epoch, every variant.
AUGMENT_MODES = (False, "random", "all")


def block_ranges(sizes: Sequence[int], block_sizes: Sequence[int]) -> list[tuple[int, int, int]]:
    """(shard, start, stop) of every block of shards holding ``sizes`` samples in blocks of ``block_sizes``."""
    return [(k, a, min(a + step, int(n))) for k, (n, step) in enumerate(zip(sizes, block_sizes))
            for a in range(0, int(n), step)]


def block_items(start: int, stop: int, keep: np.ndarray, source: np.ndarray | None = None,
                variant: np.ndarray | None = None,
                choice: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(item index, position in the block, variant or −1) of the items of samples [start, stop).

    With ``source``/``variant`` (per augmented item, its sample, sorted, and its variant) the items
    are the augmented ones of the kept samples; otherwise one per kept sample, whose variant is
    ``choice[sample]`` when a choice is given.
    """
    if source is not None:
        j0, j1 = np.searchsorted(source, [start, stop])
        j = np.arange(j0, j1)
        src = source[j0:j1]
        m = keep[src]
        return j[m], src[m] - start, variant[j[m]]
    i = start + np.flatnonzero(keep[start:stop])
    var = choice[i] if choice is not None else np.full(len(i), -1, np.int64)
    return i, i - start, var


def choose_variants(inside: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per sample (row of ``inside``, bool samples × variants), one variant drawn uniformly among
    those that keep its grasp in the image."""
    pick = (rng.random(len(inside)) * inside.sum(1)).astype(np.int64)
    return np.argmax(np.cumsum(inside, 1) > pick[:, None], axis=1)


def epoch_key(epoch: int | None, iteration: int, iterator_seed: int | None = None) -> list[int]:
    """The key of one epoch's order, the same in every worker of one DataLoader iterator.

    ``epoch``: the one set by the caller, or None; ``iteration``: how many epochs this copy of the
    dataset has run before; ``iterator_seed``: in a worker, the iterator's base seed (None in the
    main process), which stands in for an epoch that was not set.
    """
    if iterator_seed is None:
        return [epoch if epoch is not None else iteration]
    return [epoch if epoch is not None else iterator_seed, iteration]


def shuffled(n: int, rng: np.random.Generator, shuffle: bool = True) -> np.ndarray:
    """A random permutation of range(n), or range(n) itself without ``shuffle``."""
    return rng.permutation(n) if shuffle else np.arange(n)


def deal(order: np.ndarray, worker: int, workers: int) -> np.ndarray:
    """Round-robin: the entries of ``order`` that go to ``worker`` of ``workers``."""
    return order[worker::workers]


def windows(items: Sequence, size: int) -> Iterator[Sequence]:
    """Consecutive runs of ``size`` items (the last one shorter)."""
    for w0 in range(0, len(items), size):
        yield items[w0:w0 + size]


def cycle(items: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``items`` then fresh random orders of them, to length ``n``."""
    reps = [items] + [rng.permutation(items) for _ in range(-(-n // len(items)) - 1)]
    return np.concatenate(reps)[:n]


def window_order(labels: np.ndarray, rng: np.random.Generator, shuffle: bool = True,
                 half: int | None = None) -> np.ndarray:
    """The order of a window's items (``labels`` 1 positive, 0 negative): shuffled, or with ``half``
    batches of ``half`` positives then ``half`` negatives, the minority cycled (:func:`cycle`) until
    the majority is used up. Empty when balancing a window that lacks one class."""
    order = shuffled(len(labels), rng, shuffle)
    if half is None:
        return order
    pos, neg = order[labels[order] == 1], order[labels[order] == 0]
    if not len(pos) or not len(neg):
        return order[:0]
    n_batches = -(-max(len(pos), len(neg)) // half)
    pos, neg = (cycle(x, n_batches * half, rng) for x in (pos, neg))
    return np.concatenate([pos.reshape(n_batches, half), neg.reshape(n_batches, half)], axis=1).reshape(-1)
