"""Evaluation: Wilson intervals, the four policies, the scenarios' bookkeeping, results and the verb.

Real SAPIEN on lavapipe at 96² with the fast motion profile, real (untrained) networks; the file
stays well under a minute on two cores, most of it the one-off shader compile.
"""

import json
import math
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from mgdata.episode.records import N_ANGLES, angle_of_index
from mgdata.errors import DataError
from mgdata.mcap import McapReader, McapWriter  # noqa: E402
from mgmodel.nets import build_model  # noqa: E402
from mgrobot.evaluation.evaluate import evaluate  # noqa: E402
from mgrobot.evaluation.report import format_table, write_results  # noqa: E402
from mgrobot.evaluation.stats import EvalResult, Rate, wilson_closed_form, wilson_interval  # noqa: E402
from mgrobot.sim.layouts import place_apart, place_object  # noqa: E402
from mgrobot.sim.objects import make_box, object_set  # noqa: E402
from mgrobot.policy import (AntipodalConfig, AntipodalPolicy, GraspPlan, NetworkPolicy, Policy,  # noqa: E402
                            PolicyObservation, RandomPolicy, make_policy)
from mgrobot.policy.geometry import fingers_hit  # noqa: E402
from mgrobot.evaluation.scenarios import (Attempt, Round, ScenarioConfig, Workspace,  # noqa: E402
                               counted_failures)

from helpers import KIT, main_code

SIZE = 96
FAST = ScenarioConfig(grasps=2, rounds=1, image_size=SIZE, profile="fast", seed=3)


@pytest.fixture(scope="module")
def blocks():
    return object_set("blocks")


@pytest.fixture(scope="module")
def small_net():
    torch.manual_seed(0)
    return build_model("metagrasp", "small")


# ---------------------------------------------------------------- statistics (no simulation)


@pytest.mark.parametrize("k, n, low, high", [  # Newcombe (1998), Stat. Med. 17:857, Table I, method 3
    (81, 263, 0.2553, 0.3662), (15, 148, 0.0624, 0.1605), (0, 20, 0.0, 0.1611), (1, 29, 0.0061, 0.1718)])
def test_wilson_interval_matches_published_values(k, n, low, high):
    assert wilson_interval(k, n) == pytest.approx((low, high), abs=5e-5)
    assert wilson_closed_form(k, n, 0.95) == pytest.approx((low, high), abs=5e-5)


def test_wilson_edge_cases_and_cells():
    assert all(math.isnan(x) for x in wilson_interval(0, 0))
    assert wilson_interval(20, 20)[1] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="successes 3 not within 0..attempts"):
        wilson_interval(3, 2)
    assert Rate(93, 100).cell() == "93.0 % [86.3, 96.6]"
    assert Rate(0, 0).cell() == "–"


def _attempt(policy, set_name, obj, success, scenario="singular", texture="grey"):
    return Attempt(policy, scenario, set_name, obj, success, "ok" if success else "slipped", 1, 2, 0.0, 0, 0.5,
                   texture, 0, None, 0.03, 0.001, 0.04)


def test_table_has_sets_as_rows_and_policies_as_columns():
    results = []
    for policy, k in (("random", 1), ("antipodal", 3)):
        for set_name in ("household", "adversarial"):
            atts = [_attempt(policy, set_name, f"o{i % 2}", i < k) for i in range(4)]
            results.append(EvalResult(policy, "singular", set_name, FAST, atts, objects=2))
    text = format_table(results).splitlines()
    header = [c.strip() for c in text[1].split("|")]
    assert header == ["Set", "random", "antipodal"]
    rows = {line.split("|")[0].strip(): [c.strip() for c in line.split("|")[1:]] for line in text[3:5]}
    assert rows["household"] == [Rate(1, 4).cell(), Rate(3, 4).cell()]
    assert list(rows) == ["household", "adversarial"]
    r = results[1]
    assert r.per_object() == {"o0": Rate(1, 2), "o1": Rate(0, 2)}
    assert r.attempts_per_object == 2.0


def test_texture_columns_and_declutter():
    atts = [_attempt("antipodal", "blocks", "a", s, "texture", t) for t, s in
            (("checker", True), ("checker", False), ("wood", True))]
    r = EvalResult("antipodal", "texture", "blocks", FAST, atts)
    assert r.columns() == {"antipodal checker": Rate(1, 2), "antipodal wood": Rate(1, 1)}
    c = EvalResult("random", "clutter", "blocks", FAST, atts,
                   rounds=[Round("grey", 0, 10, 7, 1, 9, "failures"), Round("grey", 1, 9, 9, 0, 9, "empty")])
    assert c.declutter == Rate(16, 19)
    assert c.attempts_per_object == pytest.approx(3 / 19)
    assert "Declutter rate" in format_table([c])


# ---------------------------------------------------------------- policies


@pytest.fixture(scope="module")
def two_object_view(blocks):
    """A scene with a 9 × 2.5 cm beam (long side along x) and a cube, and its observation."""
    ws = Workspace(FAST, "grey")
    beam = ws.scene.add_object(make_box((0.09, 0.025, 0.03), "beam"))
    cube = ws.scene.add_object(blocks[1])
    rng = np.random.default_rng(0)
    place_object(ws.scene, beam, rng, xy=(-0.08, 0.05), yaw=0.0, settle=False)
    place_object(ws.scene, cube, rng, xy=(0.09, -0.07), yaw=0.3)
    return ws, PolicyObservation.from_scene(ws.scene)


def _policies(small_net):
    return [RandomPolicy(1), AntipodalPolicy(1), NetworkPolicy(small_net, "network", 1),
            NetworkPolicy(build_model("mag", "small"), "mag", 1)]


@pytest.mark.sim
def test_every_policy_plans_a_valid_grasp(two_object_view, small_net):
    _, obs = two_object_view
    assert set(obs.masks) == {"beam", "blocks-01-cube4"} and obs.mask.sum() > 50
    for policy in _policies(small_net):
        plan = policy.plan(obs)
        assert isinstance(plan, GraspPlan), policy.name
        assert 0 <= plan.u < SIZE and 0 <= plan.v < SIZE, policy.name
        assert 0 <= plan.angle_index < 16 and plan.angle == pytest.approx(plan.angle_index * math.pi / 8)
        if policy.name in ("random", "antipodal"):
            assert obs.mask[plan.v, plan.u], policy.name
        else:
            assert 0.0 <= plan.score <= 1.0
            assert len(plan.extras["world_point"]) == 3


@pytest.mark.sim
def test_policies_are_seeded(two_object_view):
    _, obs = two_object_view
    for cls in (RandomPolicy, AntipodalPolicy):
        a = [cls(7).plan(obs) for _ in range(2)]
        assert (a[0].u, a[0].v, a[0].angle) == (a[1].u, a[1].v, a[1].angle)
        policy = cls(7)
        first = [(p.u, p.v, p.angle) for p in (policy.plan(obs) for _ in range(5))]
        policy.reset(7)
        assert [(p.u, p.v, p.angle) for p in (policy.plan(obs) for _ in range(5))] == first
    randoms = {(p.u, p.v, p.angle_index) for p in (RandomPolicy(s).plan(obs) for s in range(8))}
    assert len(randoms) > 4


@pytest.mark.sim
def test_antipodal_closes_across_the_narrow_side(two_object_view):
    _, obs = two_object_view
    only_beam = PolicyObservation(obs.rgb, obs.depth, {"beam": obs.masks["beam"]}, obs.masks["beam"], obs.camera,
                                  obs.metres_per_pixel, obs.pixel_to_world)
    for seed in range(3):
        plan = AntipodalPolicy(seed).plan(only_beam)
        assert abs(math.sin(plan.angle)) > 0.9, plan  # the 9 cm side lies along image u: close along v
        assert plan.extras["quality"] > math.cos(math.radians(15))
        assert plan.extras["width_m"] < 0.085


@pytest.mark.sim
def test_antipodal_keeps_its_contacts_within_the_fingers_reach(two_object_view):
    """A tall post perceived beside one end of the beam, inside the sweep of the fingers closing
    across it there: the gripper would stop its fingertips 5 cm under the post's top, above the
    beam, so those grasps are flagged out of reach and not chosen; the other end's grasps are not."""
    _, obs = two_object_view
    beam = obs.masks["beam"]
    vs, us = np.nonzero(beam)
    post = np.zeros_like(beam)
    post[vs.min() - 5:vs.min() - 3, us.min():us.min() + 3] = True
    heights = obs.height_map().copy()
    heights[post] = 0.30
    tall = PolicyObservation(obs.rgb, obs.depth, {"beam": beam, "post": post}, beam | post, obs.camera,
                             obs.metres_per_pixel, obs.pixel_to_world, heights)
    assert PolicyObservation(obs.rgb, obs.depth, {"beam": beam}, beam, obs.camera, obs.metres_per_pixel,
                             obs.pixel_to_world).height_map() == pytest.approx(obs.height_map(), abs=1e-4)
    found = [g for seed in range(4) for g in AntipodalPolicy(seed, AntipodalConfig(refine=32)).candidates(tall)
             if obs.object_at(g.u, g.v) == "beam" and abs(math.sin(g.bin * math.pi / 8)) > 0.9]
    out = [g for g in found if not g.reaches]
    assert out and len(out) < len(found)
    assert all(g.u <= us.min() + 6 for g in out) and all(g.reaches for g in found if g.u > us.min() + 9)
    assert all(g.reaches for seed in range(4) for g in AntipodalPolicy(seed).candidates(obs))
    for seed in range(4):
        plan = AntipodalPolicy(seed).plan(tall)
        assert plan.extras["within_reach"], plan


def _drawn_view(heights: np.ndarray, masks: dict) -> PolicyObservation:
    """A hand-drawn top-down view: the camera 0.75 m over the table, 1.9 mm per pixel there."""
    from mgdata.episode.records import Camera

    size, camera_z, mpp = heights.shape[0], 0.75, 0.0019
    world_T_camera = np.eye(4)
    world_T_camera[2, 3] = camera_z
    f = camera_z / mpp
    camera = Camera(np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]]), world_T_camera, size, size)
    union = np.zeros(heights.shape, bool)
    for m in masks.values():
        union |= m
    depth = (camera_z - heights).astype(np.float32)
    rgb = np.zeros((*heights.shape, 3), np.uint8)
    return PolicyObservation(rgb, depth, masks, union, camera, mpp, None, heights.astype(np.float32))


def test_antipodal_closes_on_what_stands_above_the_fingertips_stop():
    """An upright bowl 11 cm across (wider than the 85 mm opening) with a 6 mm wall 4.5 cm tall round
    a low floor: the fingertips stop 2.7 cm under the rim, above the floor, so the sampler checks the
    rim's outline and finds grasps across the wall with the inner finger clear over the floor; on a
    solid puck of the same outline only chords across its edge fit, none of them antipodal."""
    size = 160
    vs, us = np.mgrid[:size, :size]
    r = np.hypot(us - 80, vs - 80) * 0.0019 * (0.75 - 0.045) / 0.75  # m, at the rim's depth
    disk = r <= 0.055
    bowl = np.where(r > 0.049, 0.045, 0.008) * disk
    found = [g for seed in range(3) for g in AntipodalPolicy(seed, AntipodalConfig(refine=32)).candidates(
        _drawn_view(bowl, {"bowl": disk}))]
    rim = [g for g in found if g.quality > 0.9]
    assert rim and all(g.width_m < 0.015 for g in found)
    assert all(0.045 < r[g.v, g.u] <= 0.056 for g in rim)
    assert all(not g.collides and g.reaches for g in rim)
    wider = AntipodalPolicy(0, AntipodalConfig(min_width=0.02)).candidates(_drawn_view(bowl, {"bowl": disk}))
    assert all(g.width_m > 0.02 and g.quality < 0.9 for g in wider)  # too thin to read as held: not proposed
    puck = np.where(disk, 0.045, 0.0)
    assert all(g.quality < 0.5 for seed in range(3) for g in AntipodalPolicy(seed).candidates(
        _drawn_view(puck, {"puck": disk})))


def test_antipodal_fingers_pass_over_what_lies_below_their_stop():
    """A 15 cm tall block between two rails under its across-grasps' fingers: rails 1 cm high lie
    below where the fingertips stop (5 cm under the block's top) and leave the fingers clear;
    rails 13 cm high block them."""
    size = 128
    block = np.zeros((size, size), bool)
    block[54:74, 44:84] = True  # 20 px (about 23 mm at its top) across v, 40 px along u
    rails = np.zeros((size, size), bool)
    rails[30:36, 20:108] = rails[92:98, 20:108] = True  # about 30 px either side of the centre row
    for rail_height, blocked in ((0.01, False), (0.13, True)):
        heights = np.where(block, 0.15, np.where(rails, rail_height, 0.0))
        obs = _drawn_view(heights, {"block": block, "rails": rails})
        across = [g for seed in range(3) for g in AntipodalPolicy(seed, AntipodalConfig(refine=32)).candidates(obs)
                  if obs.object_at(g.u, g.v) == "block" and g.bin == 4]
        assert across and all(g.collides == blocked for g in across), (rail_height, across)


@pytest.mark.sim
def test_network_policy_does_not_retry_a_failure_in_an_unchanged_scene(two_object_view, small_net):
    _, obs = two_object_view
    policy = NetworkPolicy(small_net, "network", 1)
    first = policy.plan(obs)
    assert "avoided_failures" not in first.extras
    policy.feedback(obs, first, success=True)  # a success is not remembered
    assert (policy.plan(obs).u, policy.plan(obs).v) == (first.u, first.v)
    policy.feedback(obs, first, success=False)
    second = policy.plan(obs)
    assert second.extras["avoided_failures"] == 1
    near = math.hypot(second.u - first.u, second.v - first.v) <= NetworkPolicy.retry_radius
    assert not (near and (second.angle_index - first.angle_index) % 8 in (0, 1, 7))  # nor the same line turned by π
    changed = obs.rgb.copy()
    changed[max(first.v - 6, 0):first.v + 7, max(first.u - 6, 0):first.u + 7] = 255  # the scene moved there
    moved = PolicyObservation(changed, obs.depth, obs.masks, obs.mask, obs.camera, obs.metres_per_pixel,
                              obs.pixel_to_world)
    assert "avoided_failures" not in policy.plan(moved).extras
    policy.feedback(obs, first, success=False)
    policy.reset(1)  # a new scene forgets
    assert (policy.plan(obs).u, policy.plan(obs).v) == (first.u, first.v)
    off = NetworkPolicy(small_net, "network", 1, retry_memory=False)
    off.feedback(obs, first, success=False)
    assert (off.plan(obs).u, off.plan(obs).v, off.plan(obs).angle_index) == (first.u, first.v, first.angle_index)


def test_a_finger_beyond_the_image_is_clear_or_occupied_as_asked():
    """``fingers_hit``: a finger point off the image counts as ``outside``; one over the mask is a hit either way."""
    empty = np.zeros((64, 64), bool)
    opening, thickness, pad = 30.0, 4.0, 10.0  # px: the fingers' centres 17 px either side of the grasp
    u = np.array([32, 10, 32])  # in the middle; 10 px from the left edge (one finger off it); in the middle
    v = np.array([32, 32, 32])
    angle = np.array([0.0, 0.0, math.pi / 2])
    assert not fingers_hit(empty, u, v, angle, opening, thickness, pad).any()
    assert fingers_hit(empty, u, v, angle, opening, thickness, pad, outside=True).tolist() == [False, True, False]
    under = empty.copy()
    under[13:17, 30:35] = True  # under the upper finger of the vertical grasp only
    for outside in (False, True):
        assert fingers_hit(under, u, v, angle, opening, thickness, pad, outside=outside).tolist() == [False, outside,
                                                                                                       True]


def _open_finger_on(mask, u, v, angle, mpp, outside: bool = False) -> bool:
    """The gripper's open fingers (85 mm apart, 8 mm thick, 20 mm pads) over ``mask``, point by point;
    a point beyond the image counts as ``outside``."""
    g, n = np.array([math.cos(angle), math.sin(angle)]), np.array([-math.sin(angle), math.cos(angle)])
    for side in (-1, 1):
        for a in np.linspace(-0.004, 0.004, 3):
            for b in np.linspace(-0.01, 0.01, 5):
                x, y = np.round(np.array([u, v]) + (side * (0.085 + 0.008) / 2 + a) / mpp * g + b / mpp * n).astype(int)
                if (mask[y, x] if 0 <= x < mask.shape[1] and 0 <= y < mask.shape[0] else outside):
                    return True
    return False


@pytest.mark.sim
def test_the_clear_rule_takes_the_most_graspable_grasp_on_an_object_with_its_fingers_clear(two_object_view, small_net):
    """Brute force over every grasp centred on an object: the clear rule's pick is the best one whose open
    fingers touch no object mask grown by its margin (none, and the default: the rim a depth edge loses), and
    it is not the argmax's pick, which lies off the objects or under a finger."""
    _, obs = two_object_view
    camera_z = obs.camera.world_T_camera[2, 3]
    mpp = obs.metres_per_pixel * obs.depth / camera_z
    bests = []
    for margin in (0, NetworkPolicy.clear_margin_px):
        clear = NetworkPolicy(small_net, "network", 1, rule="clear")
        clear.keep_maps, clear.clear_candidates, clear.clear_margin_px = True, N_ANGLES * SIZE * SIZE, margin
        plan = clear.plan(obs)
        graspable = clear.last_maps[:, 0]
        grown = cv2.dilate(obs.mask.astype(np.uint8), cv2.getStructuringElement(
            cv2.MORPH_ELLIPSE, (2 * margin + 1, 2 * margin + 1))).astype(bool)
        best = max((graspable[k, v, u], (u, v, k)) for v, u in zip(*np.nonzero(obs.mask)) for k in range(N_ANGLES)
                   if not _open_finger_on(grown, u, v, angle_of_index(k), mpp[v, u], outside=True))
        assert plan.extras["clear"] and obs.mask[plan.v, plan.u]
        assert graspable[plan.angle_index, plan.v, plan.u] == best[0]
        bests.append(best[1])
    assert NetworkPolicy.clear_margin_px > 0 and bests[0] != bests[1]  # the margin rules out the bare best
    argmax = NetworkPolicy(small_net, "network", 1).plan(obs)
    assert not obs.mask[argmax.v, argmax.u] or _open_finger_on(obs.mask, argmax.u, argmax.v, argmax.angle,
                                                               mpp[argmax.v, argmax.u])
    with pytest.raises(DataError, match="rule 'nearest'"):
        NetworkPolicy(small_net, "network", rule="nearest")


@pytest.mark.sim
def test_the_ranked_rule_lets_the_network_choose_among_the_antipodal_samplers_clear_feasible_grasps(
        two_object_view, small_net):
    """The ranked pick is, of the antipodal sampler's refined grasps (the same seed draws the same
    candidates) with fingers clear and quality high enough, the one with the highest graspable
    probability over both bins of its closing line, and its fingers touch no object mask."""
    _, seen = two_object_view
    vs, us = np.nonzero(seen.masks["beam"])
    reach = (0.085 + 0.008) / 2 / seen.metres_per_pixel  # px from a grasp's centre to its open finger's
    wall = np.zeros_like(seen.mask)  # a perceived neighbour there beside the beam: fingers across it hit it
    row = int(round(vs.mean() - reach))
    wall[row - 1:row + 2, us.min():us.max() + 1] = True
    obs = PolicyObservation(seen.rgb, seen.depth, {**seen.masks, "wall": wall}, seen.mask | wall, seen.camera,
                            seen.metres_per_pixel, seen.pixel_to_world)
    ranked = NetworkPolicy(small_net, "network", 7, rule="ranked")
    ranked.keep_maps = True
    plan = ranked.plan(obs)
    graspable = ranked.last_maps[:, 0]
    sampler = AntipodalPolicy(7, AntipodalConfig(refine=NetworkPolicy.ranked_candidates))
    found = sampler.candidates(obs)
    ok = [g for g in found if not g.collides and g.quality >= NetworkPolicy.ranked_min_quality]
    assert 0 < len(ok) < len(found)  # the filter keeps some and drops some: it is exercised
    best = max(graspable[k, g.v, g.u] for g in ok for k in (g.bin, g.bin + N_ANGLES // 2))
    assert plan.extras["ranked"] and graspable[plan.angle_index, plan.v, plan.u] == best
    assert any((g.u, g.v, g.bin) == (plan.u, plan.v, plan.angle_index % (N_ANGLES // 2)) for g in ok)
    camera_z = obs.camera.world_T_camera[2, 3]
    assert not _open_finger_on(obs.mask, plan.u, plan.v, plan.angle,
                               obs.metres_per_pixel * obs.depth[plan.v, plan.u] / camera_z)
    empty = PolicyObservation(seen.rgb, seen.depth, {}, np.zeros_like(seen.mask), seen.camera,
                              seen.metres_per_pixel, seen.pixel_to_world)
    assert not ranked.plan(empty).extras["ranked"]  # nothing to sample: the clear rule decides


def test_network_policies_refuse_the_wrong_architecture(small_net):
    with pytest.raises(DataError, match="needs a checkpoint of arch mag"):
        NetworkPolicy(small_net, "mag")
    with pytest.raises(DataError, match="needs a checkpoint: pass --checkpoint"):
        make_policy("network")


# ---------------------------------------------------------------- scenarios


class _TableGrasper(Policy):
    """Always grasps the bare table far from the object: every attempt fails."""

    name = "table"

    def plan(self, obs):
        vs, us = np.nonzero(~obs.mask)
        far = np.argmax((us - np.nonzero(obs.mask)[1].mean()) ** 2 + (vs - np.nonzero(obs.mask)[0].mean()) ** 2)
        return GraspPlan(int(us[far]), int(vs[far]), 0.0, 0.0)


@pytest.mark.sim
def test_singular_counts_and_failure_guard(blocks):
    models, episodes = blocks[:2], []
    cfg = ScenarioConfig(grasps=3, image_size=SIZE, profile="fast")
    r = evaluate(AntipodalPolicy(0), "singular", models, config=cfg, on_episode=episodes.append)
    assert len(r.attempts) == len(episodes) == 6
    assert {k: v.attempts for k, v in r.per_object().items()} == {m.id: 3 for m in models}
    assert r.overall.successes == sum(a.success for a in r.attempts) > 0
    assert all(a.scenario == "singular" and a.set == "blocks" and a.policy == "antipodal" for a in r.attempts)
    for k in (0, 1, 3, 4):  # a success re-places the object: the next image is not the after-grasp one
        assert np.array_equal(episodes[k + 1].pre_mask, episodes[k].post_mask) != r.attempts[k].success

    cfg = ScenarioConfig(grasps=4, replace_after_failures=2, image_size=SIZE, profile="fast")
    episodes = []
    failing = evaluate(_TableGrasper(0), "singular", models[:1], config=cfg, on_episode=episodes.append)
    assert [a.success for a in failing.attempts] == [False] * 4
    assert {a.reason for a in failing.attempts} == {"empty"}
    # the object's pose before each attempt, as the simulator recorded it (every sensor frame is noisy)
    poses = [e.objects[0].pose for e in episodes]
    moved = [not np.allclose(a, b, atol=1e-4) for a, b in zip(poses, poses[1:])]
    assert moved == [False, True, False], "a failure leaves the object; the 2nd failure in a row re-places it"


@pytest.mark.sim
def test_texture_runs_singular_on_each_texture_from_the_same_poses(blocks):
    cfg = ScenarioConfig(grasps=2, textures=("checker", "wood"), image_size=SIZE, profile="fast")
    r = evaluate(RandomPolicy(0), "texture", blocks[:1], config=cfg)
    assert [a.texture for a in r.attempts] == ["checker"] * 2 + ["wood"] * 2
    assert set(r.columns()) == {"random checker", "random wood"}
    paired = [(a.u, a.v, a.angle, a.success) for a in r.attempts]
    assert paired[:2] == paired[2:], "a mask-based policy is blind to the texture: same poses, same grasps"


def test_round_budgets_count_all_failures_or_failures_in_a_row():
    history = [False, True, False]
    assert counted_failures(history, consecutive=False) == 2  # isolated: a budget over the round
    assert counted_failures(history, consecutive=True) == 1  # clutter: only since the last success
    assert counted_failures(history + [False], consecutive=True) == 2
    assert counted_failures([], consecutive=True) == 0


@pytest.mark.sim
def test_isolated_objects_are_placed_apart(blocks):
    ws = Workspace(FAST, "grey")
    place_apart(ws.scene, blocks[:6], np.random.default_rng(5))
    obs = PolicyObservation.from_scene(ws.scene)
    assert len(obs.masks) == 6 and all(m.sum() > 5 for m in obs.masks.values())
    import cv2

    grow = np.ones((5, 5), np.uint8)  # 2 px ≈ 1 cm at 96²
    masks = [cv2.dilate(m.astype(np.uint8), grow) for m in obs.masks.values()]
    assert all(not (a & b).any() for i, a in enumerate(masks) for b in masks[i + 1:])


@pytest.mark.parametrize("scenario", ["isolated", "clutter"])
@pytest.mark.sim
def test_multi_object_rounds_remove_what_was_lifted(blocks, scenario):
    episodes = []
    cfg = ScenarioConfig(rounds=1, isolated_objects=4, clutter_objects=5, image_size=SIZE, profile="fast", seed=1)
    r = evaluate(AntipodalPolicy(0), scenario, blocks, config=cfg, on_episode=episodes.append)
    (rnd,) = r.rounds
    wins = [a for a in r.attempts if a.success]
    assert rnd.placed == 4 if scenario == "isolated" else 1 <= rnd.placed <= 5
    assert rnd.removed == len(wins) and rnd.attempts == len(r.attempts) == len(episodes)
    assert r.declutter == Rate(rnd.removed, rnd.placed)
    for k, a in enumerate(r.attempts):  # a lifted object is gone from every later scene
        assert a.success == episodes[k].grasp.success
        if a.success:
            assert a.lifted in {o.id for o in episodes[k].objects}
            assert all(a.lifted not in {o.id for o in e.objects} for e in episodes[k + 1:])
    if rnd.ended == "empty":
        assert rnd.removed + rnd.lost == rnd.placed
    else:
        budget = 2 if scenario == "clutter" else cfg.isolated_failures
        fails = [a.success for a in r.attempts][-budget:]
        assert rnd.ended == "failures" and fails == [False] * budget
    assert all(e.collector == "eval" and e.pre_mask.any() for e in episodes)


# ---------------------------------------------------------------- end to end


@pytest.mark.sim
def test_untrained_network_end_to_end_with_results_and_mcap(tmp_path, blocks, small_net):
    episodes = []
    cfg = ScenarioConfig(grasps=1, image_size=SIZE, profile="fast")
    r = evaluate(NetworkPolicy(small_net), "singular", blocks[:2], config=cfg, on_episode=episodes.append)
    assert len(r.attempts) == 2 and all(0 <= a.score <= 1 and a.policy == "network" for a in r.attempts)
    with McapWriter(tmp_path / "eval.mcap") as w:
        for e in episodes:
            w.write(e)
    back = list(McapReader(tmp_path / "eval.mcap").episodes())
    assert [(e.grasp.u, e.grasp.v, e.grasp.success, e.collector) for e in back] == \
        [(a.u, a.v, a.success, "eval") for a in r.attempts]

    json_path, png = write_results([r], tmp_path / "out")
    doc = json.loads(json_path.read_text())
    assert doc["results"][0]["success"]["attempts"] == 2
    assert set(doc["results"][0]["per_object"]) == {m.id for m in blocks[:2]}
    assert len(doc["results"][0]["attempts"]) == 2
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


def test_registering_the_verb_does_not_start_the_simulator():
    code = ("import argparse, sys; from mgrobot.cli import register_evaluate; "
            "register_evaluate(argparse.ArgumentParser().add_subparsers()); "
            "print(sorted(m for m in ('sapien', 'torch', 'trimesh') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120).stdout
    assert out.strip() == "[]"


def test_help_works(capsys):
    assert main_code(["--help"]) == 0
    assert "evaluate" in capsys.readouterr().out
    assert main_code(["evaluate", "--help"]) == 0
    assert "--policy" in capsys.readouterr().out


@pytest.mark.parametrize("argv, needle", [
    (["--policy", "network"], "needs a checkpoint"),
    (["--policy", "mag", "--checkpoint", "/nonexistent/mag.pt"], "no such file"),
    (["--policy", "random", "--checkpoint", "x.pt"], "no such --policy"),
    (["--policy", "greedy"], "invalid choice"),
    (["--policy", "random", "--grasps", "0"], "must be ≥ 1"),
    (["--policy", "random", "--objects", "/nonexistent"], "not a set"),
    (["--policy", "random", "--scenario", "texture", "--textures", "marble"], "invalid choice: 'marble'"),
])
def test_bad_flags_are_one_line_errors(argv, needle, capsys):
    code = main_code(["evaluate", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and needle in err[0], err


@pytest.mark.sim
def test_cli_prints_the_table_and_writes_results(tmp_path, capsys, small_net):
    from mgmodel.checkpoint import make_checkpoint, save_checkpoint

    checkpoint = save_checkpoint(tmp_path / "untrained.pt", make_checkpoint(
        model_config=small_net.config, model_state=small_net.state_dict(), optimizer_state={}, scheduler_state={},
        scaler_state=None, step=0, epoch=0, batch_in_epoch=0, train_config={}, data={}, best=None, metrics=None))
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    kit = sorted(p.name for p in KIT.glob("*.obj"))[:2]
    for name in kit:  # real scans where shared/ is beside the repo, else meshes made here: never skipped
        shutil.copy(KIT / name, meshes / name)
    if not kit:
        import trimesh

        trimesh.creation.box((0.04, 0.06, 0.05)).export(meshes / "box.obj")
        trimesh.creation.cylinder(radius=0.025, height=0.07).export(meshes / "can.obj")
    code = main_code(["evaluate", "--policy", "random", "antipodal", "network", "--checkpoint", str(checkpoint),
                  "--objects", "blocks", str(meshes), "--grasps", "1", "--image-size", str(SIZE), "--profile", "fast",
                  "--out", str(tmp_path / "o"), "--record", str(tmp_path / "eval.mcap")])
    out = capsys.readouterr().out
    assert code == 0, out
    header = [c.strip() for c in out.splitlines()[1].split("|")]
    assert header == ["Set", "random", "antipodal", "network"]
    assert any(line.startswith("meshes ") for line in out.splitlines())
    doc = json.loads((tmp_path / "o" / "results.json").read_text())
    assert [(x["policy"], x["set"], x["success"]["attempts"]) for x in doc["results"]] == [
        (p, s, n) for s, n in (("blocks", 8), ("meshes", 2)) for p in ("random", "antipodal", "network")]
    assert doc["results"][2]["checkpoint"] == str(checkpoint)
    assert (tmp_path / "o" / "success_rate.png").is_file()
    assert McapReader(tmp_path / "eval.mcap").count() == 30
