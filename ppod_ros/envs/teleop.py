"""Scripted tele-operator for the arena tasks, and the ``cmd_vel`` <-> discrete-action mapping.

The tele-operator plays the role of the human demonstrator of the paper: it sees the privileged
state the env puts in ``info`` (agent pose, box poses) and drives the robot with nothing but the 9
discrete actions. Two faces, the same decisions::

    op = ArenaTeleop("one_box_easy", reduced=True)     # or ArenaTeleop.for_env(env)
    obs, info = env.reset(seed=3); op.reset()
    action = op.act(info)                              # discrete index in [0, 9)
    linear_x, angular_z = op.twist(info)               # a geometry_msgs/Twist for cmd_vel

and ``twist_to_action(linear_x, angular_z) == action``: the ROS tele-op path (``sim_node``'s
``cmd_vel`` subscriber) uses :func:`twist_to_action`, so a demonstration recorded through ROS from
:meth:`ArenaTeleop.twist` is the same episode as one recorded in-process from :meth:`act`.

``cmd_vel`` mapping (REP 103: +x forward, +angular.z counter-clockwise = left)::

    linear.x  >  +deadband -> forward      angular.z >  +deadband -> left  (counter-clockwise)
    linear.x  <  -deadband -> backward     angular.z <  -deadband -> right (clockwise)
    otherwise              -> none         otherwise              -> none
    action = 3 * move + turn   (move: none 0, forward 1, backward 2; turn: none 0, right 1, left 2)

with ``deadband = 0.05`` (units/s and rad/s). :func:`action_to_twist` gives the inverse, scaled to
the robot's speeds (full-size arenas: forward 10 units/s, backward 5 units/s, 240 deg/s), so a
joystick's full deflection and the tele-operator's commands read as real velocities. This module
is pure Python (no PyBullet) so that the ROS side can import the mapping on its own.

How it solves the tasks (it replans from the current state at every decision point, so a push that
falls short, overshoots or gets stuck is simply tried again):

1. *Jobs*: for every box the gap needs, first push it along x onto its slot's x (a precise push;
   the slot leaves 0.25 on either side), then along y into the row (a coarse push: any y at which
   the box top covers the path across will do). Boxes keep their orientation and move along the
   normal of the pushed face, so a push is a 1-D problem: drive to a point behind the box on the
   push line, face along it, push while the predicted stopping point ``s + v**2 / (2 mu g)`` is
   short of the target, let the box slide, tap to correct. ``two_boxes_easy`` packs the two boxes
   side by side in the double-width gap; ``two_boxes_hard`` fills the two gaps beside the pillar.
2. *Navigation* between pushes: shortest paths in the visibility graph of the obstacles (blocks,
   pillar, ramp and boxes, inflated by the robot's turning radius), followed with a pure-pursuit
   controller that turns on the spot for large heading errors.
3. *Crossing*: drive to the foot of the ramp, up it and straight across the bridge to the goal,
   along the y that is inside every support; if it falls, it goes back to the ramp.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["twist_to_action", "action_to_twist", "ArenaTeleop", "plan_path", "DEADBAND"]

DEADBAND = 0.05
# the full-size robot's speeds (ppod_ros.envs.arena.AgentParams; a test keeps them equal)
FORWARD_SPEED, BACKWARD_SPEED, TURN_RATE = 10.0, 5.0, math.radians(240.0)
_MOVE_SPEED_SIGN = (0.0, 1.0, -1.0)
_TURN_SIGN = (0.0, -1.0, 1.0)  # right = clockwise = negative angular.z


def twist_to_action(
    linear_x: float, angular_z: float, deadband_linear: float = DEADBAND, deadband_angular: float = DEADBAND
) -> int:
    """``geometry_msgs/Twist`` ``(linear.x, angular.z)`` -> arena action index (see module doc)."""
    lx, az = float(linear_x), float(angular_z)
    if not (math.isfinite(lx) and math.isfinite(az)):
        return 0
    move = 1 if lx > deadband_linear else 2 if lx < -deadband_linear else 0
    turn = 2 if az > deadband_angular else 1 if az < -deadband_angular else 0
    return 3 * move + turn


def action_to_twist(
    action: int,
    forward_speed: float = FORWARD_SPEED,
    backward_speed: float = BACKWARD_SPEED,
    turn_rate: float = TURN_RATE,
) -> tuple[float, float]:
    """Arena action index -> ``(linear.x, angular.z)`` at the robot's speeds (inverse of
    :func:`twist_to_action`)."""
    move, turn = divmod(int(action), 3)
    if not 0 <= move < 3:
        raise ValueError(f"arena action must be in [0, 9), got {action!r}")
    lin = (0.0, forward_speed, -backward_speed)[move]
    ang = (0.0, -turn_rate, turn_rate)[turn]
    return lin, ang


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


# ----------------------------------------------------------------------------------------------
# planning: shortest paths among axis-aligned rectangles
def _seg_hits_rect(p, q, r, eps=1e-7) -> bool:
    """Whether segment p-q passes through the interior of rectangle r = (x0, x1, y0, y1)."""
    x0, x1, y0, y1 = r[0] + eps, r[1] - eps, r[2] + eps, r[3] - eps
    dx, dy = q[0] - p[0], q[1] - p[1]
    t0, t1 = 0.0, 1.0
    for pk, qk in ((-dx, p[0] - x0), (dx, x1 - p[0]), (-dy, p[1] - y0), (dy, y1 - p[1])):
        if abs(pk) < 1e-12:
            if qk < 0:
                return False
        else:
            t = qk / pk
            if pk < 0:
                if t > t1:
                    return False
                t0 = max(t0, t)
            else:
                if t < t0:
                    return False
                t1 = min(t1, t)
    return t1 - t0 > 1e-9


def _inside(pt, r, eps=0.0) -> bool:
    return r[0] - eps < pt[0] < r[1] + eps and r[2] - eps < pt[1] < r[3] + eps


def plan_path(start, goal, rects, bounds) -> list[tuple[float, float]] | None:
    """Shortest obstacle-free polyline from ``start`` to ``goal`` (visibility graph + Dijkstra).

    ``rects``: obstacles ``(x0, x1, y0, y1)`` already inflated by the robot's radius; ``bounds``:
    ``(x0, x1, y0, y1)`` the robot's centre must stay in. Returns the waypoints after ``start``
    (ending with ``goal``), or ``None`` if there is no path.
    """
    bx0, bx1, by0, by1 = bounds
    eps = 0.05
    nodes = [tuple(start), tuple(goal)]
    for r in rects:
        for cx in (r[0] - eps, r[1] + eps):
            for cy in (r[2] - eps, r[3] + eps):
                if bx0 <= cx <= bx1 and by0 <= cy <= by1 and not any(_inside((cx, cy), o) for o in rects):
                    nodes.append((cx, cy))
    n = len(nodes)

    def free(i, j):
        return not any(_seg_hits_rect(nodes[i], nodes[j], r) for r in rects)

    dist = [math.inf] * n
    prev = [-1] * n
    dist[0] = 0.0
    heap = [(0.0, 0)]
    done = [False] * n
    while heap:
        d, i = heapq.heappop(heap)
        if done[i]:
            continue
        done[i] = True
        if i == 1:
            break
        for j in range(1, n):
            if done[j]:
                continue
            w = math.dist(nodes[i], nodes[j])
            if d + w < dist[j] and free(i, j):
                dist[j] = d + w
                prev[j] = i
                heapq.heappush(heap, (dist[j], j))
    if not math.isfinite(dist[1]):
        return None
    path, k = [], 1
    while k != 0:
        path.append(nodes[k])
        k = prev[k]
    return path[::-1]


# ----------------------------------------------------------------------------------------------
@dataclass
class _Job:
    box: int
    axis: int  # 0: push along x, 1: along y
    target: float
    lo: float
    hi: float
    kind: str  # "align" (precise x) or "slot" (into the row)


class ArenaTeleop:
    """Privileged scripted tele-operator for one arena task (see the module docstring)."""

    def __init__(self, task: str, reduced: bool = False, arena=None):
        from .arena import BOX_FRICTION, GRAVITY, arena_spec, parse_task

        if arena is None:
            t, r2 = parse_task(task)
            arena = arena_spec(t, reduced or r2)
        self.arena = arena
        self.task = arena.task
        self.mu_g = BOX_FRICTION * 1.0 * GRAVITY  # box-floor friction x gravity (floor friction 1)
        ag = arena.agent
        self.step_len = ag.forward_speed * 2 / 30.0  # distance of one forward step at full speed
        self.unit = max(arena.scale, 0.6)  # length scale of the manoeuvres
        self.turn_step = ag.turn_rate * 2 / 30.0
        self.inflate = ag.radius + 0.25 * arena.scale + 0.1
        self.box_mass = arena.box_mass
        self.step_time = 2 / 30.0
        self.arc_deg = 50.0 if arena.scale >= 1 else 35.0
        self.reset()

    @classmethod
    def for_env(cls, env) -> ArenaTeleop:
        base = getattr(env, "unwrapped", env)
        op = cls(base.task, base.reduced, arena=base.arena)
        op.step_len = base.arena.agent.forward_speed * base.frame_skip / 30.0
        op.turn_step = base.arena.agent.turn_rate * base.frame_skip / 30.0
        op.step_time = base.frame_skip / 30.0
        return op

    # -- public -----------------------------------------------------------------------------------
    def reset(self) -> None:
        self.jobs: list[_Job] | None = None
        self.phase = "plan"
        self.path: list[tuple[float, float]] = []
        self.path_goal = None
        self.plan_boxes = None
        self.push_dir = 0
        self._last_move = 0
        self._job = None
        self._cross_y = self.arena.row_y
        self.wait = 0
        self.stuck = 0
        self.last_pos = None
        self.history: list[str] = []
        self.backoff = 0

    def twist(self, info: dict) -> tuple[float, float]:
        """The next command as ``(linear.x, angular.z)`` for ``cmd_vel``."""
        ag = self.arena.agent
        return action_to_twist(self.act(info), ag.forward_speed, ag.backward_speed, ag.turn_rate)

    def act(self, info: dict) -> int:
        """The next discrete action (index in ``[0, 9)``) for the state in ``info``."""
        if self.jobs is None:
            self.jobs = self._make_jobs(info)
        a = self._act(info)
        return int(a)

    # -- plan -------------------------------------------------------------------------------------
    def _make_jobs(self, info) -> list[_Job]:
        sp = self.arena
        boxes = np.asarray(info["box_pos"])[:, :2]
        bh = sp.box_half[0]
        tol = 0.12 if sp.n_boxes == 1 or sp.pillar is not None else 0.09
        band = bh - sp.agent.half_width - 0.15 * max(sp.scale, 0.5)
        jobs: list[_Job] = []
        if sp.pillar is not None or sp.n_boxes == 1:
            slots = [(g[0] + g[1]) / 2 for g in sp.gaps]
        else:  # two boxes side by side in one gap: pack them 0.1 from the blocks
            g0, g1 = sp.gaps[0]
            slots = [g0 + bh + 0.1, g1 - bh - 0.1]
        # assign boxes to slots: the cheapest matching (at most 2 x 2)
        order = list(range(sp.n_boxes))
        if sp.n_boxes == 2:
            c_same = abs(boxes[0, 0] - slots[0]) + abs(boxes[1, 0] - slots[1])
            c_swap = abs(boxes[1, 0] - slots[0]) + abs(boxes[0, 0] - slots[1])
            order = [0, 1] if c_same <= c_swap else [1, 0]
        pairs = list(zip(order, slots))
        # do the box nearest to the agent first
        a = np.asarray(info["agent_pos"])[:2]
        pairs.sort(key=lambda bs: float(np.linalg.norm(boxes[bs[0]] - a)))
        for b, sx in pairs:
            jobs.append(_Job(b, 0, sx, sx - tol, sx + tol, "align"))
            jobs.append(_Job(b, 1, sp.row_y, sp.row_y - band, sp.row_y + band, "slot"))
        return jobs

    def _current_job(self, info) -> _Job | None:
        boxes = np.array(info["box_pos"], dtype=float)
        vel = np.asarray(info.get("box_vel", np.zeros_like(boxes)))
        boxes[:, :2] += np.sign(vel[:, :2]) * vel[:, :2] ** 2 / (2 * self.mu_g)  # where they will stop
        for j in self.jobs:
            s = boxes[j.box, j.axis]
            if j.kind == "align":
                # alignment only matters until the box is in the row
                y = boxes[j.box, 1]
                in_row = abs(y - self.arena.row_y) <= (self.arena.box_half[1] + self.arena.row_half_depth)
                slot_job = next(k for k in self.jobs if k.box == j.box and k.kind == "slot")
                if in_row and slot_job.lo <= y <= slot_job.hi and j.lo - 0.2 <= s <= j.hi + 0.2:
                    continue
            if not (j.lo <= s <= j.hi):
                return j
        return None

    # -- geometry helpers -------------------------------------------------------------------------
    def _rest_boxes(self, info) -> np.ndarray:
        """Box positions (x, y) where the boxes will come to rest (sliding ones included)."""
        boxes = np.array(info["box_pos"], dtype=float)[:, :2]
        vel = np.asarray(info.get("box_vel", np.zeros((len(boxes), 3))))[:, :2]
        return boxes + np.sign(vel) * vel**2 / (2 * self.mu_g)

    def _obstacles(self, info, skip_box=None, margin=None) -> list[tuple[float, float, float, float]]:
        sp = self.arena
        m = self.inflate if margin is None else margin
        rects = [(x0 - m, x1 + m, y0 - m, y1 + m) for x0, x1, y0, y1 in sp.static_footprints()]
        bh = sp.box_half[0]
        for i, b in enumerate(self._rest_boxes(info)):
            if i == skip_box:
                continue
            rects.append((b[0] - bh - m, b[0] + bh + m, b[1] - bh - m, b[1] + bh + m))
        return rects

    def _bounds(self):
        r = self.arena.agent.radius + 0.15
        return (r, self.arena.size - r, r, self.arena.size - r)

    @staticmethod
    def _axis_vec(axis: int, d: int) -> np.ndarray:
        v = np.zeros(2)
        v[axis] = d
        return v

    def _on_floor(self, info) -> bool:
        return info["agent_pos"][2] < self.arena.agent.half_height + 0.3 * self.arena.block_height

    # -- low-level control ------------------------------------------------------------------------
    def _turn_to(self, yaw, desired) -> int:
        e = _wrap(desired - yaw)
        if abs(e) <= self.turn_step / 2:
            return 0
        return 2 if e > 0 else 1

    def _drive_to(self, info, target, final=True, tol=None) -> tuple[int, bool]:
        """Pure pursuit towards ``target``; returns (action, arrived)."""
        pos = info["agent_pos"]
        yaw = info["agent_yaw"]
        v = float(np.linalg.norm(info["agent_vel"][:2]))
        dx, dy = target[0] - pos[0], target[1] - pos[1]
        d = math.hypot(dx, dy)
        tol = (0.3 * max(self.arena.scale, 0.6)) if tol is None else tol
        if d < tol:
            return 0, True
        e = _wrap(math.atan2(dy, dx) - yaw)
        acc, dt = self.arena.agent.max_accel, self.step_time
        v_fwd = max(v * math.cos(e), 0.0)
        # distance covered if we press forward now and brake from the next step on
        travel = v_fwd * dt + 0.5 * acc * dt * dt + (v_fwd + acc * dt) ** 2 / (2 * acc)
        turn = 0 if abs(e) <= self.turn_step / 2 else (2 if e > 0 else 1)
        if abs(e) > math.radians(self.arc_deg) or (d < 2.0 * self.unit and abs(e) > math.radians(25)):
            return 3 * 0 + turn, False
        if final and travel > d + tol:
            return turn, False
        return 3 * 1 + turn, False

    def _follow(self, info) -> tuple[int, bool]:
        """Follow self.path; returns (action, reached_end)."""
        pos = info["agent_pos"]
        while len(self.path) > 1 and math.dist(pos[:2], self.path[0]) < 0.9 * max(self.arena.scale, 0.6):
            self.path.pop(0)
        if not self.path:
            return 0, True
        final = len(self.path) == 1
        a, arrived = self._drive_to(info, self.path[0], final=final)
        if arrived:
            self.path.pop(0)
            if not self.path:
                return 0, True
            a, _ = self._drive_to(info, self.path[0], final=len(self.path) == 1)
        return a, False

    def _goto(self, info, goal, skip_box=None) -> tuple[int, bool]:
        """Navigate to ``goal`` avoiding obstacles; returns (action, arrived)."""
        goal = (float(goal[0]), float(goal[1]))
        boxes = self._rest_boxes(info)
        moved = (
            self.plan_boxes is None
            or boxes.shape != self.plan_boxes.shape
            or float(np.abs(boxes - self.plan_boxes).max()) > 0.25 * self.unit
        )
        if self.path_goal is None or math.dist(self.path_goal, goal) > 0.2 or not self.path or moved:
            self.path = self._plan(info, goal, skip_box)
            self.path_goal = goal
            self.plan_boxes = boxes
        a, done = self._follow(info)
        if done:
            self.path_goal = None
        return a, done

    def _escape_point(self, start, rects, bounds):
        """The nearest point from which the robot is clear of every inflated obstacle."""
        for radius in np.arange(0.1, 3.0, 0.1) * self.unit:
            best = None
            for k in range(24):
                ang = 2 * math.pi * k / 24
                c = (start[0] + radius * math.cos(ang), start[1] + radius * math.sin(ang))
                if not (bounds[0] <= c[0] <= bounds[1] and bounds[2] <= c[1] <= bounds[3]):
                    continue
                if any(_inside(c, o) for o in rects):
                    continue
                best = c
                break
            if best is not None:
                return best
        return None

    def _plan(self, info, goal, skip_box=None):
        pos = (float(info["agent_pos"][0]), float(info["agent_pos"][1]))
        rects = self._obstacles(info, skip_box)
        bounds = self._bounds()
        start = pos
        pre = []
        if any(_inside(start, r) for r in rects):
            # inside an inflated obstacle (next to a box, say): first step out of it
            esc = self._escape_point(start, rects, bounds)
            if esc is not None:
                start = esc
                pre = [esc]
        # a goal inside an obstacle: move it out to the nearest free point
        if any(_inside(goal, r) for r in rects):
            esc = self._escape_point(goal, rects, bounds)
            if esc is not None:
                goal = esc
        path = plan_path(start, goal, [r for r in rects if not _inside(start, r)], bounds)
        if path is None:
            return pre + [goal]
        return pre + path

    # -- the state machine ------------------------------------------------------------------------
    def _set(self, phase):
        if phase != self.phase:
            self.history.append(phase)
        self.phase = phase
        self.path = []
        self.path_goal = None

    def _act(self, info) -> int:
        pos = np.asarray(info["agent_pos"])
        # stuck detection (not while deliberately waiting or turning on the spot)
        if self.backoff > 0:
            self.backoff -= 1
            return 3 * 2
        if (
            self.last_pos is not None
            and self.phase in ("goto_push", "goto_ramp")
            and np.linalg.norm(pos[:2] - self.last_pos[:2]) < 0.01
            and self._last_move == 1
        ):
            self.stuck += 1
            if self.stuck > 6:
                self.stuck = 0
                self.backoff = 3
                self.path = []
                self.path_goal = None
                return 3 * 2
        else:
            self.stuck = 0
        self.last_pos = pos.copy()
        a = self._decide(info)
        self._last_move = a // 3
        return a

    def _decide(self, info) -> int:
        sp = self.arena
        pos = np.asarray(info["agent_pos"])
        yaw = float(info["agent_yaw"])
        boxes = np.asarray(info["box_pos"])
        bvel = np.asarray(info.get("box_vel", np.zeros_like(boxes)))

        if self.phase in ("cross", "goto_ramp", "align_ramp"):
            if self._on_floor(info) and self.phase != "cross" and self._current_job(info) is not None:
                self._set("goto_push")  # a box was knocked out of place: put it back first
            else:
                return self._ramp_and_cross(info)
        if self.phase == "retreat":
            a = self._retreat(info)
            if self.phase == "retreat":
                return a

        job = self._current_job(info)
        if job is None:
            if self.phase in ("push", "settle"):
                self._set("retreat")  # back off the box before turning away
                self.wait = 0
                return self._retreat(info)
            # all boxes placed: let them settle, then go
            if np.any(np.abs(bvel[:, :2]) > 0.2):
                return 0
            self._set("goto_ramp")
            return self._ramp_and_cross(info)

        b = boxes[job.box]
        s = b[job.axis]
        # direction of the push
        if self.phase in ("push", "settle") and self._job is not job:
            # the job changed under a push (done, or another box moved): back off first
            self._set("retreat")
            self._job = None
            self.wait = 0
            return self._retreat(info)
        if self.phase not in ("push", "settle") or self._job is not job:
            d = 1 if job.target > s else -1
            self.push_dir = d
            self._job = job
            if self.phase not in ("goto_push", "align_push"):
                self._set("goto_push")
        d = self.push_dir
        axis = job.axis
        bh = sp.box_half[0]
        ag = sp.agent
        stand = bh + ag.half_length + 0.9 * max(sp.scale, 0.6)
        push_yaw = (0.0 if d > 0 else math.pi) if axis == 0 else (math.pi / 2 if d > 0 else -math.pi / 2)
        q = b[:2].copy()
        q[axis] -= d * stand

        if self.phase == "goto_push":
            behind = (b[axis] - d * (bh + ag.half_length)) * d - pos[axis] * d  # robot front to face
            lat = pos[1 - axis] - b[1 - axis]
            if (
                abs(lat) < 0.5 * (bh - ag.half_width)
                and 0.1 * self.unit < behind < 2.0 * self.unit
                and self._on_floor(info)
            ):
                self._set("align_push")
            else:
                a, arrived = self._goto(info, q, skip_box=None)
                if arrived:
                    self._set("align_push")
                else:
                    return a
        if self.phase == "align_push":
            a = self._turn_to(yaw, push_yaw)
            lat = pos[1 - axis] - b[1 - axis]
            if abs(lat) > bh - ag.half_width - 0.1:
                self._set("goto_push")
                return 0
            if a != 0:
                return a
            self._set("push")
        if self.phase == "push":
            contact_gap = (b[axis] - d * (bh + ag.half_length)) * d - pos[axis] * d
            lat = pos[1 - axis] - b[1 - axis]
            if abs(lat) > bh - ag.half_width - 0.05 or contact_gap < -0.3:
                self._set("goto_push")
                return 3 * 2
            v_b = max(float(bvel[job.box, axis]) * d, 0.0)
            v_a = max(float(np.dot(info["agent_vel"][:2], self._axis_vec(axis, d))), 0.0)
            tgt = job.target * d
            margin = 0.3 * (job.hi - job.lo)
            pred_coast, pred_push, ok_far = self._push_predictions(s * d, v_b, v_a, contact_gap, tgt - margin)
            # steer back onto the push line while pushing
            desired = push_yaw - max(-0.35, min(0.35, 0.6 * lat * d * (1 if axis == 0 else -1)))
            turn = self._turn_to(yaw, desired)
            lo_d = job.lo if d > 0 else -job.hi
            at_rest = v_b < 0.02 and v_a < 0.05
            if pred_coast >= tgt - margin or (at_rest and s * d >= lo_d):
                self._set("settle")
                self.wait = 0
                return turn
            if (pred_push <= tgt - margin and ok_far) or at_rest:
                return 3 * 1 + turn  # (at rest: even the gentlest push is the best there is)
            return turn  # coast: a push now would carry the box past the target
        if self.phase == "settle":
            self.wait += 1
            v_box = float(np.abs(bvel[job.box, :2]).max())
            v_ag = float(np.linalg.norm(info["agent_vel"][:2]))
            if (v_box < 0.02 and v_ag < 0.05) or self.wait > 40:
                lo_d = job.lo if d > 0 else -job.hi
                if s * d < lo_d:
                    # short of the target: push again from here if still behind the box
                    contact_gap = (b[axis] - d * (bh + ag.half_length)) * d - pos[axis] * d
                    lat = pos[1 - axis] - b[1 - axis]
                    if contact_gap < 1.5 and abs(lat) < bh - ag.half_width - 0.1:
                        self.phase = "push"
                        return self._decide(info)
                    self._set("goto_push")
                    self._job = None
                    return 0
                # done (or overshot: then the job is re-planned from the other side)
                self._set("retreat")
                self._job = None
                self.wait = 0
                return self._retreat(info)
            return 0
        return 0

    def _push_predictions(self, s, v_b, v_a, gap, goal):
        """Where the box comes to rest (along the push, in the push direction's frame) if the robot
        coasts this step and if it drives forward this step; and whether driving forward now still
        lets it brake to an impact gentle enough for ``goal``. ``s``: box coordinate, ``v_b`` and
        ``v_a``: box and robot speed along the push, ``gap``: robot front to box face."""
        ag = self.arena.agent
        dt, acc = self.step_time, ag.max_accel
        m_a, m_b = ag.mass, self.box_mass
        share = m_a / (m_a + m_b)
        mu_g = self.mu_g
        a_pair = max(m_a * acc - mu_g * m_b, 0.0) / (m_a + m_b)
        gap = max(gap, 0.0)
        rel = max(v_a - v_b, 0.0)  # closing speed (the box decelerates too: ignore, conservative)

        def after_impact(v_imp):
            return max(v_b, share * v_imp + (1 - share) * v_b)

        # coasting: the robot brakes at acc; does it still reach the box?
        v_imp_c = math.sqrt(max(rel * rel - 2 * acc * gap, 0.0))
        v_c = after_impact(v_b + v_imp_c) if v_imp_c > 0 else v_b
        pred_coast = s + v_c * v_c / (2 * mu_g)
        # pushing: the robot accelerates at acc for dt
        reach = rel * dt + 0.5 * acc * dt * dt
        if gap <= reach:
            v_imp_p = min(math.sqrt(rel * rel + 2 * acc * gap), rel + acc * dt)
            v_p = after_impact(v_b + v_imp_p) + a_pair * dt * 0.5
            pred_push = s + 0.5 * (v_b + v_p) * dt + v_p * v_p / (2 * mu_g)
            ok_far = True
        else:
            pred_push = s + v_b * dt + v_b * v_b / (2 * mu_g)
            # after this step the robot is faster; can it still brake to a gentle impact?
            v_next = rel + acc * dt
            gap_next = gap - (rel + 0.5 * acc * dt) * dt
            room = max(goal - pred_push, 0.0)
            v_ok = math.sqrt(2 * mu_g * room) / share * 0.8
            ok_far = v_next * v_next <= v_ok * v_ok + 2 * acc * max(gap_next, 0.0)
        return pred_coast, pred_push, ok_far

    def _retreat(self, info) -> int:
        """Back away from the boxes until the robot can turn on the spot without touching one."""
        sp = self.arena
        pos = np.asarray(info["agent_pos"])
        bh = sp.box_half[0]
        need = sp.agent.radius + 0.1 * max(sp.scale, 0.5)
        self.wait += 1
        for b in np.asarray(info["box_pos"]):
            dx = max(b[0] - bh - pos[0], 0.0, pos[0] - b[0] - bh)
            dy = max(b[1] - bh - pos[1], 0.0, pos[1] - b[1] - bh)
            if math.hypot(dx, dy) < need and self.wait <= 6:
                return 3 * 2
        self._set("goto_push")
        return 0

    def _ramp_and_cross(self, info) -> int:
        sp = self.arena
        pos = np.asarray(info["agent_pos"])
        yaw = float(info["agent_yaw"])
        if self.phase == "goto_ramp":
            boxes = np.asarray(info["box_pos"])
            lo, hi = sp.ramp.y0, sp.ramp.y1
            for c in sp.blocks:
                lo, hi = max(lo, c.y0), min(hi, c.y1)
            for b in boxes:
                if sp.gaps[0][0] - 1 <= b[0] <= sp.gaps[-1][1] + 1:
                    lo, hi = max(lo, b[1] - sp.box_half[1]), min(hi, b[1] + sp.box_half[1])
            self._cross_y = (lo + hi) / 2
            foot = (sp.ramp.x1 + sp.agent.half_length + 0.9 * max(sp.scale, 0.6), self._cross_y)
            if not self._on_floor(info) and pos[0] < sp.ramp.x1:
                self._set("cross")  # already up there
                return self._ramp_and_cross(info)
            ahead = pos[0] - sp.ramp.x1 - sp.agent.half_length
            if not (
                0.1 * self.unit < ahead < 2.0 * self.unit
                and abs(pos[1] - self._cross_y) < 0.25 * (hi - lo)
                and self._on_floor(info)
            ):
                a, arrived = self._goto(info, foot)
                if not arrived:
                    return a
            self.phase = "align_ramp"
        if self.phase == "align_ramp":
            a = self._turn_to(yaw, math.pi)
            if a != 0:
                return a
            self._set("cross")
        if self.phase == "cross":
            if self._on_floor(info) and pos[0] < sp.ramp.x0:
                # fell off: back to the ramp
                self._set("goto_ramp")
                return self._ramp_and_cross(info)
            y = self._cross_y
            lat = pos[1] - y
            desired = math.pi + max(-0.3, min(0.3, 0.8 * lat))  # heading -x, steer towards y
            turn = self._turn_to(yaw, desired)
            return 3 * 1 + turn
        return 0
