"""The parsers made from the declared options: informative --help, and a start-up that stays light."""

from __future__ import annotations

import json

from helpers import run_python
from mgdata.zarr import DEFAULT_BLOCK
from mgrobot.options import BLOCK, CollectConfig


def test_building_every_parser_imports_neither_torch_sapien_nor_zarr():
    code = ("import json, sys; from metagrasp.cli import build_parser; build_parser(None); "
            "print(json.dumps([m for m in ('torch', 'sapien', 'zarr') if m in sys.modules]))")
    assert json.loads(run_python("-c", code, check=0).stdout) == []
    assert BLOCK == DEFAULT_BLOCK == CollectConfig().block  # the constant kept out of that import


def test_help_shows_each_default_once_from_the_declaration(capsys):
    from helpers import main_code

    assert main_code(["collect", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "square image side (default 224 px)" in text and text.count("(default 6370, the paper's)") == 1
    assert main_code(["train", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "(default 0.01)" in text and "(default 128 px)" in text and "(default --no-clip)" in text
