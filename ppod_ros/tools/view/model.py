"""The page model of ``ppod view``, without rclpy: everything the page shows and every command it
sends, as plain classes with time passed in (``now``: monotonic seconds; ``wall``: epoch seconds for
the curves' time axis). The rclpy node (:mod:`ppod_ros.tools.view.node`) only goes callback ->
model, and the web server (:mod:`ppod_ros.tools.view.web`) only reads snapshots and forwards the
page's commands. The node and the web server run in two threads, so :class:`ViewModel` takes one
lock around every call.

* camera tiles and state plots: :class:`Tiles`, from ``<slot>/camera/preview`` (or a throttled
  ``camera/image_raw``) and ``<slot>/state``;
* source badges: :func:`parse_badges`, from the replay node's ``/diagnostics`` (``slot<k>/source``,
  ``slot<k>/episode``, ``slot<k>/t``), never from anything the learner receives;
* schedule, buffers and curves: :class:`StackStatus` and :class:`Curves`, from every node's ``/diagnostics``;
* tele-op: :class:`Teleop`, the page's keys (the teleop_twist_keyboard layout of ``ppod demos
  record``) -> ``<slot>/cmd_vel``;
* capture: :class:`CaptureController`, start / stop / keep / discard on
  :class:`ppod_ros.core.sessions.capture.CaptureSession`.

Nothing here is shared with the training path: the view only listens (best effort) and, for a
realtime slot, publishes ``cmd_vel``. Every input from the page is checked here (an unknown slot,
an unknown key, a flood of keys: :class:`Teleop` publishes at most ``max_hz`` twists per slot).
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import threading
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from ppod_ros.core.sessions.capture import KEY_BINDINGS, CaptureSession, DemoWriter, key_to_twist

SOURCE_LABELS = {"live": "live", "dr": "D_R", "dv": "D_V"}
RATE_WINDOW = 5.0  # s of arrivals a tile's frame rate is measured over


# --- JPEG ------------------------------------------------------------------------------------------
def encode_jpeg(rgb: np.ndarray, quality: int = 85) -> bytes:
    """An ``H x W x 3`` uint8 image as JPEG: simplejpeg (libjpeg-turbo) when installed, else Pillow."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    try:
        import simplejpeg
    except ImportError:  # the view extra is not installed: Pillow (a matplotlib dependency) does it
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(rgb, "RGB").save(buf, format="JPEG", quality=quality)
        return buf.getvalue()
    return simplejpeg.encode_jpeg(rgb, quality=quality, colorspace="RGB")


# --- tiles -----------------------------------------------------------------------------------------
@dataclass
class Tile:
    """The latest observation of one slot."""

    slot: int
    kind: str = ""  # 'image' | 'state' | '' (nothing yet)
    seq: int = 0  # observations received
    uid: int = -1
    t: int = -1
    received: float = -math.inf
    rgb: np.ndarray | None = None
    jpeg: bytes | None = None  # the encoding of ``rgb`` (made once per frame, on first demand)
    jpeg_seq: int = -1
    states: deque = field(default_factory=lambda: deque(maxlen=100))  # vector tasks: (t, values)
    arrivals: deque = field(default_factory=lambda: deque(maxlen=256))

    def rate(self, now: float) -> float:
        recent = [a for a in self.arrivals if now - a <= RATE_WINDOW]
        if len(recent) < 2:
            return 0.0
        return (len(recent) - 1) / max(recent[-1] - recent[0], 1e-9)


class Tiles:
    """Per slot: the latest camera frame (JPEG-encoded on demand, once) or the recent state vectors.

    ``due(slot, now)`` is the throttle: an observation is decoded at most ``max_hz`` times per second
    per slot (a ``camera/image_raw`` or ``state`` subscription sees every training step); ``on_image``
    / ``on_state`` reject what they cannot show (a slot out of range, a wrong size or encoding)."""

    def __init__(self, max_slots: int = 256, max_hz: float = 15.0, quality: int = 85):
        self.max_slots, self.quality = int(max_slots), int(quality)
        self.min_dt = 1.0 / max_hz if max_hz > 0 else 0.0
        self.tiles: dict[int, Tile] = {}
        self.rejected = 0
        self._last_take: dict[int, float] = {}

    def due(self, slot: int, now: float) -> bool:
        if now - self._last_take.get(slot, -math.inf) < self.min_dt:
            return False
        self._last_take[slot] = now
        return True

    def _tile(self, slot: int) -> Tile | None:
        if not 0 <= slot < self.max_slots:
            self.rejected += 1
            return None
        return self.tiles.setdefault(slot, Tile(slot))

    def on_image(self, slot: int, uid: int, t: int, height: int, width: int, encoding: str, data, now: float) -> bool:
        tile = self._tile(slot)
        if tile is None:
            return False
        buf = np.frombuffer(data, dtype=np.uint8)
        if encoding != "rgb8" or height <= 0 or width <= 0 or buf.size != height * width * 3:
            self.rejected += 1
            return False
        tile.kind, tile.uid, tile.t, tile.received = "image", int(uid), int(t), float(now)
        tile.rgb = buf.reshape(height, width, 3).copy()
        tile.seq += 1
        tile.arrivals.append(float(now))
        return True

    def on_state(self, slot: int, uid: int, t: int, values, now: float) -> bool:
        tile = self._tile(slot)
        if tile is None:
            return False
        v = [float(x) if math.isfinite(x) else None for x in np.asarray(values, dtype=np.float64).reshape(-1)[:64]]
        tile.kind, tile.uid, tile.t, tile.received = "state", int(uid), int(t), float(now)
        tile.states.append((int(t), v))
        tile.seq += 1
        tile.arrivals.append(float(now))
        return True

    def jpeg(self, slot: int) -> tuple[int, int, int, bytes] | None:
        """``(seq, uid, t, jpeg)`` of the slot's latest frame; encoded once per frame."""
        tile = self.tiles.get(slot)
        if tile is None or tile.rgb is None:
            return None
        if tile.jpeg_seq != tile.seq:
            tile.jpeg, tile.jpeg_seq = encode_jpeg(tile.rgb, self.quality), tile.seq
        assert tile.jpeg is not None
        return tile.seq, tile.uid, tile.t, tile.jpeg

    def snapshot(self, now: float) -> dict[int, dict]:
        out = {}
        for k, tile in sorted(self.tiles.items()):
            d: dict[str, Any] = {
                "kind": tile.kind,
                "seq": tile.seq,
                "episode": tile.uid,
                "t": tile.t,
                "hz": round(tile.rate(now), 2),
                "age": round(now - tile.received, 2) if tile.seq else None,
            }
            if tile.kind == "state":
                d["states"] = [v for _, v in tile.states]
            out[k] = d
        return out


PREVIEW_FRESH = 1.0  # s: a slot whose preview arrived this recently shows the preview while it plays live


class CameraChoice:
    """Which image topic a slot's tile shows (``--camera``). ``auto``: ``camera/preview`` while the
    slot plays live, ``camera/image_raw`` while the replay node serves it a replay (the simulator's
    preview then still shows its own last live frame) or when no preview has come for
    :data:`PREVIEW_FRESH` s; ``preview`` / ``raw``: that topic only (the node subscribes only it)."""

    def __init__(self, badges: Callable[[], Mapping[int, Badge]], mode: str = "auto"):
        self.badges, self.mode = badges, mode
        self._preview_at: dict[int, float] = {}

    def wants_raw(self, slot: int, now: float) -> bool:
        """Whether the node should hold a ``camera/image_raw`` subscription for ``slot`` now: in
        ``auto`` only while the slot replays or has no fresh preview, so that a live slot costs the
        training topics nothing."""
        if self.mode != "auto":
            return self.mode == "raw"
        b = self.badges().get(slot)
        return (b is not None and b.state == "replay") or now - self._preview_at.get(slot, -math.inf) > PREVIEW_FRESH

    def shows(self, slot: int, key: str, now: float) -> bool:
        if self.mode != "auto" or key not in ("camera/preview", "camera/image_raw"):
            return True
        b = self.badges().get(slot)
        replaying = b is not None and b.state == "replay"
        if key == "camera/preview":
            self._preview_at[slot] = now
            return not replaying
        return replaying or now - self._preview_at.get(slot, -math.inf) > PREVIEW_FRESH


# --- diagnostics -------------------------------------------------------------------------------------
def _num(text: str) -> float | None:
    try:
        v = float(text)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def role_of(name: str, values: Mapping[str, str]) -> str:
    """Which node a ``DiagnosticStatus`` comes from, by its keys (a node may be renamed):
    ``replay`` (the schedule, ``rho``), ``learner`` (``fps`` and ``frames``), ``sim`` (``steps_per_s``),
    else ``other``."""
    if "rho" in values and "dr_size" in values:
        return "replay"
    if "fps" in values and "frames" in values:
        return "learner"
    if "steps_per_s" in values:
        return "sim"
    return "other"


@dataclass
class Badge:
    slot: int
    source: str  # 'live' | 'dr' | 'dv' | '' (not decided yet)
    state: str  # the replay session's slot state
    episode: int | None
    t: int

    @property
    def label(self) -> str:
        return SOURCE_LABELS.get(self.source, "—")

    def as_dict(self) -> dict:
        return {"source": self.source, "label": self.label, "state": self.state, "episode": self.episode, "t": self.t}


def parse_badges(values: Mapping[str, str]) -> dict[int, Badge]:
    """The per-slot source badges from the replay node's status values (``slot<k>/source``,
    ``slot<k>/state``, ``slot<k>/episode``, ``slot<k>/t``; see ``ReplaySession.stats``)."""
    out: dict[int, Badge] = {}
    for key, value in values.items():
        if not (key.startswith("slot") and key.endswith("/state")):
            continue
        try:
            k = int(key[4:-6])
        except ValueError:
            continue
        ep = values.get(f"slot{k}/episode", "")
        t = _num(values.get(f"slot{k}/t", "-1"))
        out[k] = Badge(
            k,
            values.get(f"slot{k}/source", ""),
            str(value),
            int(ep) if ep.strip().lstrip("-").isdigit() else None,
            int(t) if t is not None else -1,
        )
    return out


SCHEDULE_KEYS = (
    "rho",
    "phi",
    "dr_size",
    "dv_size",
    "dr_capacity",
    "dv_capacity",
    "n_successes",
    "n_demos",
    "success_rate",
    "mean_return",
    "live_episodes",
    "episodes_live",
    "episodes_dr",
    "episodes_dv",
    "dv_priority_min",
    "dv_priority_max",
)
LEARNER_KEYS = ("frames", "updates", "fps")
REPLAY_CURVES = ("success_rate", "mean_return", "rho", "phi", "dr_size", "dv_size")


class Curves:
    """Bounded time series, each point numbered so a page gets only what it has not seen yet
    (:meth:`since`)."""

    def __init__(self, maxlen: int = 3600):
        self.maxlen = int(maxlen)
        self.series: dict[str, deque] = {}
        self.counter = 0

    def add(self, name: str, wall: float, value: float | None) -> None:
        if value is None or not math.isfinite(value):
            return
        self.counter += 1
        self.series.setdefault(name, deque(maxlen=self.maxlen)).append((self.counter, float(wall), float(value)))

    def since(self, cursor: int) -> dict[str, list[list[float]]]:
        """``{name: [[times...], [values...]]}`` of the points numbered above ``cursor``."""
        out: dict[str, list[list[float]]] = {}
        for name, pts in self.series.items():
            new = [(w, v) for n, w, v in pts if n > cursor]
            if new:
                out[name] = [[w for w, _ in new], [v for _, v in new]]
        return out


class StackStatus:
    """The latest ``/diagnostics`` of every node, the badges, the schedule and the curves."""

    def __init__(self, curves: Curves | None = None):
        self.curves = curves or Curves()
        self.nodes: dict[str, dict] = {}  # status name -> {'role', 'message', 'heard'}
        self.badges: dict[int, Badge] = {}
        self.schedule: dict[str, float | None] = {}
        self.learner: dict[str, float | None] = {}
        self.dv_priorities: list[float | None] = []
        self.replay_heard = -math.inf

    def on_status(self, name: str, message: str, values: Mapping[str, str], now: float, wall: float) -> None:
        role = role_of(name, values)
        self.nodes[name] = {"role": role, "message": str(message)[:200], "heard": float(now)}
        if role == "replay":
            self.replay_heard = float(now)
            self.badges = parse_badges(values)
            self.schedule = {k: _num(values[k]) for k in SCHEDULE_KEYS if k in values}
            try:
                pr = json.loads(values.get("dv_priorities", "[]"))
                self.dv_priorities = [
                    float(p) if isinstance(p, (int, float)) and math.isfinite(p) else None for p in pr
                ][:1000]
            except (ValueError, TypeError):
                self.dv_priorities = []
            for k in REPLAY_CURVES:
                self.curves.add(k, wall, self.schedule.get(k))
        elif role == "learner":
            self.learner = {k: _num(values[k]) for k in LEARNER_KEYS if k in values}
            self.curves.add("fps", wall, self.learner.get("fps"))
            for k, v in values.items():
                if k.startswith("loss/"):
                    self.curves.add(k, wall, _num(v))

    def snapshot(self, now: float) -> dict:
        return {
            "nodes": {n: {**d, "age": round(now - d["heard"], 1)} for n, d in sorted(self.nodes.items())},
            "badges": {k: b.as_dict() for k, b in sorted(self.badges.items())},
            "badges_age": round(now - self.replay_heard, 1) if math.isfinite(self.replay_heard) else None,
            "schedule": self.schedule,
            "learner": self.learner,
            "dv_priorities": self.dv_priorities,
        }


def _place_exclusively(src: Path, dest: Path) -> None:
    """``src`` also at ``dest``, never over an existing file (``FileExistsError``): a hard link, or
    where the filesystem has none (SMB, vboxsf, exFAT) an exclusive copy, removed if it fails."""
    try:
        os.link(src, dest)
        return
    except FileExistsError:
        raise
    except OSError:
        pass
    with open(src, "rb") as fin, open(dest, "xb") as fout:
        try:
            shutil.copyfileobj(fin, fout)
            fout.flush()
            os.fsync(fout.fileno())
        except BaseException:
            fout.close()
            dest.unlink(missing_ok=True)
            raise


# --- tele-op --------------------------------------------------------------------------------------------
#: s without a word from the driving page (its heartbeat comes every ``view.js`` ALIVE_MS, 250 ms)
#: before its held command stops (see :class:`Teleop`)
HOLD_TIMEOUT = 1.5
#: the same for a Foxglove client's twist: its Teleop panel re-sends at ``publishRate``, 1 Hz by
#: default, while a button is held
TWIST_HOLD_TIMEOUT = 3.0


@dataclass
class _Drive:
    client: int
    linear: float = 0.0
    angular: float = 0.0
    last_pub: float = -math.inf
    published: tuple[float, float] | None = None
    released: bool = False
    timeout: float = math.inf  # its command stops after this long without a word


class Teleop:
    """Keys from the page -> ``geometry_msgs/Twist`` for ``<slot>/cmd_vel``, in the layout of
    ``ppod demos record`` (:data:`ppod_ros.core.sessions.capture.KEY_BINDINGS`): a command holds
    until the next key, like teleop_twist_keyboard.

    Only slots in :attr:`drivable` (a realtime ``sim_node`` subscribes their ``cmd_vel``) are driven.
    :meth:`due` is what the node publishes: a new command at once (but at most ``max_hz`` per slot:
    a flood of keys collapses into the latest), the held one every ``1 / rate_hz`` s (the simulator
    drops a ``cmd_vel`` older than ``ros.cmd_vel_timeout``), and one stop when its page goes away
    (:meth:`release`) or falls silent for ``hold_timeout`` s (:meth:`heard`: the page sends a
    heartbeat while it is open), ``twist_hold_timeout`` s for a twist (Foxglove's Teleop panel
    re-sends it while a button is held and sends nothing on release). So a connection that dies
    without a close (a dropped ssh tunnel or Wi-Fi) or a released panel button stops the robot
    within that time, not when the socket times out. One page drives a slot at a time: the last one
    that pressed a key."""

    def __init__(
        self,
        rate_hz: float = 10.0,
        max_hz: float = 30.0,
        speed: float = 1.0,
        turn: float = 1.0,
        hold_timeout: float = HOLD_TIMEOUT,
        twist_hold_timeout: float = TWIST_HOLD_TIMEOUT,
    ):
        if rate_hz <= 0 or max_hz <= 0:
            raise ValueError(f"tele-op rates must be > 0 (rate {rate_hz}, max {max_hz})")
        self.hold_dt = 1.0 / rate_hz
        self.hold_timeout = float(hold_timeout)
        self.heard_at: dict[int, float] = {}  # page or Foxglove client -> when it last sent anything
        self.twist_hold_timeout = float(twist_hold_timeout)
        self.min_dt = 1.0 / max_hz
        self.speed, self.turn = float(speed), float(turn)
        self.drivable: set[int] = set()
        self.drives: dict[int, _Drive] = {}
        self.suspended: set[int] = set()  # slots a capture drives (through its own session)
        self.keys_in = 0
        self.keys_rejected = 0

    def set_drivable(self, slots: set[int]) -> None:
        """The slots a realtime ``sim_node`` subscribes now. A slot that lost its simulator forgets
        its held command: a restarted simulator does not start moving on an old key."""
        self.drivable = set(slots)
        for slot in [k for k in self.drives if k not in self.drivable]:
            del self.drives[slot]

    def heard(self, client: int, now: float) -> None:
        """Page (or Foxglove client) ``client`` sent something at ``now``: its held commands go on."""
        self.heard_at[client] = max(self.heard_at.get(client, -math.inf), now)

    def silent_for(self, client: int | None, now: float) -> float:
        """Seconds since ``client`` last sent anything (``inf``: never, or it went away)."""
        return now - self.heard_at.get(client, -math.inf) if client is not None else math.inf

    def key(self, client: int, slot: int, key: str, now: float) -> str | None:
        """A key press from page ``client`` at ``now``; None if accepted, else why not."""
        self.keys_in += 1
        if slot not in self.drivable:
            self.keys_rejected += 1
            return f"slot {slot} is not drivable (no realtime sim_node subscribes its cmd_vel)"
        tw = key_to_twist(key, self.speed, self.turn) if isinstance(key, str) and len(key) == 1 else None
        if tw is None:
            self.keys_rejected += 1
            return f"key {key!r} is not bound"
        d = self.drives.get(slot)
        if d is None or d.client != client:
            d = self.drives[slot] = _Drive(client, last_pub=d.last_pub if d else -math.inf)
        d.linear, d.angular, d.released, d.timeout = tw[0], tw[1], False, self.hold_timeout
        self.heard(client, now)
        return None

    def twist(self, client: int, slot: int, linear: float, angular: float, now: float) -> str | None:
        """A velocity command (Foxglove's Teleop panel) instead of a key: same rules, values clipped
        to ``[-speed, speed]`` and ``[-turn, turn]``."""
        self.keys_in += 1
        lin, ang = float(linear), float(angular)
        if slot not in self.drivable:
            self.keys_rejected += 1
            return f"slot {slot} is not drivable (no realtime sim_node subscribes its cmd_vel)"
        if not (math.isfinite(lin) and math.isfinite(ang)):
            self.keys_rejected += 1
            return "a twist must be finite"
        d = self.drives.get(slot)
        if d is None or d.client != client:
            d = self.drives[slot] = _Drive(client, last_pub=d.last_pub if d else -math.inf)
        d.linear = min(max(lin, -self.speed), self.speed)
        d.angular = min(max(ang, -self.turn), self.turn)
        d.released, d.timeout = False, self.twist_hold_timeout
        self.heard(client, now)
        return None

    def release(self, client: int) -> None:
        """The page ``client`` is gone (closed tab, hidden tab): its slots get one stop."""
        self.heard_at.pop(client, None)
        for d in self.drives.values():
            if d.client == client:
                d.linear, d.angular, d.released = 0.0, 0.0, True

    def driver(self, slot: int) -> int | None:
        d = self.drives.get(slot)
        return None if d is None or d.released else d.client

    def due(self, now: float) -> list[tuple[int, float, float]]:
        """``(slot, linear.x, angular.z)`` to publish now."""
        out = []
        for slot, d in list(self.drives.items()):
            if slot in self.suspended:
                continue
            if not d.released and self.silent_for(d.client, now) > d.timeout:  # its page fell silent: one stop
                d.linear, d.angular, d.released = 0.0, 0.0, True
            cmd = (d.linear, d.angular)
            since = now - d.last_pub
            if (cmd != d.published and since >= self.min_dt) or since >= self.hold_dt:
                out.append((slot, *cmd))
                d.last_pub, d.published = now, cmd
                if d.released:
                    del self.drives[slot]  # the stop went out; nothing more until a new key
        return out

    def snapshot(self) -> dict:
        return {
            "drivable": sorted(self.drivable),
            "drivers": {k: d.client for k, d in self.drives.items() if not d.released},
            "keys": {k: list(v) for k, v in KEY_BINDINGS.items()},
            "keys_in": self.keys_in,
            "keys_rejected": self.keys_rejected,
        }


# --- capture -------------------------------------------------------------------------------------------
class CaptureRunner(Protocol):
    """One capture on the wire: a :class:`CaptureSession` and the transport that feeds it
    (:class:`ppod_ros.tools.capture.CaptureNode` in the view; a fake in the tests)."""

    capture: CaptureSession

    def spin(self) -> None:
        """Deliver what arrived (steps, reset answers) to :attr:`capture`, without blocking."""

    def close(self) -> None: ...


#: (writer, slot, keys) -> runner; ``keys()`` returns the page's keys since the last call
RunnerFactory = Callable[[DemoWriter, int, Callable[[], str]], CaptureRunner]

IDLE, STARTING, RUNNING, REVIEW = "idle", "starting", "running", "review"
REVIEW_DIR = ".review"


class CaptureController:
    """Start / stop / keep / discard a demonstration from the page, through the capture code of
    ``ppod demos record``: each start runs one :class:`CaptureSession` (``n = 1``) whose
    :class:`DemoWriter` writes the finished episode, success or not, to ``out_dir/.review/``. The
    page then keeps it (moved to the first free ``demo_NNN.mcap`` of ``out_dir``: an existing bag
    is never overwritten) or discards it (deleted). Stop drops the partial episode, like Ctrl-C in
    the terminal. ``out_dir`` loads as a ``demo_dir``: the review folder is not part of it.

    While a capture runs, the page's keys for its slot go to the session (which publishes the held
    twist on every :meth:`tick`, as in the terminal) and :class:`Teleop` leaves that slot alone."""

    def __init__(
        self,
        out_dir: str | Path | None,
        factory: RunnerFactory | None,
        task: str,
        *,
        success_threshold: float = 0.0,
        meta: dict | None = None,
        timeout: float = 30.0,
        log: Callable[[str], None] | None = None,
    ):
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.factory = factory
        self.task, self.success_threshold, self.meta = task, float(success_threshold), dict(meta or {})
        self.timeout = float(timeout)
        self.state = IDLE
        self.slot: int | None = None
        self.runner: CaptureRunner | None = None
        self.staged: Path | None = None
        self.episode: dict | None = None
        self.kept: list[Path] = []
        self.lines: deque[str] = deque(maxlen=50)
        self._keys: deque[str] = deque(maxlen=64)
        self._log = log
        self._pending: tuple[int, DemoWriter] | None = None  # the slot and writer of a capture starting
        self._cancelled = False  # stopped (or its page closed) while it was starting
        self._closed = False

    @property
    def enabled(self) -> bool:
        return self.out_dir is not None and self.factory is not None

    def log(self, text: str) -> None:
        self.lines.append(text)
        if self._log is not None:
            self._log(text)

    def _drain_keys(self) -> str:
        out = "".join(self._keys)
        self._keys.clear()
        return out

    def key(self, key: str) -> None:
        """A key for the running capture (bounded: a flood keeps the latest 64)."""
        if self.state == RUNNING and isinstance(key, str) and len(key) == 1 and key in KEY_BINDINGS:
            self._keys.append(key)

    def start(self, slot: int, now: float, twist: tuple[float, float] = (0.0, 0.0)) -> str | None:
        """Begin a capture on ``slot``, holding ``twist`` (the command the slot was driven with: the
        robot keeps going when recording starts); None if started, else why not. In three steps,
        so that a caller with a lock can leave it for the slow middle one (:class:`ViewModel`):
        :meth:`reserve`, :meth:`build`, :meth:`install`."""
        why = self.reserve(slot)
        return why if why is not None else self.install(self.build(), now, twist)

    def reserve(self, slot: int) -> str | None:
        """The checks and the writer (``out_dir`` must take bags before the episode is driven, or
        it would be lost at its end); the state is then ``starting``. None, else why not."""
        if not self.enabled:
            return "capture needs `ppod view --config CONFIG --out DIR`"
        if self.state != IDLE:
            return f"a capture is {self.state} (slot {self.slot}): stop, keep or discard it first"
        assert self.out_dir is not None
        writer = DemoWriter(
            self.out_dir / REVIEW_DIR,
            self.task,
            keep_failures=True,
            success_threshold=self.success_threshold,
            meta=self.meta,
        )
        try:
            writer.prepare()
        except OSError as exc:
            return f"cannot write demonstrations to {self.out_dir}: {exc}"
        self._pending, self._cancelled = (int(slot), writer), False
        self.slot, self.state, self.episode, self.staged = int(slot), STARTING, None, None
        return None

    def build(self) -> CaptureRunner | Exception:
        """The runner of the reserved capture (its own rclpy context and node: about a second),
        or the exception that stopped it. Touches nothing a page reads: needs no lock."""
        assert self._pending is not None and self.factory is not None
        slot, writer = self._pending
        try:
            return self.factory(writer, slot, self._drain_keys)
        except Exception as exc:  # noqa: BLE001 - reported to the page, the view goes on
            return exc

    def install(self, built: CaptureRunner | Exception, now: float, twist: tuple[float, float]) -> str | None:
        """Run what :meth:`build` gave (state ``running``), or go back to ``idle`` and say why."""
        assert self._pending is not None
        slot, _ = self._pending
        self._pending = None
        if (self._closed or self._cancelled) and not isinstance(built, Exception):
            built.close()  # the view stopped, or the capture was, while the runner was built
            built = RuntimeError("the view is stopping" if self._closed else "stopped while it started")
        if isinstance(built, Exception):
            self.state, self.slot = IDLE, None
            return f"cannot start a capture on slot {slot}: {built}"
        self.runner, self.state = built, RUNNING
        self._keys.clear()
        self.runner.capture.twist = (float(twist[0]), float(twist[1]))
        self.runner.capture.start(now, self.timeout)
        return None

    def hold_stop(self) -> None:
        """The page that drives the capture went away: hold a stop (the episode goes on)."""
        if self.state == RUNNING and self.runner is not None:
            self._keys.clear()
            self.runner.capture.twist = (0.0, 0.0)

    def stop(self) -> str | None:
        if self.state == STARTING:
            self._cancelled = True  # the runner being built is closed when it is ready
            return None
        if self.state == RUNNING and self.runner is not None:
            self.runner.capture.quit = True  # the session drops the partial episode, as on Ctrl-C
            return None
        if self.state == REVIEW:
            return self.discard()
        return "no capture is running"

    def tick(self, now: float) -> None:
        if self.state != RUNNING or self.runner is None:
            return
        self.runner.spin()
        code = self.runner.capture.tick(now)
        if code is None:
            return
        writer = self.runner.capture.writer
        self._close_runner()
        if writer.kept:
            self.staged = writer.kept[-1]
            self.episode = {"path": str(self.staged), **self._info(self.staged)}
            self.state = REVIEW
            self.log(f"episode ready for review: keep or discard ({self.staged.name})")
        else:
            self.state, self.slot = IDLE, None
            self.log("capture ended without an episode" + (f" (exit code {code})" if code else ""))

    @staticmethod
    def _info(path: Path) -> dict:
        """Length, return and success of a written bag, from its metadata (not its messages)."""
        from ppod_ros.io.bags import read_episode_info

        try:
            cd = read_episode_info(path)
            return {
                "steps": int(cd["ppod.length"]),
                "return": float(cd["ppod.return"]),
                "success": cd.get("ppod.success", "").lower() == "true",
            }
        except Exception:  # noqa: BLE001 - the page shows the path; keep/discard still work
            return {}

    def keep(self) -> str | None:
        """Move the staged episode to ``out_dir``'s first free ``demo_NNN.mcap``."""
        if self.state != REVIEW or self.staged is None:
            return "nothing to keep"
        assert self.out_dir is not None
        names = DemoWriter(self.out_dir, self.task)
        while True:
            dest = names.next_path()
            try:
                _place_exclusively(self.staged, dest)
            except FileExistsError:
                continue
            except OSError as exc:
                return f"cannot keep the episode in {self.out_dir}: {exc} (it stays in review)"
            break
        self.staged.unlink()
        self.kept.append(dest)
        self.log(f"kept -> {dest}")
        self._reset()
        return None

    def discard(self) -> str | None:
        if self.state != REVIEW or self.staged is None:
            return "nothing to discard"
        self.staged.unlink(missing_ok=True)
        self.log(f"discarded {self.staged.name}")
        self._reset()
        return None

    def _reset(self) -> None:
        self.state, self.slot, self.staged, self.episode = IDLE, None, None, None

    def _close_runner(self) -> None:
        if self.runner is not None:
            try:
                self.runner.close()
            finally:
                self.runner = None

    def close(self) -> None:
        self._closed = True
        self._close_runner()

    def snapshot(self) -> dict:
        cap = self.runner.capture if self.runner is not None else None
        return {
            "enabled": self.enabled,
            "out_dir": str(self.out_dir) if self.out_dir is not None else None,
            "state": self.state,
            "session_state": cap.state if cap is not None else None,
            "slot": self.slot,
            "t": cap.last_t if cap is not None else None,
            "episode": self.episode,
            "kept": [str(p) for p in self.kept],
            "log": list(self.lines),
        }


# --- graph -------------------------------------------------------------------------------------------------
@dataclass
class Graph:
    """The node and topic panel (like ``ppod node list`` and ``ppod topic list`` / ``hz``)."""

    nodes: list[str] = field(default_factory=list)
    topics: list[dict] = field(default_factory=list)  # {name, types, publishers, subscribers}
    probe: str | None = None  # the topic whose rate is measured
    probe_hz: float | None = None
    probe_window: int = 0
    updated: float = -math.inf


# --- the whole page -----------------------------------------------------------------------------------------
class ViewModel:
    """Everything the page shows, behind one lock (the node's thread and the web thread both call it)."""

    def __init__(
        self,
        tiles: Tiles | None = None,
        status: StackStatus | None = None,
        teleop: Teleop | None = None,
        capture: CaptureController | None = None,
        info: dict | None = None,
    ):
        self.lock = threading.RLock()
        self.tiles = tiles or Tiles()
        self.status = status or StackStatus()
        self.teleop = teleop or Teleop()
        self.capture = capture or CaptureController(None, None, "")
        self.graph = Graph()
        self.capture_client: int | None = None  # the page that started the running capture
        self._starting_client: int | None = None  # the page whose capture is starting
        self.camera = CameraChoice(lambda: self.status.badges)
        self.info = dict(info or {})
        self.bad_commands = 0

    def command(self, client: int, msg: Any, now: float) -> dict | None:
        """One command from page ``client`` (a decoded JSON object); returns an answer for that page
        (``{'type': 'error', ...}`` or ``{'type': 'ok', ...}``), or None. Never raises on bad input."""
        if not isinstance(msg, dict):
            self.bad_commands += 1
            return {"type": "error", "text": "a command is a JSON object"}
        kind = msg.get("type")
        if kind == "capture" and msg.get("action") == "start":
            answer = self.begin_capture(client, msg, now)
            return answer if answer is not None else self.finish_capture(client, now)
        with self.lock:
            self.teleop.heard(client, now)  # any message: the page is there
            try:
                if kind == "alive":
                    return None  # the page's heartbeat
                if kind == "key":
                    return self._key(client, msg, now)
                if kind == "release":
                    self.teleop.release(client)
                    if self.capture_client == client:
                        self.capture.hold_stop()  # the capture goes on, the robot stops
                    if self.capture.state == STARTING and self._starting_client == client:
                        self.capture.stop()  # its page closed while it started: not started at all
                    return None
                if kind == "capture":
                    return self._capture(client, msg, now)
                if kind == "probe":
                    topic = msg.get("topic")
                    if topic is not None and not (isinstance(topic, str) and topic.startswith("/")):
                        raise ValueError("a topic name starts with '/'")
                    topic = None if topic is None else topic[:256]
                    self.graph.probe, self.graph.probe_hz, self.graph.probe_window = topic, None, 0
                    return None
            except (TypeError, ValueError, KeyError) as exc:
                self.bad_commands += 1
                return {"type": "error", "text": f"bad {kind} command: {exc}"}
        self.bad_commands += 1
        return {"type": "error", "text": f"unknown command {str(kind)[:40]!r}"}

    def _key(self, client: int, msg: dict, now: float) -> dict | None:
        slot, key = int(msg["slot"]), msg["key"]
        if self.capture.state == RUNNING and self.capture.slot == slot:
            self.capture_client = client  # the page that drives it now
            self.capture.key(key)
            return None
        why = self.teleop.key(client, slot, key, now)
        return None if why is None else {"type": "error", "text": why}

    def begin_capture(self, client: int, msg: dict, now: float) -> dict | None:
        """The first half of a capture's start, quick: checked and reserved under the lock (state
        ``starting``); None, else the page's error answer. :meth:`finish_capture` builds it without
        the lock (about a second: every page and the node's thread would wait). A Stop meanwhile,
        or the page closing, cancels it. The slot stays with the tele-op until it runs."""
        with self.lock:
            self.teleop.heard(client, now)
            try:
                slot = int(msg["slot"])
            except (TypeError, ValueError, KeyError) as exc:
                self.bad_commands += 1
                return {"type": "error", "text": f"bad capture command: {exc}"}
            if slot not in self.teleop.drivable:
                return {"type": "error", "text": f"slot {slot} is not a realtime sim_node slot: cannot capture"}
            why = self.capture.reserve(slot)
            if why is not None:
                return {"type": "error", "text": why}
            self._starting_client = client
            return None

    def finish_capture(self, client: int, now: float) -> dict:
        """The second half (see :meth:`begin_capture`): the runner built outside the lock, then
        installed under it with the command the slot is driven with at that moment."""
        built = self.capture.build()
        with self.lock:
            self._starting_client = None
            slot = self.capture.slot
            assert slot is not None
            d = self.teleop.drives.get(slot)  # the command the slot is driven with now
            held = (d.linear, d.angular) if d is not None and not d.released else (0.0, 0.0)
            why = self.capture.install(built, now, held)
            if why is not None:
                return {"type": "error", "text": why}
            # the held command moves into the capture session; after it, a new key
            self.teleop.suspended = {slot}
            self.teleop.drives.pop(slot, None)
            self.capture_client = client
            return {"type": "ok", "text": "capture start"}

    def _capture(self, client: int, msg: dict, now: float) -> dict | None:
        action = msg.get("action")
        if action == "stop":
            why = self.capture.stop()
        elif action == "keep":
            why = self.capture.keep()
        elif action == "discard":
            why = self.capture.discard()
        else:
            raise ValueError(f"unknown action {str(action)[:20]!r}")
        return {"type": "error", "text": why} if why else {"type": "ok", "text": f"capture {action}"}

    def tick(self, now: float) -> list[tuple[int, float, float]]:
        """The node's periodic call: runs the capture, returns the twists to publish."""
        with self.lock:
            if (
                self.capture.state == RUNNING
                and self.teleop.silent_for(self.capture_client, now) > self.teleop.hold_timeout
            ):
                self.capture.hold_stop()  # the page that drives it fell silent: the robot stops
            self.capture.tick(now)
            if self.capture.state != RUNNING:
                self.teleop.suspended = set()
            return self.teleop.due(now)

    def snapshot(self, now: float, curves_since: int) -> tuple[dict, int]:
        """The state message for a page, with the curve points numbered above ``curves_since``;
        returns it with the page's new cursor."""
        with self.lock:
            st = self.status.snapshot(now)
            g = self.graph
            msg = {
                "type": "state",
                **st,
                "tiles": self.tiles.snapshot(now),
                "teleop": self.teleop.snapshot(),
                "capture": self.capture.snapshot(),
                "curves": self.status.curves.since(curves_since),
                "graph": {
                    "nodes": g.nodes,
                    "topics": g.topics,
                    "probe": g.probe,
                    "probe_hz": g.probe_hz,
                    "probe_window": g.probe_window,
                },
                "info": self.info,
            }
            return msg, self.status.curves.counter
