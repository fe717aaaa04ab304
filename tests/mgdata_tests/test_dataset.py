"""mgdata.datasets.dataset: a collection folder (collect.json beside its shards and parts) as one input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from helpers import write_log, write_shard
from metagrasp.cli import main
from mgdata.datasets.dataset import Collection, expand_inputs, iter_inputs, read_collection
from mgdata.errors import DataError, VersionError
from mgdata.files.lock import LOCK_FILE
from mgdata.episode.synthetic import synthetic_episode

SIZE = 32


def manifest(workers: int = 2, samples: int = 4, sessions: int = 1) -> dict:
    return {"software_version": "0.1.0", "config": {"workers": workers, "samples": samples},
            "sessions": [{"started": "2026-01-01T00:00:00+00:00", "episodes": samples}] * sessions}


def folder(root: Path, doc: dict | str, shards=(0, 1), parts=((0, 0), (1, 0))) -> Path:
    """A hand-made collection: empty stand-ins for the shards and parts (expansion never opens them)."""
    root.mkdir(parents=True)
    (root / "collect.json").write_text(doc if isinstance(doc, str) else json.dumps(doc))
    (root / LOCK_FILE).write_text("null")
    for w in shards:
        (root / f"shard-{w:03d}.zarr").mkdir()
        (root / f"shard-{w:03d}.zarr" / "zarr.json").write_text("{}")
    for w, k in parts:
        (root / f"shard-{w:03d}.part-{k:03d}.mcap").write_bytes(b"")
    return root


def names(paths) -> list[str]:
    return [Path(p).name for p in paths]


def test_a_folder_stands_for_its_shards_parts_or_both_in_order_never_the_manifest_or_lock(tmp_path):
    d = folder(tmp_path / "d", manifest(sessions=2), parts=((0, 0), (0, 1), (1, 0)))
    assert names(expand_inputs([d])) == ["shard-000.zarr", "shard-001.zarr"]
    assert names(expand_inputs([d], kind="mcap")) == ["shard-000.part-000.mcap", "shard-000.part-001.mcap",
                                                      "shard-001.part-000.mcap"]
    assert names(expand_inputs([d], kind="any")) == ["shard-000.part-000.mcap", "shard-000.part-001.mcap",
                                                     "shard-000.zarr", "shard-001.part-000.mcap", "shard-001.zarr"]
    shell = sorted(str(p) for p in d.iterdir())  # what `D/.* D/*` gives: the manifest and lock file drop out
    assert names(expand_inputs(shell, kind="any")) == names(expand_inputs([d], kind="any"))
    with pytest.raises(ValueError):
        expand_inputs([d], kind="csv")


def test_globs_plain_paths_and_urls(tmp_path):
    d = folder(tmp_path / "d", manifest())
    e = folder(tmp_path / "e", manifest(workers=1, samples=2), shards=(0,), parts=((0, 0),))
    assert names(expand_inputs([str(tmp_path / "*")])) == ["shard-000.zarr", "shard-001.zarr", "shard-000.zarr"]
    assert names(expand_inputs([f"{d}/*.zarr"])) == ["shard-000.zarr", "shard-001.zarr"]
    plain = [str(e / "shard-000.zarr"), str(tmp_path / "gone.zarr"), "s3://bucket/x.zarr", str(tmp_path / "no*")]
    assert expand_inputs(plain) == plain  # for the reader to judge


def test_the_manifest_is_checked_and_reported(tmp_path):
    c = read_collection(folder(tmp_path / "d", manifest(sessions=2)))
    assert isinstance(c, Collection) and (c.workers, c.samples, c.sessions, c.ok) == (2, 4, 2, True)
    assert c.line() == (f"ok {tmp_path / 'd' / 'collect.json'}: manifest (metagrasp 0.1.0), 2 shards, 2 parts, "
                        f"4 samples by 2 workers in 2 sessions")
    for n, (doc, expected) in enumerate([("{not json", "unreadable (JSONDecodeError"),
                                         ("[1, 2]", "not a collection manifest (a JSON list"),
                                         ({**manifest(), "config": {"workers": 0}}, "'workers' is 0"),
                                         ({**manifest(), "sessions": {}}, "'sessions' is {}")]):
        d = folder(tmp_path / f"bad{n}", doc)
        with pytest.raises(DataError, match=r"^" + str(d / "collect.json") + ": ") as e:
            expand_inputs([d])
        assert expected in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("case", ["shard", "first-part", "part-gap"])
def test_a_folder_missing_what_its_manifest_names_is_one_clear_error(case, tmp_path):
    shards, parts, sessions, missing = {
        "shard": ((0,), ((0, 0), (1, 0)), 1, "shard-001.zarr"),
        "first-part": ((0, 1), ((0, 0),), 1, "shard-001.part-000.mcap"),
        "part-gap": ((0, 1), ((0, 0), (0, 2), (1, 0)), 3, "shard-000.part-001.mcap"),
    }[case]
    d = folder(tmp_path / "d", manifest(sessions=sessions), shards=shards, parts=parts)
    for kind in ("zarr", "mcap", "any"):
        with pytest.raises(DataError) as e:
            expand_inputs([d], kind=kind)
        assert str(e.value).startswith(f"{d}: the manifest") and f"names {missing}, which is missing" in str(e.value)


def test_a_manifest_that_records_less_is_checked_as_far_as_it_goes(tmp_path):
    no_sessions = folder(tmp_path / "a", {"config": {"workers": 2}, "sessions": []}, parts=())
    assert names(expand_inputs([no_sessions])) == ["shard-000.zarr", "shard-001.zarr"]
    no_workers = folder(tmp_path / "b", {}, shards=(0, 2), parts=())
    c = read_collection(no_workers)
    assert names(c.shards) == ["shard-000.zarr", "shard-002.zarr"] and c.software_version == "?"
    empty = folder(tmp_path / "c", {}, shards=(), parts=())
    assert not read_collection(empty).ok and "INVALID" in read_collection(empty).line()
    assert list(iter_inputs([empty])) == [(read_collection(empty), [])]


@pytest.fixture
def real(tmp_path) -> Path:
    """A collection folder with real (synthetic) shards and parts, two workers of two episodes."""
    d = tmp_path / "real"
    d.mkdir()
    for w in range(2):
        eps = [synthetic_episode(i, seed=1, size=SIZE, traj_len=2, shard=f"shard-{w:03d}")
               for i in range(2 * w, 2 * w + 2)]
        write_shard(d / f"shard-{w:03d}.zarr", eps, size=SIZE, block=2)
        write_log(d / f"shard-{w:03d}.part-000.mcap", eps)
    (d / "collect.json").write_text(json.dumps(manifest()))
    return d


def test_validate_and_inspect_a_folder(real, capsys):
    assert main(["validate", str(real)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split()[1].rstrip(":") for ln in lines] == [str(real / n) for n in (
        "shard-000.part-000.mcap", "shard-000.zarr", "shard-001.part-000.mcap", "shard-001.zarr", "collect.json")]
    assert all(ln.startswith("ok ") for ln in lines) and "2 shards, 2 parts" in lines[-1]
    assert main(["inspect", str(real), "--json"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["episodes"] == 4 and "collection of 2 shards and 2 MCAP parts" in out.err


def test_a_verb_on_an_incomplete_folder_refuses_in_one_line(real, tmp_path, capsys):
    shutil.rmtree(real / "shard-001.zarr")
    assert main(["validate", str(real)]) == 1
    expected = f"INVALID {real}: the manifest (2 workers) names shard-001.zarr, which is missing\n"
    assert capsys.readouterr().out == expected
    assert main(["convert", str(real), str(tmp_path / "out.zarr")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.endswith("names shard-001.zarr, which is missing")
    assert not (tmp_path / "out.zarr").exists()


def test_an_output_inside_an_input_folder_is_refused(real, capsys):
    assert main(["convert", str(real), str(real / "all.zarr")]) == 2
    assert f"is the input {real}" in capsys.readouterr().err
    assert not (real / "all.zarr").exists()


def collected(**over) -> dict:
    """A manifest as ``metagrasp collect`` writes it (schema, version, the full config, a repaired session)."""
    config = {"objects": "train", "samples": 4, "workers": 2, "collector": "cgs", "seed": 5, "confirm": True,
              "image_size": 96, "profile": "fast", "continuous_angle": False, "block": 64, "pile": 0, "units": "auto"}
    sessions = [{"started": "2026-01-01T00:00:00+00:00", "wall_s": 8.88, "trials": 4, "collected": 4, "recovered": 0,
                 "episodes": 4},
                {"started": "2026-01-01T00:01:00+00:00", "wall_s": 1.35, "trials": 0, "collected": 0, "recovered": 2,
                 "episodes": 4, "repaired_logs": [{"part": "shard-000.part-000.mcap", "cut_bytes": 512, "episodes": 2,
                                                   "action": "rewritten closed"}]}]
    return {"schema": "metagrasp.collection", "schema_version": "1.0", "software_version": "0.1.0",
            "config": config, "sessions": sessions, **over}


def test_a_collected_manifest_validates_against_its_schema(tmp_path):
    c = read_collection(folder(tmp_path / "d", collected()))
    assert (c.workers, c.samples, c.sessions, c.ok, c.software_version) == (2, 4, 2, True, "0.1.0")


def test_a_manifest_of_a_newer_major_is_refused(tmp_path):
    d = folder(tmp_path / "d", collected(schema_version="2.0"))
    with pytest.raises(VersionError, match=r"^" + str(d / "collect.json") + ": .*v2.0 is newer.*upgrade metagrasp$"):
        read_collection(d)


@pytest.mark.parametrize("bad, field", [({"config": {"workers": "2", "samples": 4}}, "config.workers"),
                                        ({"sessions": [{"started": "x", "episodes": -1}]}, "sessions.0.episodes"),
                                        ({"software_version": 1}, "software_version")])
def test_a_manifest_that_claims_the_schema_but_breaks_it_names_the_field(bad, field, tmp_path):
    d = folder(tmp_path / "d", collected(**bad))
    with pytest.raises(DataError, match=r"^" + str(d / "collect.json") + f": field {field}: ") as e:
        expand_inputs([d])
    assert "\n" not in str(e.value)


def test_a_manifest_without_schema_is_read_by_the_legacy_check(tmp_path):
    legacy = {k: v for k, v in collected().items() if k not in ("schema", "schema_version")}
    c = read_collection(folder(tmp_path / "d", legacy))
    assert (c.workers, c.samples, c.sessions, c.ok) == (2, 4, 2, True)
