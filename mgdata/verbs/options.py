"""The options of mgdata's verbs, declared once (:func:`mgdata.options.option`): each dataclass is
what one verb's flags mean beside its inputs and outputs (which stay plain arguments), so its
parser, the defaults its ``--help`` shows and its bounds come from one place. Stdlib only, as
``metagrasp --help`` builds these parsers."""

from __future__ import annotations

from dataclasses import dataclass

from mgdata.options import check, option

__all__ = ["CODECS", "AugmentOptions", "ConvertOptions", "InspectOptions", "MigrateOptions"]

#: The image compressors an augmented shard is written with.
CODECS = ("lz4", "zstd")


@dataclass(frozen=True)
class InspectOptions:
    """What ``inspect`` prints and which samples go on its ``--grid`` sheet."""

    samples: int = option(64, alias="-n", metavar="N", low=1, help="samples on the contact sheet")
    seed: int = option(0, metavar="S", low=0, help="which random samples go on the sheet")
    json: bool = option(False, action="store_true", help="print the statistics as JSON")

    def __post_init__(self):
        check(self)


@dataclass(frozen=True)
class ConvertOptions:
    """How ``convert`` writes its one output."""

    to: str | None = option(metavar="FORMAT",
                            help="output format: any registered format that writes, by name (built in: zarr, mcap; "
                                 "default: from DST's name)")
    renumber: bool = option(False, action="store_true",
                            help="inputs whose episode ids repeat an earlier input's get their ids shifted past them "
                                 "(the offsets are recorded in DST); without it such a merge is refused")


@dataclass(frozen=True)
class MigrateOptions:
    """Whether ``migrate`` runs its hops or only lists them."""

    dry_run: bool = option(False, action="store_true", help="only print the hops that would run")


@dataclass(frozen=True)
class AugmentOptions:
    """How ``augment`` lays out and compresses the augmented shard (its contents do not depend on them)."""

    block: int = option(64, metavar="N", low=1, help="samples per shard file")
    workers: int | None = option(metavar="N", low=1, default_text="one per core", help="worker processes")
    codec: str = option("lz4", choices=CODECS,
                        help="image compressor: lz4 is the fastest to read, zstd smaller and slower")

    def __post_init__(self):
        check(self)
