"""The docs site: it builds with ``mkdocs build --strict``, its CLI reference is what the parsers say, its
Python snippets run as they stand, and the README stays a front door (short lines, at most 200 of them)."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest

from helpers import CLI_TIMEOUT, REPO, python_env, run_python, write_log, write_shard
from mgdata.episode.synthetic import synthetic_episode

DOCS = REPO / "docs"
SNIPPET = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def test_the_site_builds_strict(tmp_path):
    out = run_python("-m", "mkdocs", "build", "--strict", "--quiet", "-f", REPO / "mkdocs.yml", "-d", tmp_path / "site")
    assert out.returncode == 0, out.stdout + out.stderr
    assert (tmp_path / "site" / "cli" / "index.html").is_file()
    pages = {p.with_suffix("").name for p in DOCS.glob("*.md")}
    nav = set(re.findall(r"^  - [^:]+: (\S+)\.md$", (REPO / "mkdocs.yml").read_text(), re.M))
    assert nav == pages, (nav ^ pages)  # every page is in the navigation and every entry has a page


def test_the_cli_reference_is_generated_from_the_parsers():
    out = run_python(REPO / "tools" / "cli_docs.py", "--check")
    assert out.returncode == 0, out.stderr
    page = (DOCS / "cli.md").read_text()
    for verb in ("validate", "inspect", "convert", "migrate", "augment", "export lerobot", "collect", "evaluate",
                 "view", "replay", "objects", "train", "predict", "demo", "recipe"):
        assert f"`metagrasp {verb}`" in page, verb


def test_the_readme_is_a_front_door():
    text = (REPO / "README.md").read_text()
    lines = text.splitlines()
    assert len(lines) <= 200
    assert max(map(len, lines)) <= 120
    assert "bash tools/run.sh demo" in text and "bash tools/run.sh test" in text
    assert not re.search(r"\bissue \d+", text, re.I)
    for link in re.findall(r"\]\((docs/[^)#]+)", text):
        assert (REPO / link).exists(), link


@pytest.fixture(scope="module")
def snippet_folder(tmp_path_factory):
    """A collection folder ``data/`` (two workers' shards and MCAP parts), an image ``image.png`` and its
    depth ``depth.npy``."""
    root = tmp_path_factory.mktemp("snippets")
    data = root / "data"
    data.mkdir()
    for w in range(2):
        eps = [synthetic_episode(w * 3 + i, seed=w, size=96, realistic=True, shard=f"shard-{w:03d}") for i in range(3)]
        write_shard(data / f"shard-{w:03d}.zarr", eps, size=96)
        write_log(data / f"shard-{w:03d}.part-000.mcap", eps)
    (data / "collect.json").write_text(json.dumps({
        "software_version": "0.1.0", "config": {"workers": 2, "samples": 6},
        "sessions": [{"started": "2026-01-01T00:00:00+00:00", "episodes": 6}]}))
    cv2.imwrite(str(root / "image.png"), cv2.cvtColor(eps[0].pre_rgb, cv2.COLOR_RGB2BGR))
    twin = synthetic_episode(eps[0].episode_id, seed=eps[0].seed, size=96, depth=True, realistic=True)  # the same image
    np.save(root / "depth.npy", twin.depth)
    return root


def snippets() -> list[str]:
    return SNIPPET.findall((DOCS / "python-api.md").read_text())


def test_the_python_api_page_has_its_three_snippets():
    assert len(snippets()) == 3


def run_snippet(index: int, folder) -> str:
    path = folder / f"snippet{index}.py"
    path.write_text(snippets()[index])
    out = subprocess.run([sys.executable, path], cwd=folder, env=python_env(), capture_output=True, text=True,
                         timeout=CLI_TIMEOUT)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


def test_snippet_reading_a_collection_folder(snippet_folder):
    out = run_snippet(0, snippet_folder).splitlines()
    assert out[0] == "6 episodes" and len(out) == 7
    assert [int(line.split()[0]) for line in out[1:]] == list(range(6))


def test_snippet_predicting_with_the_shipped_network(snippet_folder):
    out = run_snippet(1, snippet_folder)
    u, v, k = map(int, re.match(r"grasp at u=(\d+) v=(\d+), angle (\d+)/16, p=", out).groups())
    assert 0 <= u < 96 and 0 <= v < 96 and 0 <= k < 16


@pytest.mark.sim
def test_snippet_evaluating_your_own_policy(snippet_folder):
    out = run_snippet(2, snippet_folder)
    m = re.match(r"mask-centre (\d+\.\d) % \[[\d.]+, [\d.]+\] of (\d+) grasps", out)
    assert m and int(m.group(2)) >= 4, out
