"""``metagrasp <verb>``: one command, verbs owned by each package.

Each package exposes ``register(subparsers)`` in its ``cli`` module; handlers import their heavy
dependencies lazily, so ``metagrasp validate`` never loads torch or sapien.
"""

from __future__ import annotations

import argparse
import importlib
import sys

PACKAGES = ("mgdata.cli", "mgrobot.cli", "mgmodel.cli", "metagrasp.demo")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="metagrasp", description="Data-efficient grasp learning toolkit (MetaGrasp).")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    sub.required = True
    for name in PACKAGES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from mgdata.errors import DataError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except DataError as e:
        print(f"metagrasp {args.verb}: error: {e}", file=sys.stderr)
        return 2
    except (FileNotFoundError, IsADirectoryError, PermissionError) as e:
        print(f"metagrasp {args.verb}: error: {e.strerror}: {e.filename}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"metagrasp {args.verb}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
