"""``convert --to`` takes its formats from the registry: a registered format is a choice, a
read-only one is refused in one line naming those that write."""

from __future__ import annotations

from pathlib import Path

import pytest

from helpers import main_code
from mgdata.formats import Format, formats, register_format

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "v1_0" / "episodes.zarr"


@pytest.fixture
def readonly_toy(monkeypatch):
    """A read-only toy format, registered for one test: the registry is a copy for its duration, so
    the tests after it (in this process) see the formats as they were."""
    before = [f.name for f in formats()]
    monkeypatch.setattr("mgdata.formats.registry._FORMATS", {f.name: f for f in formats()})
    yield register_format(Format(name="readonly-toy", sniff=lambda path: False))
    monkeypatch.undo()
    assert [f.name for f in formats()] == before


def test_to_names_any_registered_format_and_refuses_one_that_cannot_write(readonly_toy, tmp_path, capsys):
    assert main_code(["convert", str(FIXTURE), str(tmp_path / "out"), "--to", readonly_toy.name]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "readonly-toy format is read only; write one of zarr, mcap" in err
    assert main_code(["convert", str(FIXTURE), str(tmp_path / "out"), "--to", "hdf5"]) == 2
    assert "unknown format 'hdf5'; known: zarr, mcap" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_the_toy_format_is_gone_after_its_test():
    assert "readonly-toy" not in [f.name for f in formats()]
