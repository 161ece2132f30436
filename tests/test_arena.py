"""The PyBullet arenas (ppod_ros.envs.arena): geometry per the task table, spawns, determinism,
observations and the physics the tasks rely on (bridges, no way up without one, no tunnelling)."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from ppod_ros.envs.arena import (
    ACTION_MEANINGS,
    COLORS,
    TASKS,
    ArenaEnv,
    action_index,
    arena_spec,
    make_arena,
    parse_task,
    task_name,
    to_spec,
)

# DESIGN.md section 5, typed in again here (not imported) so that the test checks the implementation:
# goal-block x, other-block x, ramp x, boxes, box mode, agent spawn (x0, x1, z0, z1), time limit.
CORNERS = [(10, 10), (10, 30), (30, 10), (30, 30)]
TABLE = {
    "one_box_easy": (13.5, 22, 28, [(17.75, 9)], "fixed", (0.5, 39.5, 0.5, 39.5), 1000),
    "one_box_hard": (13.5, 22, 28, CORNERS, "choice", (0.5, 39.5, 0.5, 39.5), 1000),
    "two_boxes_easy": (7.5, 22, 28, CORNERS, "choice", (15, 20, 0.5, 15), 1000),
    "two_boxes_hard": (6.5, 25, 31, [(10, 10), (10, 30)], "fixed", (15, 20, 5, 10), 1600),
}
N_BOXES = {"one_box_easy": 1, "one_box_hard": 1, "two_boxes_easy": 2, "two_boxes_hard": 2}
VARIANTS = [(t, r) for t in TASKS for r in (False, True)]
FWD, NONE = action_index(1, 0), 0


def _env(task, reduced, **kw):
    kw.setdefault("resolution", 16)
    return ArenaEnv(task, reduced=reduced, **kw)


@pytest.fixture(scope="module")
def envs():
    made = {}

    def get(task, reduced):
        if (task, reduced) not in made:
            made[(task, reduced)] = _env(task, reduced)
        return made[(task, reduced)]

    yield get
    for e in made.values():
        e.close()


# -- geometry ------------------------------------------------------------------------------------
@pytest.mark.parametrize("task", TASKS)
def test_full_geometry_matches_the_task_table(task):
    goal_x, other_x, ramp_x, boxes, mode, region, limit = TABLE[task]
    sp = arena_spec(task)
    assert sp.size == 40 and sp.row_y == 20 and sp.block_height == 2
    assert sp.goal_block.center[0] == pytest.approx(goal_x)
    assert sp.other_block.center[0] == pytest.approx(other_x)
    assert sp.ramp.center[0] == pytest.approx(ramp_x)
    r = sp.ramp
    assert (r.x1 - r.x0, r.z1 - r.z0, r.y1 - r.y0) == pytest.approx((8, 2, 8))  # 8 x 2 x 8
    assert (r.y0 + r.y1) / 2 == pytest.approx(20)
    for b in sp.blocks:
        assert (b.z0, b.z1) == (0, 2) and (b.y0 + b.y1) / 2 == pytest.approx(20)
    # goal: diameter 3, resting on the leftmost block
    assert 2 * sp.goal_radius == pytest.approx(3)
    gx, gy, gz = sp.goal_center
    assert (gx, gy, gz) == pytest.approx((goal_x, 20, 2 + 1.5))
    assert sp.goal_block.x0 < gx < sp.goal_block.x1
    assert sp.goal_block.x1 <= min(b.x0 for b in sp.blocks if b is not sp.goal_block)
    # boxes 4 x 2 x 4 at the table's positions
    assert sp.box_half == pytest.approx((2, 2, 1))
    assert sp.n_boxes == N_BOXES[task]
    assert sorted(sp.box_candidates) == sorted(map(tuple, map(lambda b: (float(b[0]), float(b[1])), boxes)))
    assert sp.box_mode == mode and sp.agent_region == pytest.approx(region) and sp.time_limit == limit
    if task == "two_boxes_hard":  # the 5 x 2 x 2 pillar at (16, 20)
        pl = sp.pillar
        assert pl.center == pytest.approx((16, 20, 1)) and (pl.x1 - pl.x0, pl.y1 - pl.y0) == pytest.approx((5, 2))
    else:
        assert sp.pillar is None


@pytest.mark.parametrize("task,reduced", VARIANTS)
def test_geometry_is_consistent(task, reduced):
    sp = arena_spec(task, reduced)
    box = sp.box_size
    # the ramp's top edge meets the other block; nothing sticks out of the arena
    assert sp.ramp.x0 == pytest.approx(sp.other_block.x1)
    for c in list(sp.blocks) + [sp.ramp]:
        assert 0 < c.x0 < c.x1 < sp.size and 0 < c.y0 < c.y1 < sp.size
    # every gap takes exactly the boxes it needs plus the clearance, and blocks the agent
    n_gap_boxes = [sp.n_boxes] if sp.pillar is None else [1, 1]
    assert len(sp.gaps) == len(n_gap_boxes)
    for (g0, g1), n in zip(sp.gaps, n_gap_boxes):
        assert g1 - g0 == pytest.approx(n * box + sp.clearance)
        assert g1 - g0 > 2 * sp.agent.half_length + 1.0 * sp.scale  # far too wide to step across
    assert sp.clearance < 2 * sp.agent.half_length  # but a placed box leaves a gap it can cross
    edges = sorted([(b.x0, b.x1) for b in sp.blocks])
    gaps = [(a[1], b[0]) for a, b in zip(edges, edges[1:])]
    assert np.allclose(gaps, sp.gaps)
    # the agent cannot step up a block or a box: both are taller than the agent
    assert sp.block_height > 2 * sp.agent.half_height and 2 * sp.box_half[2] == pytest.approx(sp.block_height)
    if reduced:
        full = arena_spec(task, False)
        assert sp.size == full.size / 2 and sp.box_size == full.box_size / 2
        assert sp.goal_radius == full.goal_radius / 2 and sp.time_limit < full.time_limit
        assert sp.resolution < full.resolution
        if task != "one_box_easy":  # (its box sits at the centre of the gap, which keeps a 0.5 clearance)
            assert sp.box_candidates == tuple((x / 2, y / 2) for x, y in full.box_candidates)


@pytest.mark.parametrize("task,reduced", [("two_boxes_hard", False), ("one_box_easy", True)])
def test_bodies_match_the_spec(task, reduced):
    env = _env(task, reduced)
    try:
        sp = env.arena
        for body, c in zip(env._blocks, sp.blocks):
            lo, hi = p.getAABB(body, physicsClientId=env._cid)
            assert lo == pytest.approx((c.x0, c.y0, c.z0), abs=0.05)
            assert hi == pytest.approx((c.x1, c.y1, c.z1), abs=0.05)
        lo, hi = p.getAABB(env._ramp, physicsClientId=env._cid)
        assert lo == pytest.approx((sp.ramp.x0, sp.ramp.y0, 0), abs=0.05)
        assert hi == pytest.approx((sp.ramp.x1, sp.ramp.y1, sp.ramp.z1), abs=0.05)
    finally:
        env.close()


def _footprint(x, y, yaw, hl, hw):
    c, s = math.cos(yaw), math.sin(yaw)
    return [(x + c * a - s * b, y + s * a + c * b) for a in (-hl, hl) for b in (-hw, hw)]


def _rect_hits_rect(corners, rect):
    """Separating-axis test: oriented rectangle (4 corners) vs axis-aligned rect."""
    x0, x1, y0, y1 = rect
    xs, ys = [q[0] for q in corners], [q[1] for q in corners]
    if max(xs) <= x0 or min(xs) >= x1 or max(ys) <= y0 or min(ys) >= y1:
        return False
    (ax, ay), (bx, by), (cx, cy) = corners[0], corners[1], corners[2]
    for ux, uy in ((bx - ax, by - ay), (cx - ax, cy - ay)):
        proj = [q[0] * ux + q[1] * uy for q in corners]
        rp = [qx * ux + qy * uy for qx in (x0, x1) for qy in (y0, y1)]
        if max(proj) <= min(rp) or min(proj) >= max(rp):
            return False
    return True


@pytest.mark.parametrize("task,reduced", VARIANTS)
def test_spawns_follow_the_table_without_overlaps(task, reduced, envs):
    env = envs(task, reduced)
    sp = env.arena
    ag = sp.agent
    bh = sp.box_half[0]
    combos, yaws = set(), []
    for seed in range(60):
        _, info = env.reset(seed=seed)
        x, y, z = info["agent_pos"]
        yaw = info["agent_yaw"]
        yaws.append(yaw)
        x0, x1, y0, y1 = sp.agent_region
        assert x0 <= x <= x1 and y0 <= y <= y1 and z == pytest.approx(ag.half_height)
        boxes = [tuple(b[:2]) for b in info["box_pos"]]
        assert all(b[2] == pytest.approx(sp.box_half[2]) for b in info["box_pos"])
        if sp.box_mode == "fixed":
            assert np.allclose(boxes, sp.box_candidates[: sp.n_boxes])
        else:
            assert len(set(boxes)) == sp.n_boxes and set(boxes) <= set(sp.box_candidates)
            combos.add(tuple(sorted(boxes)))
        corners = _footprint(x, y, yaw, ag.half_length, ag.half_width)
        assert all(0 < qx < sp.size and 0 < qy < sp.size for qx, qy in corners)
        rects = sp.static_footprints() + [(bx - bh, bx + bh, by - bh, by + bh) for bx, by in boxes]
        assert not any(_rect_hits_rect(corners, r) for r in rects), (seed, (x, y, yaw))
    assert len(combos) == (0 if sp.box_mode == "fixed" else 6 if sp.n_boxes == 2 else 4)
    assert np.ptp(yaws) > 4.0  # any heading
    # nothing overlaps at the start: a "none" step moves nothing
    _, info0 = env.reset(seed=7)
    _, _, _, _, info1 = env.step(NONE)
    assert np.abs(info1["box_pos"] - info0["box_pos"]).max() < 1e-3
    assert np.abs(info1["agent_pos"] - info0["agent_pos"]).max() < 1e-2


def test_seeding_is_reproducible():
    a, b = _env("two_boxes_easy", True, resolution=32), _env("two_boxes_easy", True, resolution=32)
    try:
        rng = np.random.default_rng(0)
        actions = rng.integers(9, size=80)
        oa, ia = a.reset(seed=11)
        ob, ib = b.reset(seed=11)
        assert np.array_equal(oa, ob)
        for act in actions:
            oa, ra, ta, tra, ia = a.step(int(act))
            ob, rb, tb, trb, ib = b.step(int(act))
            assert np.array_equal(oa, ob) and (ra, ta, tra) == (rb, tb, trb)
            assert np.array_equal(ia["agent_pos"], ib["agent_pos"]) and np.array_equal(ia["box_pos"], ib["box_pos"])
        # a different seed gives a different start; the same seed again the same one
        _, i12 = a.reset(seed=12)
        _, i11 = a.reset(seed=11)
        _, i11b = b.reset(seed=11)
        assert not np.allclose(i12["agent_pos"], i11["agent_pos"])
        assert np.array_equal(i11["agent_pos"], i11b["agent_pos"]) and i11["agent_yaw"] == i11b["agent_yaw"]
    finally:
        a.close()
        b.close()


# -- observations, actions, API -------------------------------------------------------------------
def test_observation_shape_dtype_and_content():
    for task, reduced, res, shape in (
        ("one_box_easy", False, None, (84, 84, 3)),
        ("one_box_hard", True, None, (64, 64, 3)),
        ("two_boxes_hard", True, 48, (48, 48, 3)),
        ("two_boxes_easy", False, (36, 60), (36, 60, 3)),
    ):
        env = ArenaEnv(task, reduced=reduced, resolution=res)
        try:
            obs, info = env.reset(seed=0)
            assert env.observation_space.shape == shape and env.action_space.n == 9
            for _ in range(3):
                assert obs.shape == shape and obs.dtype == np.uint8 and env.observation_space.contains(obs)
                assert obs.std() > 5  # a picture, not a blank
                obs, *_ = env.step(FWD)
        finally:
            env.close()
    # the green goal is in view from the other block, looking along the row
    env = ArenaEnv("one_box_easy", reduced=True)
    try:
        sp = env.arena
        obs, _ = env.reset(
            seed=0,
            options=dict(agent=(sp.other_block.center[0], sp.row_y, math.pi, sp.block_height + sp.agent.half_height)),
        )
        r, g, b = (obs[..., k].astype(int) for k in range(3))
        assert ((g > 90) & (g > 3 * r) & (g > 3 * b)).sum() > 50
    finally:
        env.close()


@pytest.mark.parametrize("reduced", [False, True])
def test_what_the_robot_presses_against_stays_in_view(reduced):
    """Touching or pushing the box, the frame shows the box; against a wall, the wall (the eye once
    sat in front of the body, inside whatever the front sank into, and the box vanished)."""
    env = ArenaEnv("one_box_easy", reduced=reduced, resolution=32)
    try:
        sp = env.arena
        (bx, by), ah = sp.box_candidates[0], sp.agent.half_length
        r_over_b = COLORS["box"][0] / COLORS["box"][2]  # 2.4; floor 1.2, wall 0.9: shading keeps the ratio

        def box_share(obs):
            r, b = obs[..., 0].astype(float), obs[..., 2].astype(float)
            return float(((r > 40) & (np.abs(r / np.maximum(b, 1.0) - r_over_b) < 0.5)).mean())

        obs, _ = env.reset(seed=0, options={"agent": (bx - sp.box_half[0] - ah - 0.5, by, 0.0)})
        assert box_share(obs) > 0.5  # the box ahead fills the view
        obs, _ = env.reset(seed=0, options={"agent": (bx - sp.box_half[0] - ah, by, 0.0)})
        assert box_share(obs) > 0.5  # touching it
        for start in (0.3, 1.0, 2.0, 5.0):  # driven into it at different speeds: the front sinks in up to 0.13
            obs, _ = env.reset(seed=0, options={"agent": (bx - sp.box_half[0] - ah - start, by, 0.0)})
            for _ in range(12):
                obs, _, _, _, info = env.step(FWD)
                gap = (info["box_pos"][0][0] - sp.box_half[0]) - (info["agent_pos"][0] + ah)
                assert gap > 0.5 or box_share(obs) > 0.5, (start, gap)  # close to it or pushing it
        obs, _ = env.reset(seed=0, options={"agent": (ah + 0.02, by, math.pi)})
        for _ in range(3):
            obs, *_ = env.step(FWD)
        assert obs.std() > 2  # the wall it drives into, not a blank frame
    finally:
        env.close()


def test_action_table_and_gym_registration():
    assert len(ACTION_MEANINGS) == 9 and ACTION_MEANINGS[0] == ("none", "none")
    assert ACTION_MEANINGS[action_index(1, 2)] == ("forward", "left") == ACTION_MEANINGS[5]
    assert ACTION_MEANINGS[7] == ("backward", "right")
    assert parse_task("two_boxes_hard_mini") == ("two_boxes_hard", True)
    assert task_name("one_box_easy", True) == "one_box_easy_mini"
    assert to_spec([1.0, 2.0, 3.0]).tolist() == [1.0, 3.0, 2.0]
    with pytest.raises(ValueError):
        parse_task("three_boxes")
    env = make_arena("one_box_hard", reduced=True, frame_skip=3, time_limit=30)
    try:
        _, info = env.reset(seed=0)
        assert info["frame_skip"] == 3 and info["time_limit"] == 30 and info["task"] == "one_box_hard"
        steps, tr = 0, False
        while not tr:
            _, r, te, tr, info = env.step(NONE)
            steps += 1
            assert not te and r == 0.0
        assert steps == 10 and info["frame"] == 30  # 30 frames at frame-skip 3
        with pytest.raises(RuntimeError):
            env.step(NONE)
    finally:
        env.close()


def test_turning_and_moving_directions():
    env = _env("one_box_easy", True)
    try:
        _, i0 = env.reset(seed=0, options=dict(agent=(15.0, 15.0, 0.0)))
        _, _, _, _, i1 = env.step(action_index(0, 2))  # left: counter-clockwise
        assert i1["agent_yaw"] > i0["agent_yaw"] + 0.1
        _, _, _, _, i2 = env.step(action_index(0, 1))  # right: back
        assert i2["agent_yaw"] == pytest.approx(i0["agent_yaw"], abs=0.02)
        for _ in range(3):
            _, _, _, _, i3 = env.step(FWD)
        assert i3["agent_pos"][0] > i0["agent_pos"][0] + 0.3 and abs(i3["agent_pos"][1] - 15.0) < 0.05
        for _ in range(10):
            _, _, _, _, i4 = env.step(action_index(2, 0))
        assert i4["agent_pos"][0] < i3["agent_pos"][0]
    finally:
        env.close()


# -- physics ---------------------------------------------------------------------------------------
def _far_boxes(sp, n):
    """Box positions out of the way (near the north wall)."""
    return [(2.5 * sp.scale + 5 * sp.scale * i, sp.size - 3 * sp.scale) for i in range(n)]


def _on_block(sp, x):
    return (x, sp.row_y, math.pi, sp.block_height + sp.agent.half_height + 0.01)


@pytest.mark.parametrize("reduced", [False, True])
def test_pushed_box_bridges_the_gap(reduced):
    env = _env("one_box_easy", reduced)
    try:
        sp = env.arena
        g0, g1 = sp.gaps[0]
        gx = (g0 + g1) / 2
        bx, by = sp.box_candidates[0]
        assert bx == pytest.approx(gx)  # the table puts the box right in front of the gap
        start = by - sp.box_half[1] - sp.agent.half_length - 0.3 * sp.scale
        _, info = env.reset(seed=0, options=dict(agent=(gx, start, math.pi / 2)))
        for _ in range(200):  # push it along +y into the row (stopping where it will slide to the row)
            vy = info["box_vel"][0][1]
            if info["box_pos"][0][1] + vy * vy / (2 * 9.81) >= sp.row_y:
                break
            _, _, _, _, info = env.step(FWD)
        for _ in range(30):
            _, _, _, _, info = env.step(NONE)
        b = info["box_pos"][0]
        top = b[2] + sp.box_half[2]
        assert top == pytest.approx(sp.block_height, abs=0.02)  # flush with the blocks
        assert b[0] == pytest.approx(gx, abs=0.05) and abs(b[1] - sp.row_y) < sp.box_half[1]
        # it stays there, and the agent can cross it from the other block to the goal
        placed = b.copy()
        _, info = env.reset(
            seed=0, options=dict(agent=_on_block(sp, sp.other_block.center[0]), boxes=[tuple(placed[:2])])
        )
        lowest, te = info["agent_pos"][2], False
        for _ in range(100):
            _, r, te, _, info = env.step(FWD)
            lowest = min(lowest, info["agent_pos"][2])
            if te:
                break
        assert te and r == 1.0 and info["success"]
        assert lowest > sp.block_height + sp.agent.half_height - 0.05  # never dipped into the gap
        assert np.abs(info["box_pos"][0][:2] - placed[:2]).max() < 0.05  # the bridge held
        assert info["box_pos"][0][2] + sp.box_half[2] == pytest.approx(sp.block_height, abs=0.02)
    finally:
        env.close()


@pytest.mark.parametrize("reduced", [False, True])
@pytest.mark.parametrize("task", TASKS)
def test_no_way_to_the_goal_without_a_bridge(task, reduced):
    """Every arena, full and reduced: without a box in the gap, the goal cannot be reached, not
    even by driving off the other block at full speed (the reduced one-box gap is 2.25 wide: a
    robot at 8 units/s flew far enough across it to touch the sphere from below the goal block's
    top, until the goal check asked for the robot to be on that top)."""
    env = _env(task, reduced)
    try:
        sp = env.arena
        far = _far_boxes(sp, sp.n_boxes)
        # 1. walking off the other block towards the goal: falls into the gap
        _, info = env.reset(seed=0, options=dict(agent=_on_block(sp, sp.other_block.center[0]), boxes=far))
        for _ in range(80):
            _, r, te, _, info = env.step(FWD)
            assert not te
        assert info["agent_pos"][2] == pytest.approx(sp.agent.half_height, abs=0.05)  # on the floor
        # 2. full speed from the ramp foot: the hop at the top does not carry it across
        _, info = env.reset(seed=0, options=dict(agent=(sp.ramp.x1 + 1.0 * sp.scale, sp.row_y, math.pi), boxes=far))
        for _ in range(120):
            _, r, te, _, info = env.step(FWD)
            assert not te
        # 3. from the floor the blocks cannot be climbed: drive into the goal block's face
        gb = sp.goal_block
        _, info = env.reset(
            seed=0, options=dict(agent=(sp.goal_center[0], gb.y0 - 1.5 * sp.scale, math.pi / 2), boxes=far)
        )
        for _ in range(60):
            _, r, te, _, info = env.step(FWD)
            assert not te
        assert info["agent_pos"][2] < sp.agent.half_height + 0.1 and info["agent_pos"][1] < gb.y0
    finally:
        env.close()


def test_ramp_leads_up_to_the_other_block():
    env = _env("two_boxes_hard", True)
    try:
        sp = env.arena
        _, info = env.reset(
            seed=0, options=dict(agent=(sp.ramp.x1 + 1.0 * sp.scale, sp.row_y, math.pi), boxes=_far_boxes(sp, 2))
        )
        zs = []
        while info["agent_pos"][0] > sp.other_block.center[0]:
            _, _, _, _, info = env.step(FWD)
            zs.append(info["agent_pos"][2])
        assert info["agent_pos"][2] == pytest.approx(sp.block_height + sp.agent.half_height, abs=0.1)
        assert max(zs) < sp.block_height + sp.agent.half_height + 0.5 * sp.scale  # no launch into the air
    finally:
        env.close()


def test_no_tunnelling_and_nothing_flies_off():
    env = _env("one_box_hard", True)
    try:
        sp = env.arena
        S = sp.size
        # full speed into the walls, also pushing a box into one
        for agent, boxes in (
            ((S / 2, S / 2, 0.0), [(2.0, 18.0)]),
            ((S / 2, 3.0, -math.pi / 2), [(5.0, 15.0)]),
            ((S - 5.0, 5.0, 0.0), [(S - 3.0, 5.0)]),
        ):
            _, info = env.reset(seed=0, options=dict(agent=agent, boxes=boxes))
            for _ in range(60):
                _, _, _, _, info = env.step(FWD)
            x, y, _ = info["agent_pos"]
            assert 0 < x - sp.agent.half_width + 0.05 and x + sp.agent.half_width - 0.05 < S
            assert 0 < y - sp.agent.half_width + 0.05 and y + sp.agent.half_width - 0.05 < S
            bx, by, bz = info["box_pos"][0]
            bh = sp.box_half[0]
            assert -0.05 < bx - bh and bx + bh < S + 0.05 and -0.05 < by - bh and by + bh < S + 0.05
            assert bz == pytest.approx(sp.box_half[2], abs=0.02)
        # random driving on every reduced task: boxes stay on the floor, speeds stay sane
        rng = np.random.default_rng(1)
        for task in TASKS:
            e = _env(task, True)
            try:
                _, info = e.reset(seed=3)
                for _ in range(250):
                    _, _, te, tr, info = e.step(int(rng.integers(9)))
                    assert np.all(np.abs(info["box_pos"][:, 2] - e.arena.box_half[2]) < 0.02)
                    assert np.all(np.linalg.norm(info["box_vel"], axis=1) < 2 * e.arena.agent.forward_speed)
                    assert 0 < info["agent_pos"][0] < e.arena.size and 0 < info["agent_pos"][1] < e.arena.size
                    if te or tr:
                        break
            finally:
                e.close()
    finally:
        env.close()


def test_agent_can_fall_into_the_gap():
    env = _env("two_boxes_easy", False)
    try:
        sp = env.arena
        g0, g1 = sp.gaps[0]
        _, info = env.reset(
            seed=0, options=dict(agent=((g0 + g1) / 2, sp.row_y, 0.0, sp.block_height + 1.0), boxes=_far_boxes(sp, 2))
        )
        for _ in range(20):
            _, _, _, _, info = env.step(NONE)
        assert info["agent_pos"][2] == pytest.approx(sp.agent.half_height, abs=0.05)
    finally:
        env.close()


def test_random_policy_essentially_never_succeeds_on_a_reduced_task():
    env = _env("one_box_easy", True)
    rng = np.random.default_rng(0)
    successes = 0
    try:
        for ep in range(30):
            env.reset(seed=1000 + ep)
            te = tr = False
            while not (te or tr):
                _, r, te, tr, info = env.step(int(rng.integers(9)))
            successes += int(info["success"])
    finally:
        env.close()
    assert successes <= 1


def test_time_discount_option():
    env = _env("one_box_easy", True, time_discount=True)
    try:
        sp = env.arena
        gx = sum(sp.gaps[0]) / 2
        _, info = env.reset(seed=0, options=dict(agent=_on_block(sp, sp.other_block.center[0]), boxes=[(gx, sp.row_y)]))
        te = False
        while not te:
            _, r, te, tr, info = env.step(FWD)
            assert not tr
        assert r == pytest.approx(1.0 - 0.5 * info["frame"] / sp.time_limit) and 0.5 < r < 1.0
    finally:
        env.close()
