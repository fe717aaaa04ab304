"""The .rrd files of ``replay`` and ``view`` in the real Rerun viewer (headless, ``rr.Viewer``).

A real evaluation of the antipodal oracle on the blocks set is recorded; replay's 3D view at the
moment the object is highest must show the gripper's fingers around the lifted object, and view
must show the pre and post images side by side. The viewer is screenshotted only once it reports
the recording loaded and has had time to pull its chunks in: a picture taken on connecting can
catch it half-loaded. The pictures are kept under the test's tmp folder.
"""

import os
import signal
import subprocess
import time

import cv2
import numpy as np
import pytest
import rerun as rr

from mgdata.mcap import read_mcap
from mgdata.verbs.inspect import GREEN

from helpers import REPO, cli, exit_after, free_port, start_python

pytestmark = [pytest.mark.slow, pytest.mark.sim]

SIZE = (1400, 900)
LOAD_S = 120
SETTLE_S = 4.0  # the viewer keeps downloading chunks after it stops reporting a load


@pytest.fixture(scope="module")
def trials(tmp_path_factory):
    """A real evaluation's trials (antipodal oracle, blocks set, one attempt per object)."""
    log = tmp_path_factory.mktemp("shots") / "eval.mcap"
    cli("evaluate", "--policy", "antipodal-oracle", "--objects", "blocks", "--grasps", "1", "--image-size", "96",
        "--record", log, check=0)
    return log


class Shots:
    """A headless viewer showing one .rrd: its views by name, screenshots once it has loaded."""

    def __init__(self, rrd):
        os.environ["PATH"] = f"{REPO / '.venv' / 'bin'}{os.pathsep}{os.environ['PATH']}"
        self.viewer = rr.Viewer.spawn(headless=True, port=free_port(), hide_welcome_screen=True,
                                      extra_args=["--window-size", "x".join(map(str, SIZE))])
        self.viewer.open(str(rrd))  # a file or a gRPC proxy's URL
        deadline = time.monotonic() + LOAD_S
        while not ((state := self.viewer.get_state()).recordings and not state.loading):
            assert time.monotonic() < deadline, f"still loading after {LOAD_S} s"
            time.sleep(0.3)
        self.blueprint = self.viewer.get_blueprint().blueprint
        self.views = {b["ViewBlueprint"]["display_name"]: key.rsplit("/", 1)[1]
                      for key, b in self.blueprint.items() if "ViewBlueprint" in b}

    def at(self, timeline: str, **time_kw) -> None:
        self.viewer.set_time(timeline, play_state="paused", **time_kw)
        time.sleep(SETTLE_S)

    def shot(self, path, view: str | None = None) -> np.ndarray:
        """An RGB screenshot of the window, or of the view named ``view``."""
        self.viewer.save_screenshot(str(path), view_id=None if view is None else self.views[view])
        return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        self.viewer.quit()


def colour_mask(image: np.ndarray, rgb, hue_tol=10, min_sat=60) -> np.ndarray:
    """Pixels of ``rgb``'s hue (however lit): what a shaded mesh of that colour covers."""
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV).astype(int)
    hue = int(cv2.cvtColor(np.uint8([[rgb]]), cv2.COLOR_RGB2HSV)[0, 0, 0])
    d = np.abs(hsv[..., 0] - hue)
    return (np.minimum(d, 180 - d) <= hue_tol) & (hsv[..., 1] >= min_sat) & (hsv[..., 2] >= 40)


def bright(image: np.ndarray) -> np.ndarray:
    """The gripper's pale grey fingers: near white, unsaturated (the table and grid are darker)."""
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
    return (hsv[..., 2] >= 180) & (hsv[..., 1] <= 40)


def centroid(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])


def test_replay_shows_the_gripper_holding_the_object(trials, tmp_path):
    from mgrobot.replay.trials import load_meshes

    ep = next(e for e in read_mcap(trials) if e.grasp.success)
    z = ep.trajectory.object_pose[:, 2]
    hold = float(ep.trajectory.t_ns[int(z.argmax())]) * 1e-9  # the object at its highest: in the closed fingers
    rrd = tmp_path / "replay.rrd"
    cli("replay", trials, "--episodes", ep.episode_id, "--label", "success", "--save", rrd, check=0)
    colour = load_meshes(trials).meshes[ep.objects[0].mesh_hash].color
    rgb = tuple(int(255 * c) for c in colour[:3])
    shots = Shots(rrd)
    try:
        view = next(name for name in shots.views if name.endswith(" 3D"))
        shots.at("trial_time", duration=0.0)
        start = shots.shot(tmp_path / "replay_start.png", view)
        shots.at("trial_time", duration=hold)
        held = shots.shot(tmp_path / "replay_hold.png", view)
        shots.shot(tmp_path / "replay_window.png")
    finally:
        shots.close()
    obj0, obj1 = colour_mask(start, rgb), colour_mask(held, rgb)
    assert obj0.sum() > 100 and obj1.sum() > 100, "the object is not drawn"
    lift = centroid(obj0)[1] - centroid(obj1)[1]
    assert lift > 20, f"the object is not lifted on screen ({lift:.0f} px)"
    assert bright(held).sum() > 100, "the gripper is not drawn"
    assert gripped(held, obj1), "the fingers are not around the lifted object"
    assert not gripped(start, obj0), "the fingers are around the object before the trial began"


def gripped(image: np.ndarray, obj: np.ndarray, reach: int = 25) -> bool:
    """Finger pixels over the object's extent on screen and within ``reach`` px of both its sides, in its rows."""
    ys, xs = np.nonzero(obj)
    fy, fx = np.nonzero(bright(image))
    rows = (fy >= ys.min()) & (fy <= ys.max())
    left = rows & (fx > xs.min() - reach) & (fx < xs.min() + 5)
    right = rows & (fx < xs.max() + reach) & (fx > xs.max() - 5)
    over = rows & (fx >= xs.min()) & (fx <= xs.max())
    return bool(left.sum() >= 10 and right.sum() >= 10 and over.sum() >= 20)


def test_view_shows_pre_and_post_side_by_side(trials, tmp_path):
    eps = list(read_mcap(trials))
    step = next(k for k, e in enumerate(eps) if e.grasp.success)
    rrd = tmp_path / "view.rrd"
    cli("view", trials, "--save", rrd, check=0)
    shots = Shots(rrd)
    try:
        shots.at("episode", sequence=step)
        pre, post = (shots.shot(tmp_path / f"view_{s}.png", s) for s in ("pre", "post"))
        window = shots.shot(tmp_path / "view_window.png")
    finally:
        shots.close()
    rows = [b["ContainerBlueprint"]["contents"] for b in shots.blueprint.values()
            if b.get("ContainerBlueprint", {}).get("container_kind") == "Horizontal"]
    assert [f"view/{shots.views['pre']}", f"view/{shots.views['post']}"] in rows, "pre and post are not one row"
    table = np.median(eps[step].pre_rgb.reshape(-1, 3), axis=0)
    for image in (pre, post):
        grey = (np.abs(image.astype(int) - table).max(axis=2) <= 12)
        assert grey.mean() > 0.2, "the view does not show the episode's image"
        assert colour_mask(image, GREEN, min_sat=100).sum() > 10, "the successful grasp's green line is missing"
    grey = (np.abs(window.astype(int) - table).max(axis=2) <= 12)
    row = grey[int(np.argmax(grey.sum(axis=1)))]
    edges = np.flatnonzero(np.diff(np.r_[0, row.astype(int), 0]))
    runs = [(a, b) for a, b in zip(edges[::2], edges[1::2]) if b - a > 100]
    assert len(runs) >= 2, f"pre and post are not side by side in the window (runs {runs})"


def test_a_viewer_connecting_to_serve_later_gets_every_episode(trials):
    """``--serve`` logs before anyone watches: its proxy keeps the recording for the viewers that come."""
    n = len(list(read_mcap(trials)))
    proc = start_python("-m", "metagrasp.cli", "view", trials, "--serve", stdout=subprocess.PIPE,
                        stderr=subprocess.PIPE, text=True)
    shots = None
    try:
        logged = proc.stdout.readline()
        assert logged.startswith(f"logged {n} episodes to rerun+http://127.0.0.1:"), logged
        assert "Ctrl-C" in proc.stdout.readline()
        shots = Shots(logged.split(" to ", 1)[1].strip())
        state = shots.viewer.get_state()
        episode = [t for r in state.recordings for t in r.timelines if t.name == "episode"]
        assert [(t.start, t.end) for t in episode] == [(0, n - 1)]
        assert {"pre", "post"} <= set(shots.views)
    finally:
        if shots is not None:
            shots.close()
        assert exit_after(proc, signal.SIGINT) == 130
