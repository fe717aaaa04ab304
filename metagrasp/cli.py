"""``metagrasp <verb>``: one command, verbs owned by each package.

Each package exposes ``register(subparsers)`` in its ``cli`` module; handlers import their heavy
dependencies lazily. A verb named on the command line loads only the module that owns it, so
``metagrasp validate`` imports neither mgrobot nor mgmodel (nor torch nor sapien), and runs on the
base install; a verb that needs an extra the install lacks says which one in one line.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import re
import shutil
import sys
import warnings

from mgdata.errors import first_line

VERBS = {  # module -> the verbs its register() adds (tests/test_base_install.py checks the two agree)
    "mgdata.verbs.cli": ("validate", "inspect", "convert", "migrate", "augment"),
    "mgdata.export.cli": ("export",),
    "mgrobot.cli": ("collect", "evaluate", "view", "replay", "objects"),
    "mgmodel.cli": ("train", "predict"),
    "metagrasp.demo": ("demo",),
    "metagrasp.recipe": ("recipe",),
    "metagrasp.reproduce": ("reproduce",),
}
PACKAGES = tuple(VERBS)

# The optional libraries and the extra that installs each; matplotlib serves both the simulator's and
# the trainer's plots, so it is named by the verb's own extra.
_EXTRA_OF_MODULE = {"torch": "train", "sapien": "sim", "trimesh": "sim", "coacd": "sim", "ray": "ray", "s3fs": "s3"}
_EXTRA_OF_VERB = {"collect": "sim", "evaluate": "sim", "replay": "sim", "objects": "sim", "view": "sim",
                  "train": "train", "predict": "train", "demo": "all", "recipe": "all",
                  "reproduce": "all"}


def version() -> str:
    """The installed distribution's version (package metadata), as ``metagrasp --version`` prints it."""
    from importlib.metadata import PackageNotFoundError, version as dist_version

    try:
        return dist_version("metagrasp")
    except PackageNotFoundError:
        return "(not installed)"


def build_parser(verb: str | None = None) -> argparse.ArgumentParser:
    """Every verb, or only the module owning ``verb`` (when it names one), so a verb loads only its own room."""
    parser = argparse.ArgumentParser(prog="metagrasp", description="Data-efficient grasp learning toolkit (MetaGrasp).")
    parser.add_argument("--version", action="version", version=f"metagrasp {version()}")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    sub.required = True
    if verb == "--version":  # argparse prints it and exits before it would ask for a verb
        owners = []
    else:
        owners = [m for m, verbs in VERBS.items() if verb in verbs] or list(VERBS)
    for name in owners:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:
                continue
            raise
        module.register(sub)
    return parser


def missing_extra_line(verb: str, e: ModuleNotFoundError) -> str | None:
    """The one line for an optional library this install lacks: which extra brings it, or None for any other."""
    top = (e.name or "").split(".")[0]
    if top == "matplotlib":
        extra = _EXTRA_OF_VERB.get(verb, "all")
    elif top in _EXTRA_OF_MODULE:
        extra = _EXTRA_OF_MODULE[top]
    else:
        return None
    return f"{verb} needs {top}, which this install lacks: pip install 'metagrasp[{extra}]'"


_OS_FIXES = {
    errno.ENOSPC: "no space left on the device; free some and run again (nothing half-written was kept)",
    errno.EDQUOT: "disk quota exceeded; free some and run again (nothing half-written was kept)",
    errno.EROFS: "read-only file system; choose an output on a writable one",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
}


def os_error_line(e: OSError) -> str:
    """One line for an OS failure: the path, what happened and, where known, the fix."""
    if isinstance(e, shutil.Error) and e.args and isinstance(e.args[0], list) and e.args[0]:
        return _copy_error_line(e.args[0])
    what = _OS_FIXES.get(e.errno, e.strerror or first_line(e))
    where = e.filename if e.filename is not None else ""
    return f"{where}: {what}" if where else what


def _copy_error_line(failures: list) -> str:
    """shutil.copytree's error, which has no errno or strerror (once printed as its class name, "Error"): each
    file it could not copy is a (source, destination, reason) triple, the reason an OSError's text such as
    "[Errno 28] No space left on device: …"."""
    _, dst, why = failures[0]
    code = re.match(r"\[Errno (\d+)\] ([^:]*)", str(why))
    what = _OS_FIXES.get(int(code[1]), code[2]) if code else str(why).splitlines()[0]
    return f"{dst}: {what}"


def _foreign_error(e: Exception) -> str | None:
    """A library's error that means bad input or a full disk rather than a bug in this code (cv2, torch files)."""
    module = type(e).__module__ or ""
    text = first_line(e)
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
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv[0] if argv else None).parse_args(argv)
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
    except ModuleNotFoundError as e:
        line = missing_extra_line(args.verb, e)
        if line is None:
            raise
        print(f"metagrasp {args.verb}: error: {line}", file=sys.stderr)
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
