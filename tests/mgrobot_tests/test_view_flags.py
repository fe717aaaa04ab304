"""``view``/``replay``: which episodes (--episodes, --label, --object) and which sink (--save, --connect, --serve).

The sinks are real: a ``rerun`` process on 127.0.0.1 that saves what it receives, and the web viewer
``--serve`` starts, fetched over HTTP.
"""

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest
from rerun.chunk import RrdReader

from mgdata.errors import DataError
from mgdata.episode.synthetic import synthetic_episode
from mgrobot.replay.select import LABELS, Selection, matches, parse_ids, select
from mgrobot.replay.server import DEFAULT_URL, grpc_url

from helpers import cli, exit_after, free_port, start_python, write_log, write_shard

RERUN = [sys.executable, "-m", "rerun_cli"]


def episodes(n=12, size=32):
    return [synthetic_episode(i, size=size) for i in range(n)]


def rows(path, entity="/pre/rgb"):
    return sum(c.num_rows for c in RrdReader(str(path)).stream() if c.entity_path == entity)


def entities(path):
    return {c.entity_path for c in RrdReader(str(path)).stream()}


def test_parse_ids():
    assert parse_ids("0-9,15").tolist() == [[0, 9], [15, 15]]
    assert parse_ids(" 3 , 5-5").tolist() == [[3, 3], [5, 5]]
    for bad in ("", "a", "3-1", "-2", "1-", "1,,2"):
        with pytest.raises(ValueError):
            parse_ids(bad)


def test_matches_is_closed_ranges():
    ranges = parse_ids("2-4,9")
    assert matches(np.arange(12), ranges).nonzero()[0].tolist() == [2, 3, 4, 9]
    assert not matches(np.array([], np.int64), ranges).size


def test_selection_filters():
    eps = episodes()
    kept = list(select(eps, Selection(parse_ids("0-9"), LABELS["success"])))
    assert [e.episode_id for e in kept] == [e.episode_id for e in eps[:10] if e.grasp.success]
    box = eps[0].objects[0].id
    kept = list(select(eps, Selection(objects=frozenset({box}))))
    assert kept and all(e.objects[0].id == box for e in kept)
    assert list(select(eps, Selection())) == eps
    with pytest.raises(DataError, match="no episodes match --episodes 100-200 --label failure"):
        select(eps, Selection(parse_ids("100-200"), LABELS["failure"]))


@pytest.fixture(scope="module")
def shard(tmp_path_factory):
    path = tmp_path_factory.mktemp("view") / "s.zarr"
    write_shard(path, episodes(), size=32)
    return path


def test_view_saves_the_selection(shard, tmp_path):
    out = tmp_path / "v.rrd"
    cli("view", shard, "--episodes", "1-8", "--label", "failure", "--save", out, check=0)
    want = [e for e in episodes() if 1 <= e.episode_id <= 8 and not e.grasp.success]
    assert rows(out) == len(want) > 0


def test_an_empty_selection_is_one_line_and_writes_nothing(shard, tmp_path):
    out = tmp_path / "v.rrd"
    p = cli("view", shard, "--object", "no-such-object", "--save", out, check=2)
    assert p.stderr.strip() == "metagrasp view: error: no episodes match --object no-such-object"
    assert not out.exists()
    p = cli("view", shard, "--episodes", "4-x", check=2)
    assert len(p.stderr.strip().splitlines()) == 1 and "--episodes" in p.stderr


def test_one_sink_only(shard, tmp_path):
    for extra in (["--connect"], ["--serve"]):
        p = cli("view", shard, "--save", tmp_path / "v.rrd", *extra, check=2)
        assert "not allowed with" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    p = cli("replay", tmp_path / "none.mcap", "--connect", "--serve", check=2)
    assert "not allowed with" in p.stderr


def test_connect_to_nothing_is_one_line(shard):
    port = free_port()
    p = cli("view", shard, "--connect", grpc_url(port), check=2)
    assert p.stderr.strip().splitlines() == [f"metagrasp view: error: --connect {grpc_url(port)}: no Rerun viewer "
                                             "listens there (start one with `rerun`, or use --serve)"]


@pytest.fixture
def receiver(tmp_path):
    """A real ``rerun`` on 127.0.0.1 that saves every recording it receives to a file."""
    port, got = free_port(), tmp_path / "received.rrd"
    proc = subprocess.Popen([*RERUN, "--bind", "127.0.0.1", "--port", str(port), "--save", str(got)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            break
        except OSError:
            time.sleep(0.3)
    yield grpc_url(port), got, proc
    _stop(proc)


def _stop(proc: subprocess.Popen) -> None:
    """Stop the receiver's whole session: ``python -m rerun_cli`` runs the viewer binary as a child."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        pass
    proc.wait(10)


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the receiver is stopped, not closed
def test_view_connect_sends_the_selection(shard, receiver):
    url, got, proc = receiver
    p = cli("view", shard, "--connect", url, "--episodes", "2-5", check=0)
    assert p.stdout.strip() == f"logged 4 episodes to {url}"
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and not (got.exists() and rows(got) >= 4):
        time.sleep(0.3)
    _stop(proc)
    assert rows(got) == 4


def test_replay_selection(tmp_path):
    trials = episodes(10, size=48)
    log = write_log(tmp_path / "t.mcap", trials)
    out = tmp_path / "r.rrd"
    cli("replay", log, "--label", "success", "--episodes", "5-9", "--trials", "2", "--save", out, check=0)
    want = [e.episode_id for e in trials if e.grasp.success and e.episode_id >= 5][:2]
    shown = {p.split("/")[2] for p in entities(out) if p.count("/") >= 2 and "/trial_" in p}
    assert shown == {f"trial_{i}" for i in want}
    failed = next(e.episode_id for e in trials if not e.grasp.success)
    p = cli("replay", log, "--label", "success", "--episodes", failed, "--save", out, "--force", check=2)
    assert p.stderr.strip() == f"metagrasp replay: error: no episodes match --episodes {failed} --label success"


@pytest.mark.parametrize("verb", ["view", "replay"])
def test_connect_without_a_url_is_rerun_default(verb):
    from metagrasp.cli import build_parser

    args = build_parser(verb).parse_args([verb, "PATH", "--connect"])
    assert args.connect == DEFAULT_URL == "rerun+http://127.0.0.1:9876/proxy"
    assert not args.serve and args.save is None
    plain = build_parser(verb).parse_args([verb, "PATH"])
    assert (plain.connect, plain.serve, plain.save) == (None, False, None)  # a spawned viewer, as before


def test_sigterm_is_handled_for_as_long_as_the_proxy_lives():
    """The handler is in place before the caller can print the URL (a supervisor may stop us as soon
    as we speak), a SIGTERM inside stops the proxy, and the previous handler comes back after."""
    from mgrobot.replay.server import serve

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(SystemExit) as stopped:
        with serve() as served:
            assert signal.getsignal(signal.SIGTERM) is not before
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
    assert stopped.value.code == 143
    assert served.process.poll() is not None
    assert signal.getsignal(signal.SIGTERM) is before


@pytest.mark.parametrize("stop, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_serve_until_stopped(shard, stop, code):
    proc = start_python("-m", "metagrasp.cli", "view", shard, "--serve", stdout=subprocess.PIPE,
                        stderr=subprocess.PIPE, text=True)
    try:
        lines = [proc.stdout.readline() for _ in range(2)]
        assert lines[0].startswith("logged 12 episodes to rerun+http://127.0.0.1:"), lines
        url = lines[1].split("open ", 1)[1].split()[0]
        assert url.startswith("http://127.0.0.1:")
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with opener.open(url, timeout=10) as page:
            assert page.status == 200 and b"<html" in page.read().lower()
        assert exit_after(proc, stop) == code
        with pytest.raises(OSError):
            opener.open(url, timeout=2)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
