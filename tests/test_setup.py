"""The set-up script finds the Debian archive in the machine's own apt sources (never a written host)."""

import subprocess
from pathlib import Path

import pytest

from helpers import REPO

SETUP = REPO / "tools" / "setup.sh"


def archive(apt_dir: Path, codename: str):
    return subprocess.run(["bash", str(SETUP), "--archive", codename], capture_output=True, text=True,
                          env={"METAGRASP_APT_DIR": str(apt_dir), "PATH": "/usr/bin:/bin"}, timeout=60)


def test_deb822_sources(tmp_path):
    (tmp_path / "sources.list.d").mkdir()
    (tmp_path / "sources.list.d" / "debian.sources").write_text(
        "Types: deb\nURIs: http://mirror.example/debian\nSuites: bookworm bookworm-updates\nComponents: main\n"
        "Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg\n\n"
        "Types: deb\nURIs: http://mirror.example/debian-security\nSuites: bookworm-security\nComponents: main\n")
    out = archive(tmp_path, "bookworm")
    assert out.returncode == 0
    assert out.stdout.strip() == "http://mirror.example/debian|/usr/share/keyrings/debian-archive-keyring.gpg"


def test_one_line_sources(tmp_path):
    (tmp_path / "sources.list.d").mkdir()
    (tmp_path / "sources.list").write_text(
        "# comment\ndeb http://sec.example/debian-security bookworm-security main\n"
        "deb [arch=amd64 signed-by=/k.gpg] http://other.example/debian bookworm main contrib\n")
    out = archive(tmp_path, "bookworm")
    assert out.stdout.strip() == "http://other.example/debian|/k.gpg"


@pytest.mark.parametrize("content", ["", "deb http://x/debian trixie main\n"])
def test_no_matching_archive_fails(tmp_path, content):
    (tmp_path / "sources.list").write_text(content)
    assert archive(tmp_path, "bookworm").returncode != 0


def test_the_environment_has_exactly_the_locked_versions():
    """tools/setup.sh installs with -c tools/constraints.txt: what the tests run with is what the lock says."""
    from importlib.metadata import PackageNotFoundError, version

    pins = [line.split("==") for line in (REPO / "tools" / "constraints.txt").read_text().splitlines()
            if line and not line.startswith("#")]
    assert len(pins) > 30 and all(len(p) == 2 for p in pins)
    wrong = []
    for name, want in pins:
        try:
            have = version(name).split("+")[0]
        except PackageNotFoundError:
            have = None
        if have != want:
            wrong.append(f"{name}: locked {want}, installed {have}")
    assert not wrong, "; ".join(wrong)


def test_the_lock_is_inside_the_tested_ranges():
    """The format libraries' pins lie inside pyproject's tested ranges (a lock outside them would be untested)."""
    import tomllib

    from packaging.requirements import Requirement

    pins = dict(line.split("==") for line in (REPO / "tools" / "constraints.txt").read_text().splitlines()
                if line and not line.startswith("#"))
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    for dep in map(Requirement, deps):
        if dep.name in ("rerun-sdk", "mcap", "zarr"):
            assert dep.specifier.contains(pins[dep.name]), (dep, pins[dep.name])
