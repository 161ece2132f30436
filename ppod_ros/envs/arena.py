"""The four Animal-AI-like arenas of the paper, re-created in PyBullet (DESIGN.md section 5).

Tasks (``task=``): ``one_box_easy``, ``one_box_hard``, ``two_boxes_easy``, ``two_boxes_hard``, each
full size (``reduced=False``, 40 x 40 arena, 84 x 84 camera) or reduced (``reduced=True``, 20 x 20
arena, 64 x 64 camera, shorter time limit). ``make_arena(task, reduced)`` is the gymnasium entry
point; the registered ids are ``ppod_ros/OneBoxEasy-v0``, ``ppod_ros/OneBoxEasyMini-v0``, ...

Coordinates. The task table (and Animal-AI) uses x, z horizontal and y up. PyBullet has z up, so
the arena is built in PyBullet's frame with ``X = x``, ``Y = z`` and ``Z = y`` (height): a table
position ``(x, z)`` is the PyBullet point ``(x, z, 0)`` and the top-down picture of the arena with
X to the right and Y up is Animal-AI's aerial view. Everything in ``info`` is in PyBullet's frame;
:func:`to_spec` converts a point back to the table's ``(x, y_up, z)``. Headings (``yaw``) are
PyBullet yaws: radians, counter-clockwise seen from above, 0 along +X.

Geometry (see ``docs/arenas.md`` for the diagram and the numbers per task): walls enclose
``[0, S] x [0, S]``; a row of 2-high blocks is centred on ``Y = S/2``: the *goal block* (the goal
sphere, diameter 3, rests on it), the *other block*, and in ``two_boxes_hard`` a 5 x 2 x 2 pillar in
the middle of the gap; the pink ramp (8 long, 8 deep, 2 high) rises towards -X onto the other block.
Block extents follow from the table: the other block is 4 wide and ends where the ramp's top edge
starts, every gap is ``n_boxes_it_needs * box_width + clearance`` wide (clearance 0.5, Animal-AI's
4.5-wide gap for one 4-wide box), and the goal block spans symmetrically about its table centre
up to the gap. The floor between the blocks *is* the gap: a box (4 x 2 x 4, as high as the
blocks) pushed into it forms a bridge flush with the block tops; an agent that walks off a block
falls to the floor and has to go round to the ramp again. The agent cannot climb a block or a box
from the floor (vertical faces, twice its height), so the ramp and a bridge are the only way to
the goal.

Agent. A box-shaped robot, 1.2 long x 1.0 wide x 1.0 high (0.8 x 0.6 x 0.6 reduced), mass 1,
whose orientation about the horizontal axes is fixed: it never tips, and it falls only when nothing
is left under its footprint. A force-limited velocity controller drives it (forward 10 units/s,
backward 5, turning 240 deg/s, at most 60 units/s^2 of acceleration; reduced: 8, 4, 240 deg/s,
50 units/s^2). It has no friction of its own, so it pushes boxes but can never drag one (no
"surfing" a box across a gap). Over the top of the ramp it keeps to the ground instead of hopping
off the crest (no upward speed is kept once its bottom is at block height: nothing is higher).
Boxes: mass 1.5 (1.0 reduced), friction 1 on the floor, and they keep their orientation (very large
rotational inertia), so a push on a face moves a box along that face's normal, and a pushed box
slides ``v**2 / (2 g)`` after the push stops. Physics: 60 Hz, two sub-steps per *frame*
(1/30 s), 10 solver iterations; an env step is ``frame_skip`` frames (default 2, the paper's).
Time limits count frames, like Animal-AI's ``t`` (1000 frames = 500 env steps at frame-skip 2).

Actions (``Discrete(9)``), Animal-AI's two branches flattened as ``index = 3 * move + turn`` with
``move`` in (none, forward, backward) and ``turn`` in (none, right, left); "right" turns clockwise
seen from above (yaw decreasing). See :data:`ACTION_MEANINGS`.

Observation: the first-person RGB camera, ``uint8 (H, W, 3)``, rendered once per env step with
``pybullet.ER_TINY_RENDERER`` in DIRECT mode (no GUI, no GPU).

Reward: the only reward is reaching the goal (the agent's footprint touches the sphere while it is on
the goal block), which ends the episode (``terminated``) with reward 1, or ``1 - 0.5 * frame /
time_limit`` with ``time_discount=True`` (Animal-AI-like: earlier is better, still one source and
always positive). Running out of frames ends it with ``truncated``.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass, replace

import gymnasium as gym
import numpy as np
import pybullet as p
from gymnasium import spaces

__all__ = [
    "TASKS",
    "ACTION_MEANINGS",
    "N_ACTIONS",
    "ArenaSpec",
    "AgentParams",
    "Cuboid",
    "ArenaEnv",
    "arena_spec",
    "make_arena",
    "parse_task",
    "task_name",
    "to_spec",
    "action_index",
    "action_parts",
]

TASKS = ("one_box_easy", "one_box_hard", "two_boxes_easy", "two_boxes_hard")

MOVES = ("none", "forward", "backward")
TURNS = ("none", "right", "left")
#: index -> (move, turn); index = 3 * move + turn (Animal-AI's ActionFlattener order).
ACTION_MEANINGS: tuple[tuple[str, str], ...] = tuple((m, t) for m in MOVES for t in TURNS)
N_ACTIONS = 9


def action_index(move: int, turn: int) -> int:
    """``move`` 0 none / 1 forward / 2 backward, ``turn`` 0 none / 1 right / 2 left -> action index."""
    return 3 * int(move) + int(turn)


def action_parts(action: int) -> tuple[int, int]:
    """Action index -> ``(move, turn)``."""
    a = int(action)
    if not 0 <= a < N_ACTIONS:
        raise ValueError(f"arena action must be in [0, 9), got {action!r}")
    return divmod(a, 3)


def to_spec(point) -> np.ndarray:
    """PyBullet ``(X, Y, Z)`` (Z up) -> the task table's ``(x, y_up, z)``. Works on ``(..., 3)`` arrays."""
    a = np.asarray(point, dtype=np.float64)
    return a[..., [0, 2, 1]]


def parse_task(name: str) -> tuple[str, bool]:
    """``"one_box_easy_mini"`` -> ``("one_box_easy", True)``; also accepts gymnasium ids' names."""
    n = name.strip()
    reduced = False
    for suffix in ("_mini", "_reduced"):
        if n.endswith(suffix):
            n, reduced = n[: -len(suffix)], True
    if n not in TASKS:
        raise ValueError(f"unknown arena task {name!r}; expected one of {TASKS} (optionally with _mini)")
    return n, reduced


def task_name(task: str, reduced: bool) -> str:
    """``("one_box_easy", True)`` -> ``"one_box_easy_mini"`` (the demo folder name)."""
    return f"{task}_mini" if reduced else task


# ----------------------------------------------------------------------------------------------
# geometry
@dataclass(frozen=True)
class Cuboid:
    """An axis-aligned box ``[x0, x1] x [y0, y1] x [z0, z1]`` in PyBullet's frame (z up)."""

    name: str
    x0: float
    x1: float
    y0: float
    y1: float
    z0: float
    z1: float

    @property
    def center(self) -> tuple[float, float, float]:
        return ((self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2, (self.z0 + self.z1) / 2)

    @property
    def half(self) -> tuple[float, float, float]:
        return ((self.x1 - self.x0) / 2, (self.y1 - self.y0) / 2, (self.z1 - self.z0) / 2)

    def footprint(self) -> tuple[float, float, float, float]:
        return (self.x0, self.x1, self.y0, self.y1)


@dataclass(frozen=True)
class AgentParams:
    half_length: float = 0.6  # along the heading
    half_width: float = 0.5
    half_height: float = 0.5
    mass: float = 1.0
    forward_speed: float = 10.0  # units / s
    backward_speed: float = 5.0
    turn_rate: float = math.radians(240.0)  # rad / s
    max_accel: float = 60.0  # units / s^2, the controller's force limit / mass
    eye_height: float = 0.8  # fraction of the body height, from the bottom
    # The eye sits inside the body, this fraction of half_length behind its front face: driven into
    # a box or a wall the front sinks into it (up to about one physics step of motion, 0.13 in the
    # mini at full speed), and an eye in front of the face (0.01 out, before) was then inside the box,
    # which vanished from the frame while it was pushed (a wall left the frame blank). From
    # inside, the body's own faces are not drawn.
    eye_inset: float = 0.5
    pitch_deg: float = 0.0  # camera tilt (negative: looking down)
    fov_deg: float = 70.0  # vertical field of view

    @property
    def radius(self) -> float:
        """Circumscribed radius of the footprint (clearance when turning on the spot)."""
        return math.hypot(self.half_length, self.half_width)


@dataclass(frozen=True)
class ArenaSpec:
    """Everything that defines one task variant. Lengths in arena units, PyBullet frame."""

    task: str
    reduced: bool
    size: float  # the arena is [0, size] x [0, size]
    wall_height: float
    row_y: float  # centre line of the row of blocks (table z = 20)
    block_height: float
    goal_block: Cuboid
    other_block: Cuboid
    pillar: Cuboid | None
    ramp: Cuboid  # bounding box; the slope rises from (x1, 0) to (x0, height)
    goal_center: tuple[float, float, float]
    goal_radius: float
    box_half: tuple[float, float, float]
    n_boxes: int
    box_candidates: tuple[tuple[float, float], ...]  # spawn positions (x, y)
    box_mode: str  # "fixed" (all candidates, in order) or "choice" (n_boxes distinct of them)
    agent_region: tuple[float, float, float, float]  # x0, x1, y0, y1 of the spawn region
    time_limit: int  # frames
    gaps: tuple[tuple[float, float], ...]  # x-intervals of the row that need bridging
    clearance: float
    agent: AgentParams
    resolution: int
    scale: float
    box_mass: float = 1.5

    @property
    def blocks(self) -> tuple[Cuboid, ...]:
        return tuple(b for b in (self.goal_block, self.other_block, self.pillar) if b is not None)

    @property
    def row_half_depth(self) -> float:
        return (self.goal_block.y1 - self.goal_block.y0) / 2

    @property
    def box_size(self) -> float:
        return 2 * self.box_half[0]

    def static_footprints(self) -> list[tuple[float, float, float, float]]:
        return [b.footprint() for b in self.blocks] + [self.ramp.footprint()]


# The task table of DESIGN.md section 5, in table units (x, z): goal-block x, other-block x,
# ramp x, pillar (x, z) or None, boxes, box mode, agent spawn (x0, x1, z0, z1), time limit.
_CORNERS = ((10.0, 10.0), (10.0, 30.0), (30.0, 10.0), (30.0, 30.0))
_TABLE = {
    "one_box_easy": dict(
        goal_x=13.5,
        other_x=22.0,
        ramp_x=28.0,
        pillar=None,
        n_boxes=1,
        boxes=((17.75, 9.0),),
        box_mode="fixed",
        region=(0.5, 39.5, 0.5, 39.5),
        time_limit=1000,
    ),
    "one_box_hard": dict(
        goal_x=13.5,
        other_x=22.0,
        ramp_x=28.0,
        pillar=None,
        n_boxes=1,
        boxes=_CORNERS,
        box_mode="choice",
        region=(0.5, 39.5, 0.5, 39.5),
        time_limit=1000,
    ),
    "two_boxes_easy": dict(
        goal_x=7.5,
        other_x=22.0,
        ramp_x=28.0,
        pillar=None,
        n_boxes=2,
        boxes=_CORNERS,
        box_mode="choice",
        region=(15.0, 20.0, 0.5, 15.0),
        time_limit=1000,
    ),
    "two_boxes_hard": dict(
        goal_x=6.5,
        other_x=25.0,
        ramp_x=31.0,
        pillar=(16.0, 20.0),
        n_boxes=2,
        boxes=((10.0, 10.0), (10.0, 30.0)),
        box_mode="fixed",
        region=(15.0, 20.0, 5.0, 10.0),
        time_limit=1600,
    ),
}
# Reduced variants: geometry x 0.5 (arena 20 x 20, blocks 1 high, boxes 2 x 1 x 2, ramp 4 x 1 x 4,
# goal diameter 1.5), the same 0.5 clearance in the gaps, a smaller agent, 64 x 64 pixels and these
# time limits (frames).
GOAL_STAND_TOLERANCE = 0.1  # the goal counts only with the robot's bottom this close (x block height) to the top
REDUCED_SCALE = 0.5
REDUCED_TIME_LIMIT = {"one_box_easy": 500, "one_box_hard": 600, "two_boxes_easy": 800, "two_boxes_hard": 900}
REDUCED_AGENT = AgentParams(
    half_length=0.4, half_width=0.3, half_height=0.3, forward_speed=8.0, backward_speed=4.0, max_accel=50.0
)
REDUCED_BOX_MASS = 1.0
CLEARANCE = 0.5
BOX_MASS = 1.5


def arena_spec(task: str, reduced: bool = False, **overrides) -> ArenaSpec:
    """The :class:`ArenaSpec` of ``task`` (full or reduced); ``overrides`` replace fields."""
    task, red2 = parse_task(task)
    reduced = bool(reduced or red2)
    t = _TABLE[task]
    s = REDUCED_SCALE if reduced else 1.0
    size = 40.0 * s
    h = 2.0 * s  # block / box / ramp height
    row_y = 20.0 * s
    half_depth = 2.0 * s  # blocks are 4 deep (table z 18..22)
    box = 4.0 * s
    c = CLEARANCE
    ramp_x0, ramp_x1 = (t["ramp_x"] - 4.0) * s, (t["ramp_x"] + 4.0) * s
    other = Cuboid("other_block", ramp_x0 - box, ramp_x0, row_y - half_depth, row_y + half_depth, 0.0, h)
    assert abs((other.x0 + other.x1) / 2 - t["other_x"] * s) < 1e-9, "other block must meet the ramp"
    pillar = None
    boxes = tuple((x * s, z * s) for x, z in t["boxes"])
    if t["pillar"] is None:
        gaps = ((other.x0 - (t["n_boxes"] * box + c), other.x0),)
        goal_right = gaps[0][0]
        if task == "one_box_easy":  # the box waits right in front of the gap (table x 17.75 = its centre)
            boxes = ((sum(gaps[0]) / 2, boxes[0][1]),)
    else:
        px, pz = t["pillar"][0] * s, t["pillar"][1] * s
        p_right = other.x0 - (box + c)
        p_left = 2 * px - p_right  # symmetric about the table centre: 5 long at full size
        pillar = Cuboid("pillar", p_left, p_right, pz - 1.0 * s, pz + 1.0 * s, 0.0, h)
        gaps = ((p_left - (box + c), p_left), (p_right, other.x0))
        goal_right = gaps[0][0]
    gx = t["goal_x"] * s
    goal_block = Cuboid("goal_block", 2 * gx - goal_right, goal_right, row_y - half_depth, row_y + half_depth, 0.0, h)
    ramp = Cuboid("ramp", ramp_x0, ramp_x1, row_y - 4.0 * s, row_y + 4.0 * s, 0.0, h)
    goal_r = 1.5 * s
    spec = ArenaSpec(
        task=task,
        reduced=reduced,
        size=size,
        wall_height=2.5 * s,
        row_y=row_y,
        block_height=h,
        goal_block=goal_block,
        other_block=other,
        pillar=pillar,
        ramp=ramp,
        goal_center=(gx, row_y, h + goal_r),
        goal_radius=goal_r,
        box_half=(box / 2, box / 2, h / 2),
        n_boxes=t["n_boxes"],
        box_candidates=boxes,
        box_mode=t["box_mode"],
        agent_region=tuple(v * s for v in t["region"]),
        time_limit=REDUCED_TIME_LIMIT[task] if reduced else t["time_limit"],
        gaps=gaps,
        clearance=c,
        agent=REDUCED_AGENT if reduced else AgentParams(),
        resolution=64 if reduced else 84,
        scale=s,
        box_mass=REDUCED_BOX_MASS if reduced else BOX_MASS,
    )
    return replace(spec, **overrides) if overrides else spec


# ----------------------------------------------------------------------------------------------
# colours (RGBA)
#: the first-person camera's version: 2 since 2026-12-22 (the eye inside the body, ``eye_inset``);
#: 1 before (the eye 0.01 in front of the body: a pushed box vanished from the frame). A run
#: trained on one must not be carried on with the other (``bench/arena_benchmark.py`` checks).
CAMERA_VERSION = 2

COLORS = {
    "floor": (0.62, 0.58, 0.52, 1.0),
    "floor_dark": (0.54, 0.50, 0.45, 1.0),
    "wall": (0.45, 0.47, 0.52, 1.0),
    "block": (0.55, 0.72, 0.85, 1.0),
    "pillar": (0.40, 0.58, 0.75, 1.0),
    "ramp": (1.0, 0.0, 1.0, 1.0),
    "box": (0.72, 0.52, 0.30, 1.0),
    "goal": (0.10, 0.85, 0.15, 1.0),
    "agent": (0.15, 0.25, 0.85, 1.0),
}
GRAVITY = 9.81
PHYSICS_HZ = 60
SUBSTEPS_PER_FRAME = 2
FRAME_DT = SUBSTEPS_PER_FRAME / PHYSICS_HZ
BOX_FRICTION = 1.0
_BIG_INERTIA = 1e7


def _floor_texture(tiles: int) -> str:
    """A checkerboard PNG (``tiles`` x ``tiles`` squares), written once to the temp folder."""
    path = os.path.join(tempfile.gettempdir(), f"ppod_ros_floor_{tiles}_v1.png")
    if not os.path.exists(path):
        from PIL import Image

        px = 8
        a = (np.indices((tiles * px, tiles * px)) // px).sum(axis=0) % 2
        c0 = np.array(COLORS["floor"][:3]) * 255
        c1 = np.array(COLORS["floor_dark"][:3]) * 255
        img = np.where(a[..., None] == 0, c0, c1).astype(np.uint8)
        tmp = f"{path}.{os.getpid()}.tmp.png"
        Image.fromarray(img).save(tmp)
        os.replace(tmp, path)
    return path


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def _quat_yaw(q) -> float:
    x, y, z, w = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class ArenaEnv(gym.Env):
    """One arena task as a gymnasium env (see the module docstring).

    Parameters: ``task`` (one of :data:`TASKS`, ``_mini`` suffix = reduced), ``reduced``,
    ``resolution`` (square camera, default 84 full / 64 reduced; or ``(height, width)``),
    ``frame_skip`` (frames per env step, default 2), ``time_limit`` (frames, default per task),
    ``time_discount`` (reward ``1 - 0.5 frame/limit`` instead of 1), ``render_mode``
    (``"rgb_array"``: :meth:`render` returns a third-person view, ``render_size`` pixels).
    Engine knobs (defaults are what the docs and tests describe): ``substeps`` physics steps per
    1/30 s frame (2), ``solver_iterations`` (10), ``floor_texture`` (checkerboard floor),
    ``floor_cells`` (floor mesh subdivision).

    ``reset(options=...)`` accepts ``agent=(x, y, yaw[, z])`` and ``boxes=[(x, y), ...]`` to place
    the objects explicitly (tests, tele-op checks); anything not given is drawn from the task's
    distribution, reproducibly from the seed (whatever the env ran before).

    ``info`` (privileged state, PyBullet frame): ``task``, ``reduced``, ``frame``, ``step``,
    ``agent_pos`` (3,), ``agent_yaw``, ``agent_vel`` (3,), ``box_pos`` (n, 3), ``box_vel`` (n, 3),
    ``goal_pos`` (3,), ``success`` / ``is_success`` (goal reached), ``time_limit``, ``frame_skip``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    # A PyBullet physics client lives in its process only: a pickled copy would point at a client id
    # that does not exist where it is unpickled. ppod train then checkpoints without the running
    # world and restarts the episodes on --resume.
    def __getstate__(self):
        raise TypeError(f"{type(self).__name__} holds a PyBullet client and cannot be pickled")

    def __setstate__(self, state):
        raise TypeError(f"{type(self).__name__} holds a PyBullet client and cannot be unpickled")

    def __init__(
        self,
        task: str = "one_box_easy",
        reduced: bool = False,
        resolution=None,
        frame_skip: int = 2,
        time_limit: int | None = None,
        time_discount: bool = False,
        render_mode: str | None = None,
        render_size: int = 256,
        floor_texture: bool = True,
        substeps: int = SUBSTEPS_PER_FRAME,
        solver_iterations: int = 10,
        floor_cells: int = 4,
    ):
        task, red2 = parse_task(task)
        self.arena = arena_spec(task, reduced or red2)
        if time_limit is not None:
            self.arena = replace(self.arena, time_limit=int(time_limit))
        sp = self.arena
        if resolution is None:
            resolution = sp.resolution
        if isinstance(resolution, (tuple, list)):
            self.height, self.width = int(resolution[0]), int(resolution[1])
        else:
            self.height = self.width = int(resolution)
        if frame_skip < 1:
            raise ValueError("frame_skip must be >= 1")
        self.frame_skip = int(frame_skip)
        self.time_discount = bool(time_discount)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"unsupported render_mode {render_mode!r}")
        self.render_mode = render_mode
        self.render_size = int(render_size)
        self.task = sp.task
        self.reduced = sp.reduced
        self.observation_space = spaces.Box(0, 255, (self.height, self.width, 3), dtype=np.uint8)
        self.action_space = spaces.Discrete(N_ACTIONS)

        self.substeps = int(substeps)
        self.physics_dt = FRAME_DT / self.substeps
        self.solver_iterations = int(solver_iterations)
        self._cid = p.connect(p.DIRECT)
        self._floor_texture = floor_texture
        self._floor_cells = int(floor_cells)
        self._build()
        self._proj = p.computeProjectionMatrixFOV(
            sp.agent.fov_deg, self.width / self.height, 0.02 * sp.scale, 2.0 * sp.size, physicsClientId=self._cid
        )
        self._frame = 0
        self._steps = 0
        self._success = False
        self._done = True

    # -- world ----------------------------------------------------------------------------------
    def _static_box(self, c: Cuboid, color, friction: float = 1.0) -> int:
        cid = self._cid
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=c.half, physicsClientId=cid)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=c.half, rgbaColor=color, physicsClientId=cid)
        body = p.createMultiBody(0, col, vis, c.center, physicsClientId=cid)
        p.changeDynamics(body, -1, lateralFriction=friction, physicsClientId=cid)
        return body

    def _ramp_body(self, r: Cuboid) -> int:
        cid = self._cid
        cx, cy, _ = r.center
        hx, hy = (r.x1 - r.x0) / 2, (r.y1 - r.y0) / 2
        h = r.z1
        # wedge: bottom rectangle, top edge at x = -hx (high end, towards the other block)
        v = {
            "b0": (-hx, -hy, 0),
            "b1": (hx, -hy, 0),
            "b2": (hx, hy, 0),
            "b3": (-hx, hy, 0),
            "t0": (-hx, -hy, h),
            "t3": (-hx, hy, h),
        }
        col = p.createCollisionShape(p.GEOM_MESH, vertices=list(v.values()), physicsClientId=cid)
        faces = [  # outward-facing triangles
            ("b0", "t0", "t3"),
            ("b0", "t3", "b3"),  # high end (-x), vertical
            ("b1", "t3", "t0"),
            ("b1", "b2", "t3"),  # slope
            ("b0", "b1", "t0"),  # side -y
            ("b3", "t3", "b2"),  # side +y
            ("b0", "b3", "b2"),
            ("b0", "b2", "b1"),  # bottom
        ]
        verts, normals, idx = [], [], []
        for f in faces:
            a, b, c = (np.array(v[k], dtype=float) for k in f)
            n = np.cross(b - a, c - a)
            n = n / np.linalg.norm(n)
            for q in (a, b, c):
                idx.append(len(verts))
                verts.append(q.tolist())
                normals.append(n.tolist())
        vis = p.createVisualShape(
            p.GEOM_MESH, vertices=verts, indices=idx, normals=normals, rgbaColor=COLORS["ramp"], physicsClientId=cid
        )
        body = p.createMultiBody(0, col, vis, (cx, cy, 0.0), physicsClientId=cid)
        p.changeDynamics(body, -1, lateralFriction=1.0, physicsClientId=cid)
        return body

    def _build(self) -> None:
        sp, cid = self.arena, self._cid
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0, 0, -GRAVITY, physicsClientId=cid)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.physics_dt,
            numSolverIterations=self.solver_iterations,
            numSubSteps=0,
            physicsClientId=cid,
        )
        S, t = sp.size, 1.0
        # floor: a box for collisions, a textured quad (a 20 x 20 checkerboard) for the camera
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=(S / 2, S / 2, t / 2), physicsClientId=cid)
        # (a few cells rather than one quad: TinyRenderer interpolates texture coordinates affinely)
        n = self._floor_cells
        g = np.linspace(-S / 2, S / 2, n + 1)
        quad = [[float(x), float(y), t / 2] for y in g for x in g]
        uvs = [[i / n, j / n] for j in range(n + 1) for i in range(n + 1)]
        idx = []
        for j in range(n):
            for i in range(n):
                a = j * (n + 1) + i
                idx += [a, a + 1, a + n + 2, a, a + n + 2, a + n + 1]
        vis = p.createVisualShape(
            p.GEOM_MESH,
            vertices=quad,
            indices=idx,
            normals=[[0, 0, 1]] * len(quad),
            uvs=uvs,
            rgbaColor=(1, 1, 1, 1) if self._floor_texture else COLORS["floor"],
            physicsClientId=cid,
        )
        self._floor = p.createMultiBody(0, col, vis, (S / 2, S / 2, -t / 2), physicsClientId=cid)
        p.changeDynamics(self._floor, -1, lateralFriction=1.0, physicsClientId=cid)
        if self._floor_texture:
            tex = p.loadTexture(_floor_texture(20), physicsClientId=cid)
            p.changeVisualShape(self._floor, -1, textureUniqueId=tex, physicsClientId=cid)
        H = sp.wall_height
        for c in (
            Cuboid("wall_w", -t, 0, -t, S + t, 0, H),
            Cuboid("wall_e", S, S + t, -t, S + t, 0, H),
            Cuboid("wall_s", 0, S, -t, 0, 0, H),
            Cuboid("wall_n", 0, S, S, S + t, 0, H),
        ):
            self._static_box(c, COLORS["wall"])
        self._blocks = [self._static_box(b, COLORS["pillar" if b.name == "pillar" else "block"]) for b in sp.blocks]
        self._ramp = self._ramp_body(sp.ramp)
        vis = p.createVisualShape(p.GEOM_SPHERE, radius=sp.goal_radius, rgbaColor=COLORS["goal"], physicsClientId=cid)
        self._goal = p.createMultiBody(0, -1, vis, sp.goal_center, physicsClientId=cid)
        # the moving bodies: made here, and made again at every reset (see _make_movers)
        box_shape = (
            p.createCollisionShape(p.GEOM_BOX, halfExtents=sp.box_half, physicsClientId=cid),
            p.createVisualShape(p.GEOM_BOX, halfExtents=sp.box_half, rgbaColor=COLORS["box"], physicsClientId=cid),
        )
        ag = sp.agent
        he = (ag.half_length, ag.half_width, ag.half_height)
        agent_shape = (
            p.createCollisionShape(p.GEOM_BOX, halfExtents=he, physicsClientId=cid),
            p.createVisualShape(p.GEOM_BOX, halfExtents=he, rgbaColor=COLORS["agent"], physicsClientId=cid),
        )
        self._shapes = (box_shape, agent_shape)
        self._boxes, self._agent = [], None
        self._make_movers()

    def _make_movers(self) -> None:
        """(Re)create the boxes and the agent. Removing a body drops its contact caches (Bullet's
        warm starts), so every episode runs exactly as it would in a fresh env: reset(seed) is
        reproducible whatever ran before."""
        sp, cid = self.arena, self._cid
        for b in self._boxes + ([self._agent] if self._agent is not None else []):
            p.removeBody(b, physicsClientId=cid)
        (bcol, bvis), (acol, avis) = self._shapes
        self._boxes = []
        for i in range(sp.n_boxes):
            b = p.createMultiBody(sp.box_mass, bcol, bvis, (3.0 * i, -10.0, -10.0), physicsClientId=cid)
            p.changeDynamics(
                b,
                -1,
                lateralFriction=BOX_FRICTION,
                linearDamping=0.0,
                angularDamping=0.0,
                localInertiaDiagonal=(_BIG_INERTIA,) * 3,
                restitution=0.0,
                activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING,
                physicsClientId=cid,
            )
            self._boxes.append(b)
        ag = sp.agent
        self._agent = p.createMultiBody(ag.mass, acol, avis, (-10.0, -10.0, -10.0), physicsClientId=cid)
        p.changeDynamics(
            self._agent,
            -1,
            lateralFriction=0.0,
            spinningFriction=0.0,
            rollingFriction=0.0,
            linearDamping=0.0,
            angularDamping=0.0,
            restitution=0.0,
            localInertiaDiagonal=(_BIG_INERTIA,) * 3,
            activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING,
            physicsClientId=cid,
        )

    # -- sampling -------------------------------------------------------------------------------
    def _sample_boxes(self) -> list[tuple[float, float]]:
        sp = self.arena
        if sp.box_mode == "fixed":
            return list(sp.box_candidates[: sp.n_boxes])
        idx = self.np_random.choice(len(sp.box_candidates), size=sp.n_boxes, replace=False)
        return [sp.box_candidates[int(i)] for i in idx]

    def agent_free(self, x: float, y: float, boxes, margin: float = 0.1) -> bool:
        """Whether an agent centred at ``(x, y)`` (any heading) is clear of walls and objects."""
        sp = self.arena
        r = sp.agent.radius + margin
        if not (r <= x <= sp.size - r and r <= y <= sp.size - r):
            return False
        rects = list(sp.static_footprints())
        bx, by = sp.box_half[0], sp.box_half[1]
        rects += [(cx - bx, cx + bx, cy - by, cy + by) for cx, cy in boxes]
        for x0, x1, y0, y1 in rects:
            dx = max(x0 - x, 0.0, x - x1)
            dy = max(y0 - y, 0.0, y - y1)
            if dx * dx + dy * dy < r * r:
                return False
        return True

    def _sample_agent(self, boxes) -> tuple[float, float, float]:
        x0, x1, y0, y1 = self.arena.agent_region
        for _ in range(10_000):
            x = float(self.np_random.uniform(x0, x1))
            y = float(self.np_random.uniform(y0, y1))
            if self.agent_free(x, y, boxes):
                yaw = float(self.np_random.uniform(-math.pi, math.pi))
                return x, y, yaw
        raise RuntimeError(f"{self.task}: no free agent spawn found")

    # -- gymnasium API --------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        sp, cid = self.arena, self._cid
        boxes = options.get("boxes")
        boxes = [tuple(map(float, b[:2])) for b in boxes] if boxes is not None else self._sample_boxes()
        if len(boxes) != sp.n_boxes:
            raise ValueError(f"{self.task} has {sp.n_boxes} boxes, got {len(boxes)} positions")
        agent = options.get("agent")
        agent = tuple(map(float, agent)) if agent is not None else self._sample_agent(boxes)
        self._make_movers()
        for b, (x, y) in zip(self._boxes, boxes):
            p.resetBasePositionAndOrientation(b, (x, y, sp.box_half[2]), (0, 0, 0, 1), physicsClientId=cid)
            p.resetBaseVelocity(b, (0, 0, 0), (0, 0, 0), physicsClientId=cid)
        x, y, yaw = agent[:3]
        z = agent[3] if len(agent) > 3 else sp.agent.half_height
        p.resetBasePositionAndOrientation(self._agent, (x, y, z), _yaw_quat(yaw), physicsClientId=cid)
        p.resetBaseVelocity(self._agent, (0, 0, 0), (0, 0, 0), physicsClientId=cid)
        self._frame = 0
        self._steps = 0
        self._success = False
        self._done = False
        self._last_action = 0
        return self._render_obs(), self._info()

    def _control(self, move: int, turn: int) -> None:
        """One physics sub-step of the force-limited velocity controller."""
        ag, cid = self.arena.agent, self._cid
        pos, orn = p.getBasePositionAndOrientation(self._agent, physicsClientId=cid)
        lin, _ = p.getBaseVelocity(self._agent, physicsClientId=cid)
        yaw = _quat_yaw(orn)
        speed = (0.0, ag.forward_speed, -ag.backward_speed)[move]
        c, s = math.cos(yaw), math.sin(yaw)
        ex, ey = speed * c - lin[0], speed * s - lin[1]
        tau = self.physics_dt
        ax, ay = ex / tau, ey / tau
        a = math.hypot(ax, ay)
        if a > ag.max_accel:
            ax, ay = ax * ag.max_accel / a, ay * ag.max_accel / a
        p.applyExternalForce(
            self._agent, -1, (ag.mass * ax, ag.mass * ay, 0.0), pos, p.WORLD_FRAME, physicsClientId=cid
        )
        w = (0.0, -ag.turn_rate, ag.turn_rate)[turn]
        if lin[2] > 0.0 and pos[2] - ag.half_height >= self.arena.block_height - 0.01:
            # over the top of the ramp: nothing is higher than the blocks, so no upward speed is
            # left to carry on with (the robot keeps to the ground instead of hopping off the crest)
            p.resetBaseVelocity(
                self._agent, linearVelocity=(lin[0], lin[1], 0.0), angularVelocity=(0.0, 0.0, w), physicsClientId=cid
            )
            return
        p.resetBaseVelocity(self._agent, angularVelocity=(0.0, 0.0, w), physicsClientId=cid)

    def _level_agent(self) -> None:
        """Undo any roll/pitch the contacts left (the body never tips)."""
        cid = self._cid
        pos, orn = p.getBasePositionAndOrientation(self._agent, physicsClientId=cid)
        if abs(orn[0]) > 1e-6 or abs(orn[1]) > 1e-6:
            p.resetBasePositionAndOrientation(self._agent, pos, _yaw_quat(_quat_yaw(orn)), physicsClientId=cid)

    def _goal_reached(self) -> bool:
        sp = self.arena
        pos, orn = p.getBasePositionAndOrientation(self._agent, physicsClientId=self._cid)
        gb = sp.goal_block
        if pos[2] - sp.agent.half_height < gb.z1 - GOAL_STAND_TOLERANCE * sp.block_height:
            # not standing on the goal block: on the floor beside it, or in the air over the gap
            # (with a looser 0.25 a reduced one-box robot flew off the other block far enough to
            # touch the sphere from 0.25 below the top, and never needed the box)
            return False
        # distance from the sphere centre to the agent's footprint (an oriented rectangle)
        yaw = _quat_yaw(orn)
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = sp.goal_center[0] - pos[0], sp.goal_center[1] - pos[1]
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        qx = max(abs(lx) - sp.agent.half_length, 0.0)
        qy = max(abs(ly) - sp.agent.half_width, 0.0)
        return qx * qx + qy * qy <= sp.goal_radius**2

    def step(self, action):
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset()")
        move, turn = action_parts(int(np.asarray(action).reshape(-1)[0]))
        self._last_action = 3 * move + turn
        sp, cid = self.arena, self._cid
        reward = 0.0
        terminated = False
        for _ in range(self.frame_skip):
            for _ in range(self.substeps):
                self._control(move, turn)
                p.stepSimulation(physicsClientId=cid)
            self._level_agent()
            self._frame += 1
            if self._goal_reached():
                terminated = True
                self._success = True
                reward = 1.0 - 0.5 * self._frame / sp.time_limit if self.time_discount else 1.0
                break
            if self._frame >= sp.time_limit:
                break
        self._steps += 1
        truncated = (not terminated) and self._frame >= sp.time_limit
        self._done = terminated or truncated
        return self._render_obs(), float(reward), terminated, truncated, self._info()

    # -- observation / info ---------------------------------------------------------------------
    def camera_pose(self):
        """Eye position, target and up vector of the first-person camera."""
        ag = self.arena.agent
        pos, orn = p.getBasePositionAndOrientation(self._agent, physicsClientId=self._cid)
        yaw = _quat_yaw(orn)
        c, s = math.cos(yaw), math.sin(yaw)
        eye_z = pos[2] - ag.half_height + 2 * ag.half_height * ag.eye_height
        ahead = ag.half_length * (1.0 - ag.eye_inset)
        eye = (pos[0] + c * ahead, pos[1] + s * ahead, eye_z)
        pitch = math.radians(ag.pitch_deg)
        cp = math.cos(pitch)
        target = (eye[0] + c * cp, eye[1] + s * cp, eye[2] + math.sin(pitch))
        return eye, target, (0.0, 0.0, 1.0)

    def _render_obs(self) -> np.ndarray:
        eye, target, up = self.camera_pose()
        view = p.computeViewMatrix(eye, target, up, physicsClientId=self._cid)
        _, _, rgba, _, _ = p.getCameraImage(
            self.width,
            self.height,
            view,
            self._proj,
            renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK,
            shadow=0,
            physicsClientId=self._cid,
        )
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(self.height, self.width, 4)
        return np.ascontiguousarray(rgba[..., :3])

    def state(self) -> dict:
        """Privileged state (PyBullet frame): agent pose and velocity, boxes, goal."""
        cid = self._cid
        pos, orn = p.getBasePositionAndOrientation(self._agent, physicsClientId=cid)
        lin, _ = p.getBaseVelocity(self._agent, physicsClientId=cid)
        boxes = np.array(
            [p.getBasePositionAndOrientation(b, physicsClientId=cid)[0] for b in self._boxes], dtype=np.float64
        ).reshape(-1, 3)
        box_vel = np.array(
            [p.getBaseVelocity(b, physicsClientId=cid)[0] for b in self._boxes], dtype=np.float64
        ).reshape(-1, 3)
        return {
            "agent_pos": np.array(pos, dtype=np.float64),
            "agent_yaw": _quat_yaw(orn),
            "agent_vel": np.array(lin, dtype=np.float64),
            "box_pos": boxes,
            "box_vel": box_vel,
            "goal_pos": np.array(self.arena.goal_center, dtype=np.float64),
        }

    def _info(self) -> dict:
        info = self.state()
        info.update(
            task=self.task,
            reduced=self.reduced,
            frame=self._frame,
            step=self._steps,
            time_limit=self.arena.time_limit,
            frame_skip=self.frame_skip,
            success=self._success,
            is_success=self._success,
        )
        return info

    # -- pictures -------------------------------------------------------------------------------
    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self.render_view("chase", self.render_size, self.render_size)

    def render_view(self, view: str = "overview", width: int = 512, height: int = 384, renderer=None) -> np.ndarray:
        """Third-person pictures: ``"overview"`` (the whole arena from a high corner), ``"top"``
        (straight down) or ``"chase"`` (behind and above the agent)."""
        sp, cid = self.arena, self._cid
        S = sp.size
        if view == "top":
            vm = p.computeViewMatrix((S / 2, S / 2, 2.2 * S), (S / 2, S / 2, 0), (0, 1, 0), physicsClientId=cid)
            pm = p.computeProjectionMatrixFOV(30, width / height, 0.1, 4 * S, physicsClientId=cid)
        elif view == "overview":
            vm = p.computeViewMatrix(
                (S * 0.5, -0.45 * S, 0.75 * S), (S * 0.5, S * 0.52, 0), (0, 0, 1), physicsClientId=cid
            )
            pm = p.computeProjectionMatrixFOV(45, width / height, 0.1, 4 * S, physicsClientId=cid)
        elif view == "chase":
            pos, orn = p.getBasePositionAndOrientation(self._agent, physicsClientId=cid)
            yaw = _quat_yaw(orn)
            d = 6.0 * sp.scale
            eye = (pos[0] - d * math.cos(yaw), pos[1] - d * math.sin(yaw), pos[2] + 0.6 * d)
            vm = p.computeViewMatrix(eye, (pos[0], pos[1], pos[2]), (0, 0, 1), physicsClientId=cid)
            pm = p.computeProjectionMatrixFOV(60, width / height, 0.05, 4 * S, physicsClientId=cid)
        else:
            raise ValueError(f"unknown view {view!r}")
        _, _, rgba, _, _ = p.getCameraImage(
            width,
            height,
            vm,
            pm,
            renderer=p.ER_TINY_RENDERER if renderer is None else renderer,
            flags=p.ER_NO_SEGMENTATION_MASK,
            lightDirection=(0.4, -0.6, 1.0),
            shadow=1,
            physicsClientId=cid,
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3].copy()

    def close(self):
        if getattr(self, "_cid", None) is not None and self._cid >= 0:
            try:
                p.disconnect(physicsClientId=self._cid)
            except p.error:
                pass
            self._cid = -1

    def __del__(self):  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass


def make_arena(task: str, reduced: bool = False, **kwargs) -> ArenaEnv:
    """Gymnasium entry point: ``make_arena("two_boxes_hard", reduced=True, resolution=48)``."""
    return ArenaEnv(task=task, reduced=reduced, **kwargs)
