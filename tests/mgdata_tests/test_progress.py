"""Progress for long work: a line now and then where the output is a log file, not a terminal."""

import io
import time

from mgdata.progress import Progress, clock, track


def test_lines_come_every_n_items_at_the_latest_after_every_s_and_once_at_the_end():
    out = io.StringIO()
    bar = Progress(10, "collecting", "episode", every=4, every_s=None, stream=out)
    for k in range(10):
        bar.update(1, f"{k} seen")
    bar.close()
    lines = out.getvalue().splitlines()
    assert [ln.split(",")[0] for ln in lines] == ["collecting: episode 4/10 (40 %)", "collecting: episode 8/10 (80 %)",
                                                  "collecting: episode 10/10 (100 %)"]
    assert lines[0].startswith("collecting: episode 4/10 (40 %), 3 seen, ") and "eta " in lines[0]
    assert "eta" not in lines[-1] and "\r" not in out.getvalue()

    out = io.StringIO()
    bar = Progress(None, "evaluating", "grasp", every_s=0.05, stream=out)
    bar.update(1)
    time.sleep(0.06)
    bar.update(1)
    assert out.getvalue().startswith("evaluating: grasp 2, ")  # no total: no percentage, no eta


def test_failed_work_ends_on_its_error_alone_and_disabled_shows_nothing():
    out = io.StringIO()
    bar = Progress(5, "train", "step", every=10, stream=out)
    bar.update(3)
    bar.close(finished=False)
    bar.close()  # a second close (the finally after the finished path) adds nothing
    assert out.getvalue() == ""
    quiet = io.StringIO()
    assert list(track(range(3), "x", "item", enabled=False)) == [0, 1, 2]
    bar = Progress(3, "x", "item", enabled=False, every=1, stream=quiet)
    bar.update(3)
    bar.close()
    assert quiet.getvalue() == ""
    assert (clock(5), clock(125), clock(3725)) == ("5s", "2m05s", "1h02m05s")


def test_short_work_stays_silent_and_the_interval_comes_from_the_environment(monkeypatch):
    out = io.StringIO()
    bar = Progress(3, "reading", "episode", stream=out)
    bar.update(3)
    bar.close()
    assert out.getvalue() == ""  # under 30 s and no line yet: the verb's result line says it all
    monkeypatch.setenv("METAGRASP_PROGRESS_SECONDS", "0")
    bar = Progress(3, "reading", "episode", stream=out)
    bar.update(3)
    assert out.getvalue().startswith("reading: episode 3/3 (100 %)")
