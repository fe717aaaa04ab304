"""mgdata.options: a config dataclass's fields declare its flags, bounds and help once."""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass

import pytest

from mgdata.errors import DataError
from mgdata.options import (IMAGE_SIZE, IMAGE_SIZES, add_options, fallbacks, given, option, problems, read_config,
                            write_config)


@dataclass(frozen=True)
class Toy:
    image_size: int = option(IMAGE_SIZE, help="square image side", metavar="PX", low=IMAGE_SIZES[0],
                             high=IMAGE_SIZES[1], units="px")
    crop: int | None = option(help="window side", low=32, high=2048, off=0, fallback=0)
    rest: str = option("random", help="how objects lie", choices=("random", "broadest"))
    clip: bool | None = option(help="no clip", flag="--no-clip", action="store_false", fallback=True)
    textures: tuple[str, ...] = option(("checker", "wood"), help="textures", nargs="+", choices=("checker", "wood"))
    flip: bool | None = option(help="flip the images", action="both", fallback=False)
    out: str = ""


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="toy")
    add_options(p, Toy)
    return p


def test_the_parser_help_and_checks_come_from_the_declaration():
    text = parser().format_help()
    assert "--image-size PX" in text and "(default 224 px)" in text and "(default random)" in text
    assert "--no-clip" in text and "--out" not in text and "--flip, --no-flip" in text and "(default --no-flip)" in text
    assert given(parser().parse_args(["--flip"]), Toy) == {"flip": True}
    args = parser().parse_args(["--image-size", "5000", "--no-clip", "--textures", "wood"])
    values = given(args, Toy)
    assert values == {"image_size": 5000, "clip": False, "textures": ("wood",)}
    assert problems(Toy(**values)) == [("image_size", "5000 is outside 16..2048")]
    assert problems(Toy(crop=0)) == [] and problems(Toy(crop=8)) == [("crop", "8 is outside 32..2048 (or 0: off)")]
    assert problems(Toy(rest="up"))[0][0] == "rest"
    assert fallbacks(Toy)["crop"] == 0 and fallbacks(Toy)["clip"] is True
    with pytest.raises(SystemExit):
        parser().parse_args(["--image-size", "big"])


def test_a_config_file_round_trips_and_unknown_keys_are_named(tmp_path):
    path = write_config(tmp_path / "config.json", {"image_size": 96, "textures": ("wood",), "out": "x"})
    assert json.loads(path.read_text())["textures"] == ["wood"]
    assert Toy(**read_config(path, Toy)) == Toy(image_size=96, textures=("wood",), out="x")
    (tmp_path / "bad.json").write_text(json.dumps({"image_size": 96, "colour": 1, "zoom": 2}))
    with pytest.raises(DataError, match="unknown keys colour, zoom$"):
        read_config(tmp_path / "bad.json", Toy)
    (tmp_path / "nested.json").write_text(json.dumps({"schema": "x", "config": {"rest": "broadest"}}))
    assert read_config(tmp_path / "nested.json", Toy, nested="config") == {"rest": "broadest"}
    with pytest.raises(DataError, match="no such file"):
        read_config(tmp_path / "missing.json", Toy)
