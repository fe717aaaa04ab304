"""Make a training checkpoint the shipped network (``--checkpoint pretrained``).

    python tools/ship_pretrained.py DIR/metagrasp.pt            # what `metagrasp recipe` exported
    python tools/ship_pretrained.py RUN/best.pt --command "..." --data-seed 0 [--note TEXT]

Writes ``mgmodel/weights/metagrasp.pt`` (package data): weights, model config, data record and
training config, plus the provenance given here and the commit of this checkout. Refuses a file
over 10 MB (what a package should carry).
"""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mgdata import __version__  # noqa: E402
from mgmodel.checkpoint import load_checkpoint  # noqa: E402
from mgmodel.pretrained import current_commit, export_weights, pretrained_path  # noqa: E402

LIMIT = 10 * 1024 * 1024


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="RUN/best.pt or RUN/last.pt")
    p.add_argument("--command", help="the command that produced the checkpoint (default: its own provenance, "
                                     "as `metagrasp recipe` writes it)")
    p.add_argument("--data-seed", type=int, help="the seed of its data collection (default: its provenance's)")
    p.add_argument("--commit", help="the commit that trained it (default: this checkout's)")
    p.add_argument("--note", default="", help="a line for people (what it scored, what it is for)")
    p.add_argument("--dest", default=str(pretrained_path()), help="default: the package's weights file")
    args = p.parse_args(argv)
    own = load_checkpoint(args.checkpoint).get("provenance") or {}
    prov = {**own, "software_version": own.get("software_version", __version__),
            "created": own.get("created", datetime.date.today().isoformat())}
    for key, value in (("command", args.command), ("data_seed", args.data_seed), ("commit", args.commit),
                       ("note", args.note or None)):
        if value is not None:
            prov[key] = value
    prov.setdefault("commit", current_commit())
    dest = export_weights(args.checkpoint, args.dest, prov)
    size = dest.stat().st_size
    if size > LIMIT:
        dest.unlink()
        print(f"ship_pretrained: {size / 2**20:.1f} MB is over the 10 MB a package should carry", file=sys.stderr)
        return 1
    print(f"{dest}: {size / 2**20:.2f} MB, provenance {prov}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
