"""``convert --to`` takes its formats from the registry: a registered format is a choice, a
read-only one is refused in one line naming those that write."""

from __future__ import annotations

from pathlib import Path

from helpers import main_code
from mgdata.formats import Format, register_format

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "v1_0" / "episodes.zarr"


def test_to_names_any_registered_format_and_refuses_one_that_cannot_write(tmp_path, capsys):
    register_format(Format(name="readonly-toy", sniff=lambda path: False))
    assert main_code(["convert", str(FIXTURE), str(tmp_path / "out"), "--to", "readonly-toy"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "readonly-toy format is read only; write one of zarr, mcap" in err
    assert main_code(["convert", str(FIXTURE), str(tmp_path / "out"), "--to", "hdf5"]) == 2
    assert "unknown format 'hdf5'; known: zarr, mcap" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
