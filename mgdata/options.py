"""A verb's options declared once, on its config dataclass, and everything else made from that.

Each option is a dataclass field made by :func:`option`: its flag, help, default, bounds, units,
choices and metavar sit in the field's metadata, so the dataclass, its checks, its argparse parser
and its ``--help`` cannot drift apart. :func:`add_options` writes the parser (every flag defaults to
None, so a handler can tell a given flag from a left-out one, see :func:`given`), :func:`problems`
checks bounds and choices in one place with one message style (``--image-size: 5000 is outside
16..2048``), and :func:`read_config` / :func:`write_config` carry a resolved config through a JSON
file (``--config FILE``; a run writes its own beside its results). Plain argparse underneath:
``metagrasp --help`` imports nothing more than the stdlib for it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
from collections.abc import Iterable, Mapping
from pathlib import Path

from mgdata.files.atomic import write_json
from mgdata.errors import DataError

__all__ = ["CONFIG_FILE", "IMAGE_SIZE", "IMAGE_SIZES", "add_config_flag", "add_options", "check", "declared",
           "fallbacks", "flag_of", "from_args", "given", "option", "problems", "read_config", "resolve_into",
           "write_config"]

#: The square image side every verb collects, evaluates and trains at unless told, and the sides it accepts.
IMAGE_SIZE = 224
IMAGE_SIZES = (16, 2048)
#: The file a training run or an evaluation writes its resolved options to, in its output folder.
CONFIG_FILE = "config.json"

_KEY = "metagrasp.option"


def option(default=None, *, help: str, flag: str | None = None, metavar: str | None = None,
           choices: Iterable | None = None, low: float | None = None, high: float | None = None,
           off: float | None = None, units: str = "", fallback=dataclasses.MISSING, default_text: str | None = None,
           nargs: str | None = None, action: str | None = None, const=None, cli: bool = True,
           alias: str | None = None):
    """A config field that is also a command-line option.

    ``choices``: the allowed values, or a function returning them (a registry that grows after the
    class is defined); ``low``/``high`` bound a number (inclusive; ``off``, e.g. 0, is allowed
    outside them and means "none"); ``fallback`` is the value a field whose default is None resolves to (a field that
    defers to a stored run first, as train's do); ``default_text`` says the default where it is no
    plain value ("the shards' size"); ``action`` ``store_true``/``store_false`` makes a switch
    (``flag`` then names it, e.g. ``--no-confirm``), ``both`` a pair (``--clip``/``--no-clip``);
    ``cli=False`` keeps a field out of the parser; ``alias`` is a second, short flag (``-n``)."""
    if choices is not None and not callable(choices):
        choices = tuple(choices)
    meta = {"help": help, "flag": flag, "metavar": metavar, "choices": choices,
            "low": low, "high": high, "off": off, "units": units, "fallback": fallback,
            "default_text": default_text, "nargs": nargs, "action": action, "const": const, "cli": cli, "alias": alias}
    if isinstance(default, (list, dict, set)):
        raise TypeError("option: give a tuple, not a mutable default")
    return dataclasses.field(default=default, metadata={_KEY: meta})


def declared(cls) -> list[dataclasses.Field]:
    """The fields of dataclass ``cls`` made by :func:`option`, in order."""
    return [f for f in dataclasses.fields(cls) if _KEY in f.metadata]


def _meta(f: dataclasses.Field) -> dict:
    return f.metadata[_KEY]


def flag_of(f: dataclasses.Field | str) -> str:
    """The flag of field ``f`` (``image_size`` → ``--image-size``; a switch's own name, e.g. ``--no-clip``)."""
    if isinstance(f, str):
        return "--" + f.replace("_", "-")
    return _meta(f)["flag"] or "--" + f.name.replace("_", "-")


def fallbacks(cls) -> dict:
    """Each declared field's resolved default: its ``fallback`` where it has one, else its default."""
    return {f.name: _default(f) for f in declared(cls)}


def _default(f: dataclasses.Field):
    fallback = _meta(f)["fallback"]
    return f.default if fallback is dataclasses.MISSING else fallback


def _choices(meta: dict) -> tuple | None:
    choices = meta["choices"]
    return tuple(choices()) if callable(choices) else choices


def _show(value) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, (tuple, list)):
        return " ".join(map(str, value))
    return str(value)


def _help(f: dataclasses.Field) -> str:
    meta = _meta(f)
    text = meta["help"]
    if meta["action"] in ("store_true", "store_false"):
        return text
    default = meta["default_text"] or _show(_default(f))
    if meta["action"] == "both" and not meta["default_text"]:
        default = flag_of(f) if _default(f) else "--no-" + flag_of(f)[2:]
    if default == "" or default == "None":
        return text
    units = f" {meta['units']}" if meta["units"] and not meta["default_text"] else ""
    return f"{text} (default {default}{units})".replace("%", "%%")


def _scalar(f: dataclasses.Field):
    """The Python type argparse converts a value of ``f`` to (bounds are checked by :func:`problems`)."""
    fallback = _default(f)
    kind = type(fallback) if fallback is not None else str
    text = str(f.type)
    for name, t in (("bool", bool), ("float", float), ("int", int), ("str", str)):
        if text.startswith(name) or f"[{name}" in text or f"| {name}" in text:
            kind = t
            break
    if kind is bool:
        raise TypeError(f"option {f.name}: a bool option is a switch; give action='store_true' or 'store_false'")
    return _number(kind) if kind in (int, float) else kind


def _number(kind):
    word = "a whole number" if kind is int else "a number"

    def parse(text: str):
        try:
            return kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {word}") from None
    parse.__name__ = kind.__name__
    return parse


def add_options(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls, *, only: Iterable[str] | None = None,
                skip: Iterable[str] = (), required: Iterable[str] = ()) -> None:
    """One argparse argument per declared field of ``cls`` (in declaration order, or ``only``'s),
    each defaulting to None so that a left-out flag is told from a given one."""
    fields = {f.name: f for f in declared(cls) if _meta(f)["cli"]}
    names = list(only) if only is not None else list(fields)
    skip, required = set(skip), set(required)
    for name in names:
        if name in skip:
            continue
        f = fields[name]
        meta = _meta(f)
        kw = {"dest": f.name, "help": _help(f), "default": None}
        if name in required:
            kw["required"] = True
        if meta["action"] in ("store_true", "store_false"):
            kw.update(action="store_const", const=meta["action"] == "store_true")
        elif meta["action"] == "both":
            kw["action"] = argparse.BooleanOptionalAction
        else:
            if meta["action"]:
                kw["action"] = meta["action"]
            if meta["const"] is not None:
                kw["const"] = meta["const"]
            if meta["nargs"]:
                kw["nargs"] = meta["nargs"]
            if meta["choices"] is not None:
                kw["choices"] = _choices(meta)
                kw["type"] = str
            else:
                kw["type"] = _scalar(f)
            if meta["metavar"]:
                kw["metavar"] = meta["metavar"]
        parser.add_argument(*filter(None, (meta["alias"], flag_of(f))), **kw)


def given(args: argparse.Namespace, cls, skip: Iterable[str] = ()) -> dict:
    """The declared fields of ``cls`` that the command line gave (not None), as the config's values
    (a list given for a tuple field becomes a tuple)."""
    out = {}
    for f in declared(cls):
        value = getattr(args, f.name, None)
        if value is not None and f.name not in skip:
            out[f.name] = tuple(value) if isinstance(value, list) else value
    return out


def problems(config) -> list[tuple[str, str]]:
    """``(field, problem)`` for each declared field of ``config`` outside its bounds or choices; None
    (not yet resolved) passes. The one place bounds are checked, so every verb words them alike."""
    out = []
    for f in declared(config):
        meta, value = _meta(f), getattr(config, f.name)
        if value is None:
            continue
        values = value if isinstance(value, tuple) else (value,)
        choices = _choices(meta)
        if choices is not None:
            bad = [v for v in values if v not in choices]
            if bad:
                out.append((f.name, f"{_show(bad)!r} is not one of {', '.join(map(str, choices))}"))
            continue
        low, high, off = meta["low"], meta["high"], meta["off"]
        if low is None and high is None:
            continue
        for v in values:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                out.append((f.name, f"{v!r} is not a number"))
            elif off is not None and v == off:
                continue
            elif (low is not None and not v >= low) or (high is not None and not v <= high) or \
                    (isinstance(v, float) and not math.isfinite(v)):
                out.append((f.name, _outside(v, low, high, off)))
    return out


def check(config) -> None:
    """Refuse ``config``'s first field of the wrong kind (a file may hold any JSON) or outside its
    bounds or choices, in one line that names its flag."""
    flags = {f.name: flag_of(f) for f in declared(config)}
    for f in declared(config):
        value, kind = getattr(config, f.name), str(f.type)
        if value is None:
            continue
        if kind.startswith("bool") and not isinstance(value, bool):
            raise DataError(f"{flags[f.name]}: {value!r} is not true or false")
        if kind.startswith("int") and (isinstance(value, bool) or not isinstance(value, int)):
            raise DataError(f"{flags[f.name]}: {value!r} is not a whole number")
    for name, problem in problems(config):
        raise DataError(f"{flags[name]}: {problem}")


def _outside(value, low, high, off) -> str:
    n = _number_text
    if low is not None and high is not None:
        text = f"{n(value)} is outside {n(low)}..{n(high)}"
    else:
        text = f"must be {f'≥ {n(low)}' if low is not None else f'≤ {n(high)}'}, got {n(value)}"
    return text + (f" (or {n(off)}: off)" if off is not None else "")


def _number_text(value) -> str:
    """A bound or value as the user would write it: 1000000000, 0.5 (not 1e+09, 0.500000)."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    return f"{value:g}" if isinstance(value, float) else str(value)


def add_config_flag(parser: argparse.ArgumentParser, what: str) -> None:
    """``--config FILE``: a JSON config ``what`` wrote (or any subset of its keys); given flags win."""
    parser.add_argument("--config", metavar="FILE.json",
                        help=f"take the options from this JSON file ({what}); flags given on the command line "
                             "override it; an unknown key is refused")


def read_config(path: str | os.PathLike, cls, *, nested: str | None = None, ignore: Iterable[str] = (),
                recorded_before: Mapping | None = None) -> dict:
    """The options of ``cls`` (a dataclass, or a tuple of them) in JSON file ``path`` (its ``nested``
    object where the file keeps them there, as collect.json keeps ``config``), refusing keys ``cls``
    lacks in one line.
    ``ignore``: keys a run records that are no option (its output folder); ``recorded_before``:
    the values a ``nested`` record written before a field existed stands for."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"--config {path}: no such file") from None
    except (OSError, ValueError) as e:
        raise DataError(f"--config {path}: unreadable ({type(e).__name__}: {e})") from None
    if nested and isinstance(doc, dict) and isinstance(doc.get(nested), dict):
        doc = {**(recorded_before or {}), **doc[nested]}
    if not isinstance(doc, dict):
        raise DataError(f"--config {path}: not a JSON object of options")
    known = {f.name for c in (cls if isinstance(cls, tuple) else (cls,)) for f in dataclasses.fields(c)}
    unknown = sorted(set(doc) - known - set(ignore))
    if unknown:
        raise DataError(f"--config {path}: unknown keys {', '.join(unknown)}")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in doc.items() if k in known}


def from_args(cls, args: argparse.Namespace, **read: object):
    """``cls`` made from the ``--config`` file ``args`` names (if any; ``read``: :func:`read_config`'s
    keywords) with the flags given on the command line over it."""
    path = getattr(args, "config", None)
    loaded = read_config(path, cls, **read) if path else {}
    return cls(**{**loaded, **given(args, cls)})


def resolve_into(args: argparse.Namespace, cls, **read: object):
    """:func:`from_args`, its values also set on ``args`` (a handler reads them as it read its flags)."""
    config = from_args(cls, args, **read)
    vars(args).update({f.name: getattr(config, f.name) for f in dataclasses.fields(config)})
    return config


def write_config(path: str | os.PathLike, values: Mapping) -> Path:
    """``values`` (a resolved config's fields) as JSON at ``path``, atomically."""
    doc = {k: list(v) if isinstance(v, tuple) else v for k, v in values.items()}
    write_json(Path(path), doc, indent=2)
    return Path(path)
