"""The verbs mgdata owns: validate, inspect, convert, migrate, augment."""

from __future__ import annotations

import argparse
import json
import sys

from mgdata.cliargs import at_least, one_line_errors

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("validate", help="check MCAP files / Zarr shards against the schemas",
                       description="Check every episode of MCAP files or Zarr shards: schema name and version, "
                                   "array shapes, counts, bad rows. Exit code 0 only when all is valid.")
    p.add_argument("paths", nargs="+", metavar="PATH", help="MCAP file or Zarr shard (path or fsspec URL)")
    p.set_defaults(func=_validate)
    one_line_errors(p)

    p = sub.add_parser("inspect", help="dataset statistics and a contact sheet",
                       description="Totals, positives/negatives, per object, image sizes; --grid writes a contact "
                                   "sheet of random samples with the grasp drawn (green success, red failure).")
    p.add_argument("paths", nargs="+", metavar="PATH", help="MCAP file(s) or Zarr shard(s)")
    p.add_argument("--grid", metavar="OUT.png", help="write a contact sheet of samples to this PNG")
    p.add_argument("-n", "--samples", type=at_least(1), default=64, help="samples on the contact sheet (default 64)")
    p.add_argument("--seed", type=int, default=0, help="which random samples go on the sheet")
    p.add_argument("--json", action="store_true", help="print the statistics as JSON")
    p.set_defaults(func=_inspect)
    one_line_errors(p)

    p = sub.add_parser("convert", help="MCAP ↔ Zarr, or several inputs into one",
                       description="Copy every episode of the inputs into one new output. The output kind comes "
                                   "from --to or its name (.mcap → MCAP, anything else → Zarr shard).")
    p.add_argument("paths", nargs="+", metavar="SRC... DST", help="inputs then the new output")
    p.add_argument("--to", choices=("mcap", "zarr"), help="output format (default: from DST's name)")
    p.set_defaults(func=_convert)
    one_line_errors(p)

    p = sub.add_parser("migrate", help="bring an older file to the current schema version",
                       description="Upgrade an MCAP file or Zarr shard written with an older schema version, "
                                   "hop by hop. In place unless --out is given; a newer major version is refused.")
    p.add_argument("path", metavar="PATH")
    p.add_argument("--out", metavar="NEW", help="write the migrated copy here and leave PATH as it is")
    p.add_argument("--dry-run", action="store_true", help="only print the hops that would run")
    p.set_defaults(func=_migrate)
    one_line_errors(p)

    p = sub.add_parser("augment", help="write the 22 augmented variants of every sample into a new Zarr shard",
                       description="Materialize the augmented training set: every trainable sample of the episode "
                                   "shards under the 22 variants (vertical flip × −5…+5°), with provenance, into a "
                                   "new local shard of kind 'augmented'. Written into DST.partial and renamed when "
                                   "complete; untrainable episodes and variants that would move the grasp out of "
                                   "the image are counted and listed in the shard's attributes, never written.")
    p.add_argument("paths", nargs="+", metavar="SRC... DST", help="episode shards (paths or URLs) then the new output")
    p.add_argument("--block", type=at_least(1), default=64, help="samples per shard file (default 64)")
    p.add_argument("--workers", type=at_least(1), help="worker processes (default: one per core)")
    p.add_argument("--codec", choices=("lz4", "zstd"), default="lz4",
                   help="image compressor (default lz4: fastest to read; zstd: smaller, slower)")
    p.set_defaults(func=_augment)


def _validate(args) -> int:
    from mgdata.validate import validate_path

    bad = 0
    for path in args.paths:
        report = validate_path(path)
        print(report.line())
        bad += not report.ok
    return 1 if bad else 0


def _inspect(args) -> int:
    import numpy as np
    from tqdm import tqdm

    from mgdata.formats import iter_episodes
    from mgdata.inspect import Stats, contact_sheet, write_png

    stats, keep = Stats(), []
    rng = np.random.default_rng(args.seed)
    for ep in tqdm(iter_episodes(args.paths), desc="reading", unit="ep", disable=None, leave=False):
        stats.add(ep)
        if args.grid:  # reservoir sampling: a uniform sample without holding every episode
            if len(keep) < args.samples:
                keep.append(ep)
            else:
                j = int(rng.integers(stats.episodes))
                if j < args.samples:
                    keep[j] = ep
    print(json.dumps(stats.as_dict(), indent=2) if args.json else stats.report())
    if args.grid:
        keep.sort(key=lambda e: e.episode_id)
        write_png(args.grid, contact_sheet(keep))
        print(f"contact sheet of {len(keep)} samples: {args.grid}", file=sys.stderr)
    return 0


def _convert(args) -> int:
    from tqdm import tqdm

    from mgdata.errors import DataError
    from mgdata.formats import iter_episodes, kind, write_episodes

    if len(args.paths) < 2:
        raise DataError("convert needs at least one SRC and one DST")
    *sources, dest = args.paths
    for s in sources:
        kind(s)
    episodes = tqdm(iter_episodes(sources), desc="converting", unit="ep", disable=None)
    n = write_episodes(dest, episodes, out_kind=args.to)
    print(f"wrote {n} episodes to {dest}")
    return 0


def _migrate(args) -> int:
    from mgdata.migrate import migrate_path

    for line in migrate_path(args.path, out=args.out, dry_run=args.dry_run):
        print(line)
    return 0


def _augment(args) -> int:
    import time

    from mgdata.augment import materialize
    from mgdata.errors import DataError

    if len(args.paths) < 2:
        raise DataError("augment needs at least one SRC and one DST")
    *sources, dest = args.paths
    t0 = time.perf_counter()
    shard = materialize(sources, dest, block=args.block, workers=args.workers, codec=args.codec)
    seconds = time.perf_counter() - t0
    attrs, (stored, raw) = shard.attrs, shard.nbytes()
    print(f"wrote {len(shard)} samples ({attrs['source_samples']} sources × {len(attrs['variants'])} variants) to "
          f"{dest} in {seconds:.1f} s: {stored / 2**20:.1f} MiB, {raw / max(stored, 1):.1f}× compression; "
          f"left out: {attrs['untrainable']} untrainable episodes, {len(attrs['skipped_outside'])} variants whose "
          f"grasp would leave the image")
    return 0
