"""The verbs mgdata owns: validate, inspect, convert, migrate, augment.

One output policy (:func:`mgdata.files.outputs.claim_output`), checked from the arguments before any
work starts: an output that is one of the inputs is always refused, an existing one only
replaced with ``--force``, and every output written through :mod:`mgdata.files.atomic`. Each handler
flushes what it printed itself, so a reader that went away (``… | head``) is noticed inside
the CLI's error boundary and not as a message at interpreter exit.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys

from mgdata.cliargs import one_line_errors
from mgdata.options import add_config_flag, add_options, resolve_into
from mgdata.verbs.options import AugmentOptions, ConvertOptions, InspectOptions, MigrateOptions

__all__ = ["register"]


def _flushed(handler, options=None):
    """``handler`` with its verb's declared ``options`` resolved onto ``args`` (``--config`` under the
    flags given), and what it printed flushed."""
    @functools.wraps(handler)
    def run(args) -> int:
        if options is not None:
            resolve_into(args, options)
        code = handler(args)
        sys.stdout.flush()
        return code
    return run


def _force(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--force", action="store_true", help=f"replace {what} if it exists (an input is never replaced)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("validate", help="check MCAP files / Zarr shards against the schemas",
                       description="Check every episode of MCAP files or Zarr shards: schema name and version, "
                                   "array shapes, counts, bad rows; a checkpoint (.pt) is read against its "
                                   "archive's CRCs. Exit code 0 only when all is valid.")
    p.add_argument("paths", nargs="+", metavar="PATH",
                   help="MCAP file, Zarr shard or collection folder: a path or a URL (s3://bucket/run, file://…)")
    p.set_defaults(func=_flushed(_validate))
    one_line_errors(p)

    p = sub.add_parser("inspect", help="dataset statistics and a contact sheet",
                       description="Totals, positives/negatives, per object, image sizes; --grid writes a contact "
                                   "sheet of random samples with the grasp drawn (green success, red failure).")
    p.add_argument("paths", nargs="+", metavar="PATH",
                   help="MCAP file(s), Zarr shard(s) or collection folder(s): paths or URLs (s3://bucket/run)")
    p.add_argument("--grid", metavar="OUT.png", help="write a contact sheet of samples to this PNG")
    add_options(p, InspectOptions)
    _force(p, "the --grid file")
    p.set_defaults(func=_flushed(_inspect, InspectOptions))
    one_line_errors(p)

    p = sub.add_parser("convert", help="MCAP ↔ Zarr, or several inputs into one",
                       description="Copy every episode of the inputs into one new output. The output kind comes "
                                   "from --to or its name (.mcap → MCAP, anything else → Zarr shard).")
    p.add_argument("paths", nargs="+", metavar="SRC... DST",
                   help="inputs (files or collection folders, paths or s3:// URLs), then DST")
    add_options(p, ConvertOptions)
    _force(p, "DST")
    p.set_defaults(func=_flushed(_convert, ConvertOptions))
    one_line_errors(p)

    p = sub.add_parser("migrate", help="bring an older file to the current schema version",
                       description="Upgrade an MCAP file or Zarr shard written with an older schema version, "
                                   "hop by hop. In place unless --out is given; a newer major version is refused. "
                                   "A truncated MCAP file (a killed collector) is recovered with --out: every "
                                   "complete episode is kept and migrated, PATH is left as it is.")
    p.add_argument("path", metavar="PATH")
    p.add_argument("--out", metavar="NEW", help="write the migrated copy here and leave PATH as it is")
    add_options(p, MigrateOptions)
    _force(p, "--out")
    p.set_defaults(func=_flushed(_migrate, MigrateOptions))
    one_line_errors(p)

    p = sub.add_parser("augment", help="write the 22 augmented variants of every sample into a new Zarr shard",
                       description="Materialize the augmented training set: every trainable sample of the episode "
                                   "shards under the 22 variants (vertical flip × −5…+5°), with provenance, into a "
                                   "new local shard of kind 'augmented'. Written into DST.partial and renamed when "
                                   "complete; untrainable episodes and variants that would move the grasp out of "
                                   "the image are counted and listed in the shard's attributes, never written.")
    p.add_argument("paths", nargs="+", metavar="SRC... DST",
                   help="episode shards (paths or URLs) or collection folders, then the new output")
    add_options(p, AugmentOptions)
    add_config_flag(p, "an object of block, workers, codec")
    p.add_argument("--force", action="store_true",
                   help="replace an existing DST (an input never); the old shard stays until the new one is complete")
    p.set_defaults(func=_flushed(_augment, AugmentOptions))
    one_line_errors(p)


def _validate(args) -> int:
    from pathlib import Path

    from mgdata.files.archive import CHECKPOINT_SUFFIXES, check_archive, is_torch_archive
    from mgdata.datasets.dataset import iter_inputs
    from mgdata.errors import DataError
    from mgdata.verbs.validate import validate_path

    from mgdata.files.remote import StorageError

    bad = 0
    for arg in args.paths:
        if Path(arg).is_file() and (Path(arg).suffix in CHECKPOINT_SUFFIXES or is_torch_archive(arg)):
            try:  # a checkpoint (RUN/best.pt): its bytes against the archive's CRCs, without torch
                print(f"ok {arg}: checkpoint archive, {check_archive(arg)} members, every CRC-32 matches")
            except DataError as e:
                print(f"INVALID {e}")
                bad += 1
            continue
        try:
            inputs = list(iter_inputs([arg], kind="any"))
        except StorageError:  # a bad URL, a missing bucket, a silent endpoint: no finding about the data
            raise
        except DataError as e:  # an incomplete collection is one INVALID line, like a broken file
            print(f"INVALID {e}")
            bad += 1
            continue
        for collection, files in inputs:
            for path in files:
                report = validate_path(path)
                print(report.line())
                bad += not report.ok
            if collection is not None:
                print(collection.line())
                bad += not collection.ok
    return 1 if bad else 0


def _claim(dest: str, inputs, force: bool | None, folder: bool) -> None:
    """The output policy for ``dest``, with the refusal of an existing output worded as it always was
    (``force`` None: the verb has no ``--force``)."""
    from mgdata.errors import DataError
    from mgdata.files.outputs import claim_output, is_url

    local = dest[len("file://"):] if dest.startswith("file://") else dest
    if is_url(local):  # an object store: no folder to make, nothing to rename; never an input, though
        for src in map(str, inputs):
            if dest.rstrip("/") == src.rstrip("/") or dest.startswith(src.rstrip("/") + "/"):
                raise DataError(f"{dest}: is the input {src}; choose another output, the input is never overwritten")
        return
    claim_output(local, [s[len("file://"):] if s.startswith("file://") else s for s in inputs], force=True,
                 folder=folder)
    if os.path.lexists(local) and not force:
        fix = "choose a new output path" if force is None else "pass --force to replace it, or choose a new output path"
        raise DataError(f"{dest}: already exists; {fix}")


def _inspect(args) -> int:
    import numpy as np
    from mgdata.progress import track

    from mgdata.errors import DataError
    from mgdata.formats import format_of, iter_episodes
    from mgdata.verbs.inspect import Stats, contact_sheet
    from mgdata.files.atomic import write_png

    from mgdata.datasets.dataset import iter_inputs

    folders, paths = [], []
    for collection, files in iter_inputs(args.paths, kind="zarr"):
        if collection is not None and collection not in folders:
            folders.append(collection)
        paths += files
    for path in paths:
        format_of(path)
    if args.grid:
        import cv2

        _claim(args.grid, [*args.paths, *paths], args.force, folder=False)
        if not cv2.haveImageWriter(args.grid):
            raise DataError(f"{args.grid}: no image format for this name; end it in .png (or .jpg, .bmp)")
    stats, keep = Stats(), []
    rng = np.random.default_rng(args.seed)
    for c in folders:  # a folder's parts; --json keeps stdout for the statistics alone
        names = ", ".join(os.path.basename(f) for f in c.files("any"))
        print(f"{c.path}: collection of {len(c.shards)} shards and {len(c.parts)} MCAP parts: {names}",
              file=sys.stderr if args.json else sys.stdout)
    for ep in track(iter_episodes(paths), "reading", "episode"):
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
        write_png(args.grid, contact_sheet(keep))  # encoded in memory, renamed into place
        print(f"contact sheet of {len(keep)} samples: {args.grid}", file=sys.stderr)
    return 0


def _convert(args) -> int:
    from mgdata.progress import track

    from mgdata.errors import DataError
    from mgdata.formats import Merge, format_of, formats, get_format, output_format, write_episodes
    from mgdata.files.remote import on_local
    from mgdata.episode.schema import CURRENT, parse_version

    if len(args.paths) < 2:
        raise DataError("convert needs at least one SRC and one DST")
    from mgdata.datasets.dataset import expand_inputs

    *given, dest = args.paths
    sources = expand_inputs(given, kind="zarr")
    out = get_format(args.to) if args.to else output_format(dest)  # the registry names the formats it knows
    if out.write is None:
        writers = ", ".join(f.name for f in formats() if f.write)
        raise DataError(f"--to {args.to}: the {out.name} format is read only; write one of {writers}")
    found = {s: format_of(s) for s in sources}
    _claim(dest, [*given, *sources], args.force, folder=out.folder)
    for s in sources:  # an old file is refused before any is converted, naming the one command that upgrades it
        fmt = found[s]
        if fmt.migrate is None:
            continue
        try:
            versions = on_local(s, fmt.migrate.versions) if fmt.seeks else fmt.migrate.versions(s)
        except DataError:
            continue  # no record to tell the version by: reading it says what is wrong
        for schema, version in versions:
            if parse_version(version) < parse_version(CURRENT[schema]):
                new = f"NEW{fmt.suffix or ''}"
                also = " (it also recovers a truncated file)" if fmt.migrate.cut else ""
                raise DataError(f"{s}: {schema} records are v{version}, older than v{CURRENT[schema]}; run "
                                f"`metagrasp migrate {s} --out {new}` first{also}, then convert {new}")
    meshes = _carried_meshes(sources, found) if out.meshes else None
    merge = Merge(sources, renumber=args.renumber)
    episodes = track(merge, "converting", "episode")
    n = write_episodes(dest, episodes, out_kind=out.name, overwrite=args.force, late_attrs=merge.attrs, meshes=meshes)
    shifted = "".join(f"; {r['source']}: ids +{r['offset']}" for r in merge.renumbered)
    print(f"wrote {n} episodes to {dest}{shifted}")
    return 0


def _carried_meshes(sources: list[str], found: dict) -> dict | None:
    """The meshes an output that carries meshes attaches for ``sources`` (``found``: each one's format):
    every input's, where every input's format carries meshes and the file says it carries its own;
    else none (one line says which input has none), and replays of the output fall back to the
    embedded sets, as for any file without meshes."""
    from mgdata.files.remote import on_local

    meshes: dict = {}
    carriers = [s for s in sources if found[s].meshes]
    for s in sources:
        carried = on_local(s, found[s].meshes) if found[s].meshes else None
        if carried is None or not carried.declared:
            if carriers:
                print(f"note: {s} carries no meshes, so the output carries none", file=sys.stderr)
            return None
        for key, mesh in carried.meshes.items():
            meshes.setdefault(key, mesh)
    return meshes


def _migrate(args) -> int:
    from mgdata.migrate import migrate_path

    if args.out:
        from mgdata.formats import format_of

        format_of(args.path)
        _claim(args.out, [args.path], args.force, folder=os.path.isdir(args.path))
    for line in migrate_path(args.path, out=args.out, dry_run=args.dry_run, overwrite=args.force):
        print(line)
    return 0


def _augment(args) -> int:
    import time

    from mgdata.augment import materialize
    from mgdata.errors import DataError

    if len(args.paths) < 2:
        raise DataError("augment needs at least one SRC and one DST")
    from mgdata.datasets.dataset import expand_inputs

    *given, dest = args.paths
    sources = expand_inputs(given, kind="zarr")
    _claim(dest, [*given, *sources], args.force, folder=True)
    t0 = time.perf_counter()
    shard = materialize(sources, dest, block=args.block, workers=args.workers, codec=args.codec, replace=args.force)
    seconds = time.perf_counter() - t0
    attrs, (stored, raw) = shard.attrs, shard.nbytes()
    print(f"wrote {len(shard)} samples ({attrs['source_samples']} sources × {len(attrs['variants'])} variants) to "
          f"{dest} in {seconds:.1f} s: {stored / 2**20:.1f} MiB, {raw / max(stored, 1):.1f}× compression; "
          f"left out: {attrs['untrainable']} untrainable episodes, {len(attrs['skipped_outside'])} variants whose "
          f"grasp would leave the image")
    return 0
