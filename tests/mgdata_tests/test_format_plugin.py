"""A format added from outside mgdata (tests/mgdata_tests/jsonl_format.py) is read, written, validated,
inspected and converted by the library and the CLI without any mgdata file knowing it."""

import dataclasses
import json
import os
import subprocess
import sys

import pytest
from jsonl_format import JSONL

from mgdata.errors import DataError, VersionError
from mgdata.formats import Merge, format_of, formats, iter_episodes, register_format, write_episodes
from mgdata.migrate import migrate_path
from mgdata.episode.records import episodes_equal
from mgdata.episode.synthetic import synthetic_episode
from mgdata.verbs.validate import validate_path

from helpers import REPO


def _episodes():
    return [synthetic_episode(i, seed=5, size=32) for i in range(4)]


def test_registered_format_reads_writes_and_validates(tmp_path):
    assert [f.name for f in formats()][:2] == ["zarr", "mcap"] and JSONL in formats()
    src = tmp_path / "log.jsonl"
    assert write_episodes(str(src), _episodes()) == 4  # chosen by the suffix
    assert format_of(str(src)) is JSONL
    assert all(episodes_equal(a, b) for a, b in zip(iter_episodes(str(src)), _episodes(), strict=True))
    positives = sum(e.label for e in _episodes())
    assert validate_path(str(src)).line() == f"ok {src}: jsonl, 4 episodes ({positives} positive, {4 - positives} " \
                                             f"negative)"
    write_episodes(str(tmp_path / "b.zarr"), Merge([str(src)]))  # into a built-in format and back
    assert [e.episode_id for e in iter_episodes(str(tmp_path / "b.zarr"))] == [0, 1, 2, 3]


def test_validate_reports_a_bad_line(tmp_path):
    src = tmp_path / "log.jsonl"
    write_episodes(str(src), _episodes())
    lines = src.read_text().splitlines()
    src.write_text("\n".join([*lines[:2], lines[1]]) + "\n")  # episode 0 twice
    report = validate_path(str(src))
    assert not report.ok and "episode_id 0 appears twice" in report.line()


def test_migrate_upgrades_a_registered_format_through_its_migration(tmp_path):
    src = tmp_path / "log.jsonl"
    write_episodes(str(src), _episodes())
    header, *rows = src.read_text().splitlines()
    old = []
    for line in rows:  # back to v1.3: before the episodes recorded their sensor
        row = json.loads(line)
        row["meta"].pop("sensor")
        old.append(json.dumps({**row, "meta": {**row["meta"], "schema_version": "1.3"}}))
    src.write_text("\n".join([header, *old]) + "\n")
    with pytest.raises(VersionError, match="migrate"):
        list(iter_episodes(str(src)))
    lines = list(migrate_path(str(src)))
    assert any("v1.3 → v1.4" in line for line in lines) and lines[-1].startswith(f"migrated {src}")
    assert [e.episode_id for e in iter_episodes(str(src))] == [0, 1, 2, 3]
    assert "nothing to do" in next(migrate_path(str(src)))


def test_migrate_refuses_a_format_without_a_migration(tmp_path):
    src = tmp_path / "log.jsonl"
    write_episodes(str(src), _episodes())
    register_format(dataclasses.replace(JSONL, migrate=None))
    try:
        with pytest.raises(DataError, match="a jsonl file; migrate upgrades Zarr shards and MCAP logs only"):
            list(migrate_path(str(src)))
    finally:
        register_format(JSONL)


def test_cli_loads_a_format_from_an_entry_point(tmp_path):
    dist = tmp_path / "site" / "jsonl_format-0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: jsonl-format\nVersion: 0\n")
    (dist / "entry_points.txt").write_text("[metagrasp.formats]\njsonl = jsonl_format\n")
    path = os.pathsep.join([str(REPO), str(tmp_path / "site"), os.path.dirname(__file__)])
    src = tmp_path / "log.jsonl"
    write_episodes(str(src), _episodes())

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "metagrasp.cli", *map(str, args)], cwd=REPO, text=True,
                              capture_output=True, timeout=120, env={**os.environ, "PYTHONPATH": path})

    proc = cli("validate", src)
    assert proc.returncode == 0 and proc.stdout.startswith(f"ok {src}: jsonl, 4 episodes"), proc.stdout + proc.stderr
    proc = cli("inspect", src)
    assert proc.returncode == 0 and "4" in proc.stdout, proc.stderr
    proc = cli("convert", src, tmp_path / "c.mcap")
    assert proc.returncode == 0 and "wrote 4 episodes" in proc.stdout, proc.stderr
    assert len(list(iter_episodes(str(tmp_path / "c.mcap")))) == 4
