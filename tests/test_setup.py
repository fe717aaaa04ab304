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
