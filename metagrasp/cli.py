"""``metagrasp <verb>``: one command, verbs owned by each package.

Each package exposes ``register(subparsers)`` in its ``cli`` module; handlers import their heavy
dependencies lazily, so ``metagrasp validate`` never loads torch or sapien.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import sys
import warnings

PACKAGES = ("mgdata.cli", "mgdata.export.cli", "mgrobot.cli", "mgmodel.cli", "metagrasp.demo", "metagrasp.recipe")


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


_OS_FIXES = {
    errno.ENOSPC: "no space left on the device; free some and run again (nothing half-written was kept)",
    errno.EDQUOT: "disk quota exceeded; free some and run again (nothing half-written was kept)",
    errno.EROFS: "read-only file system; choose an output on a writable one",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
}


def os_error_line(e: OSError) -> str:
    """One line for an OS failure: the path, what happened and, where known, the fix."""
    what = _OS_FIXES.get(e.errno, e.strerror or type(e).__name__)
    where = e.filename if e.filename is not None else ""
    return f"{where}: {what}" if where else what


def _foreign_error(e: Exception) -> str | None:
    """A library's error that means bad input or a full disk rather than a bug in this code (cv2, torch files)."""
    module = type(e).__module__ or ""
    text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    if module.startswith("cv2"):
        return f"image codec: {text[:200]}"
    if isinstance(e, RuntimeError) and ("unexpected pos" in text or "No space left" in text):
        return f"writing failed, the disk is probably full ({text[:120]}); free some and run again"
    return None


def main(argv: list[str] | None = None) -> int:
    from mgdata.errors import DataError

    # zarr runs its reads on an asyncio loop; after a read error its pending tasks and never-started coroutines
    # are collected at exit, and asyncio logs "Task was destroyed but it is pending!" or Python warns "coroutine
    # ... was never awaited": extra lines under the one error line, about zarr's internals, not the user's data.
    logging.getLogger("asyncio").setLevel(logging.CRITICAL)
    warnings.filterwarnings("ignore", message=r"coroutine .* was never awaited", category=RuntimeWarning)
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except DataError as e:
        print(f"metagrasp {args.verb}: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # the reader of our output went away (`metagrasp inspect ... | head`): stop quietly, as Unix tools do
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except OSError as e:
        print(f"metagrasp {args.verb}: error: {os_error_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"metagrasp {args.verb}: interrupted{getattr(args, 'interrupted_hint', '')}", file=sys.stderr)
        return 130
    except Exception as e:
        line = _foreign_error(e)
        if line is None:
            raise
        print(f"metagrasp {args.verb}: error: {line}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
