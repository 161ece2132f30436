"""Conversion between the core step protocol (:mod:`ppod_ros.core.protocol`) and ROS 2 messages.

Encoding (the table in docs/ros.md is generated from :mod:`ppod_ros.ros.topics`):

==================  =====================================  ==============================================
topic               type                                   content
==================  =====================================  ==============================================
camera/image_raw    sensor_msgs/msg/Image                  ``rgb8`` HxWx3; ``header.stamp.sec`` = episode
                                                           uid, ``header.stamp.nanosec`` = t,
                                                           ``frame_id`` = ``camera``
state               std_msgs/msg/Float64MultiArray         [uid, t, obs...] (vector observations)
step                std_msgs/msg/Float64MultiArray         [uid, t, reward, terminated, truncated,
                                                           behaviour_logp, a_{t-1}...] (no action at t=0)
action              std_msgs/msg/Float64MultiArray         [uid, t, logp, value, a_t...]
==================  =====================================  ==============================================

The float layouts themselves are pure numpy and live in :mod:`ppod_ros.core.wire` (shared with the
in-process transport); this module only moves them in and out of message objects, fast
(``tobytes`` / ``np.frombuffer``, ``array.array`` for ``Float64MultiArray.data``).

Every decoder validates and raises :class:`MessageError` with a ``kind`` (``encoding``, ``size``,
``nan``, ``range``, ``key``) and a message that says what was wrong, so a node can log each kind
once and drop the message.

The observation and the step record of one step travel on two topics;
:class:`ppod_ros.core.sessions.pairing.StepPairer` joins
them by their key ``(episode, t)``, never by arrival order.
"""

from __future__ import annotations

import array
import math
import struct
from dataclasses import dataclass

import numpy as np

from ppod_ros.core import wire
from ppod_ros.core.protocol import EPISODE_UID_MAX, ActionMsg, StepMsg
from ppod_ros.core.sessions.pairing import StepPairer

IMAGE_ENCODING = wire.IMAGE_ENCODING
IMAGE_FRAME_ID = wire.IMAGE_FRAME_ID
STATE_HEADER = wire.STATE_HEADER  # uid, t
STEP_HEADER = wire.STEP_HEADER  # uid, t, reward, terminated, truncated, logp
ACTION_HEADER = wire.ACTION_HEADER  # uid, t, logp, value


class MessageError(ValueError):
    """A message that cannot be used; ``kind`` groups errors for log-once reporting."""

    def __init__(self, kind: str, detail: str):
        super().__init__(detail)
        self.kind = kind
        self.detail = detail


# --- small helpers --------------------------------------------------------------------------
def _f64(values) -> array.array:
    """A float64 numpy array -> ``array.array('d')`` without a Python-level loop."""
    return array.array("d", np.ascontiguousarray(values, dtype=np.float64).tobytes())


# --- CDR fast path ----------------------------------------------------------------------------
# The nodes publish and subscribe *serialized* messages (rclpy ``raw=True`` / ``publish(bytes)``):
# building and parsing rclpy message objects (a MultiArrayLayout per Float64MultiArray, checked
# field setters) cost more than everything else a node does per step. The bytes on the wire are
# exactly what rclpy would send (checked against ``rclpy.serialization`` in the tests), so any ROS
# tool reads them. Little-endian XCDR1 (what Fast DDS writes); other encodings fall back to rclpy.
_CDR_LE = b"\x00\x01\x00\x00"
_IMAGE_TYPE = None
_F64_TYPE = None


def _pad(off: int, align: int) -> int:
    """``off`` (from the start of the CDR body) rounded up to ``align``."""
    return (off + align - 1) & ~(align - 1)


def encode_f64_cdr(values) -> bytes:
    """A serialized ``std_msgs/Float64MultiArray`` (empty layout) holding ``values``."""
    v = np.ascontiguousarray(values, dtype="<f8").reshape(-1)
    if v.size == 0:
        return _CDR_LE + struct.pack("<IIII", 0, 0, 0, 0)
    return _CDR_LE + struct.pack("<IIII", 0, 0, v.size, 0) + v.tobytes()


def _fallback(buf: bytes, which: str):
    from rclpy.serialization import deserialize_message

    global _IMAGE_TYPE, _F64_TYPE
    if which == "image":
        if _IMAGE_TYPE is None:
            from sensor_msgs.msg import Image as _IMAGE_TYPE
        t = _IMAGE_TYPE
    else:
        if _F64_TYPE is None:
            from std_msgs.msg import Float64MultiArray as _F64_TYPE
        t = _F64_TYPE
    try:
        return deserialize_message(bytes(buf), t)
    except Exception as exc:  # noqa: BLE001
        raise MessageError("encoding", f"cannot deserialize a {which} message: {exc}") from None


def decode_f64_cdr(buf: bytes) -> np.ndarray:
    """The ``data`` of a serialized ``std_msgs/Float64MultiArray`` (a read-only view)."""
    n_buf = len(buf)
    if n_buf < 16 or buf[0] != 0:
        raise MessageError("encoding", f"Float64MultiArray: {n_buf} bytes is not a serialized message")
    if buf[1] != 1:
        return np.frombuffer(_fallback(buf, "f64").data, dtype=np.float64)
    try:
        off = 0  # offsets relative to the body (after the 4-byte encapsulation header)
        (ndim,) = struct.unpack_from("<I", buf, 4)
        off = 4
        for _ in range(ndim):  # MultiArrayDimension: string label, uint32 size, uint32 stride
            (ln,) = struct.unpack_from("<I", buf, 4 + off)
            off = _pad(off + 4 + ln, 4) + 8
        off = _pad(off, 4) + 4  # data_offset
        (n,) = struct.unpack_from("<I", buf, 4 + off)
        off += 4
        if n == 0:
            return np.zeros(0)
        off = _pad(off, 8)
        if 4 + off + 8 * n > n_buf:
            raise MessageError("size", f"Float64MultiArray: {n} values announced, {n_buf - 4 - off} bytes left")
        return np.frombuffer(buf, dtype="<f8", count=n, offset=4 + off)
    except struct.error as exc:
        raise MessageError("encoding", f"Float64MultiArray: truncated message ({exc})") from None


def _cdr_string(s: bytes, off: int) -> tuple[bytes, int]:
    pad = b"\x00" * (_pad(off, 4) - off)
    return pad + struct.pack("<I", len(s) + 1) + s + b"\x00", _pad(off, 4) + 4 + len(s) + 1


def encode_image_cdr(uid: int, t: int, obs: np.ndarray) -> bytes:
    """A serialized ``sensor_msgs/Image`` (rgb8, stamp = (uid, t), frame_id camera)."""
    h, w = int(obs.shape[0]), int(obs.shape[1])
    parts = [_CDR_LE, struct.pack("<iI", int(uid), int(t))]
    off = 8
    b, off = _cdr_string(IMAGE_FRAME_ID.encode(), off)
    parts.append(b)
    parts.append(b"\x00" * (_pad(off, 4) - off))
    off = _pad(off, 4)
    parts.append(struct.pack("<II", h, w))
    off += 8
    b, off = _cdr_string(IMAGE_ENCODING.encode(), off)
    parts.append(b)
    parts.append(b"\x00")  # is_bigendian
    off += 1
    parts.append(b"\x00" * (_pad(off, 4) - off))
    data = obs.tobytes()
    parts.append(struct.pack("<II", 3 * w, len(data)))
    parts.append(data)
    return b"".join(parts)


def decode_image_cdr(buf: bytes):
    """``(sec, nanosec, height, width, encoding, step, data)`` of a serialized ``sensor_msgs/Image``."""
    n_buf = len(buf)
    if n_buf < 32 or buf[0] != 0:
        raise MessageError("encoding", f"Image: {n_buf} bytes is not a serialized message")
    if buf[1] != 1:
        m = _fallback(buf, "image")
        return (m.header.stamp.sec, m.header.stamp.nanosec, m.height, m.width, m.encoding, m.step, m.data)
    try:
        sec, nsec, ln = struct.unpack_from("<iII", buf, 4)
        off = _pad(12 + ln, 4)
        h, w, ln = struct.unpack_from("<III", buf, 4 + off)
        enc = bytes(buf[4 + off + 12 : 4 + off + 12 + ln - 1]).decode(errors="replace")
        off = off + 12 + ln + 1  # + is_bigendian
        off = _pad(off, 4)
        step, n = struct.unpack_from("<II", buf, 4 + off)
        off += 8
        if 4 + off + n > n_buf:
            raise MessageError("size", f"Image: {n} data bytes announced, {n_buf - 4 - off} left")
        return sec, nsec, h, w, enc, step, memoryview(buf)[4 + off : 4 + off + n]
    except struct.error as exc:
        raise MessageError("encoding", f"Image: truncated message ({exc})") from None


def f64_data(msg) -> np.ndarray:
    """The float64 ``data`` of a Float64MultiArray message object or its serialized bytes."""
    if isinstance(msg, (bytes, bytearray, memoryview)):
        return decode_f64_cdr(msg)
    return np.frombuffer(msg.data, dtype=np.float64) if len(msg.data) else np.zeros(0)


def _key_kind(exc: wire.WireError) -> str:
    text = str(exc)
    if "values, the layout needs" in text or "flat vector" in text:
        return "size"
    if "must be 0 or 1" in text:
        return "range"
    return "key"


def _as_f64(msg, what: str, minimum: int) -> np.ndarray:
    a = f64_data(msg)
    if a.size < minimum:
        raise MessageError("size", f"{what}: {a.size} values, need at least {minimum} (the header)")
    if not (math.isfinite(a[0]) and math.isfinite(a[1])):
        raise MessageError("nan", f"{what}: episode uid / t not finite ({a[0]}, {a[1]})")
    return a


def _check_key(uid, t, what: str) -> tuple[int, int]:
    try:
        return wire.check_key(uid, t)
    except wire.WireError as exc:
        raise MessageError("key", f"{what}: {exc}") from None


# --- action space ---------------------------------------------------------------------------
@dataclass(frozen=True)
class ActionSpec:
    """What a valid wire action looks like: ``n`` discrete choices, or a ``dim``-vector."""

    discrete: bool
    dim: int
    n: int = 0
    start: int = 0

    @classmethod
    def from_space(cls, space) -> ActionSpec:
        import gymnasium as gym

        if isinstance(space, gym.spaces.Discrete):
            return cls(True, 1, int(space.n), int(space.start))
        if isinstance(space, gym.spaces.Box):
            return cls(False, int(np.prod(space.shape)))
        raise TypeError(f"unsupported action space {space}")

    def check_values(self, v: list, what: str) -> None:
        """:meth:`check` on a list of Python floats (the decoders' fast path)."""
        if len(v) != self.dim:
            raise MessageError("size", f"{what}: action has {len(v)} values, the action space needs {self.dim}")
        if not _finite(v):
            raise MessageError("nan", f"{what}: action {v} is not finite")
        if self.discrete:
            x = v[0]
            if x != int(x) or not self.start <= int(x) < self.start + self.n:
                raise MessageError(
                    "range",
                    f"{what}: action {x} outside the discrete range {{{self.start}..{self.start + self.n - 1}}}",
                )

    def check(self, a: np.ndarray, what: str) -> np.ndarray:
        if a.size != self.dim:
            raise MessageError("size", f"{what}: action has {a.size} values, the action space needs {self.dim}")
        if not np.all(np.isfinite(a)):
            raise MessageError("nan", f"{what}: action {a.tolist()} is not finite")
        if self.discrete:
            v = float(a[0])
            if v != int(v) or not self.start <= int(v) < self.start + self.n:
                raise MessageError(
                    "range",
                    f"{what}: action {v} outside the discrete range {{{self.start}..{self.start + self.n - 1}}}",
                )
        return a


# --- observation ----------------------------------------------------------------------------
class ObsCodec:
    """Observation <-> message for one observation space (camera image or vector state).

    ``uint8 (H, W, 3)`` observations go out as ``sensor_msgs/Image`` on ``camera/image_raw``,
    1-D float observations as ``Float64MultiArray`` on ``state`` (decoded as float32).
    """

    def __init__(self, shape: tuple[int, ...], dtype=None):
        self.shape = tuple(int(s) for s in shape)
        dtype = np.dtype(dtype if dtype is not None else np.float32)
        if len(self.shape) == 3 and self.shape[2] == 3 and dtype == np.uint8:
            self.kind = "image"
            from sensor_msgs.msg import Image

            self.msg_type = Image
            self.type_name = "sensor_msgs/msg/Image"
            self.topic = "camera/image_raw"
        elif len(self.shape) == 1:
            self.kind = "state"
            from std_msgs.msg import Float64MultiArray

            self.msg_type = Float64MultiArray
            self.type_name = "std_msgs/msg/Float64MultiArray"
            self.topic = "state"
            self.dtype = np.float32
        else:
            raise TypeError(f"observations must be uint8 (H, W, 3) images or 1-D vectors, got {dtype} {self.shape}")

    @classmethod
    def from_space(cls, space) -> ObsCodec:
        return cls(space.shape, space.dtype)

    # encode
    def encode(self, uid: int, t: int, obs: np.ndarray, raw: bool = False):
        """The observation message (serialized bytes with ``raw``)."""
        if self.kind == "image":
            return encode_image(uid, t, obs, self.msg_type, raw=raw)
        obs = np.asarray(obs)
        if obs.size != self.shape[0]:
            raise MessageError("size", f"state: observation has {obs.size} values, expected {self.shape[0]}")
        values = wire.encode_state(uid, t, obs)
        if raw:
            return encode_f64_cdr(values)
        msg = self.msg_type()
        msg.data = _f64(values)
        return msg

    # decode
    def decode(self, msg) -> tuple[int, int, np.ndarray]:
        """``(uid, t, obs)`` from a message object or its serialized bytes."""
        if self.kind == "image":
            return decode_image(msg, self.shape)
        a = _as_f64(msg, "state", STATE_HEADER)
        uid, t = _key(float(a[0]), float(a[1]), "state")
        obs = a[STATE_HEADER:]
        if obs.size != self.shape[0]:
            raise MessageError("size", f"state: observation has {obs.size} values, expected {self.shape[0]}")
        if not np.all(np.isfinite(obs)):
            raise MessageError("nan", f"state: observation of step ({uid}, {t}) is not finite")
        return uid, t, obs.astype(self.dtype)


def encode_image(uid: int, t: int, obs: np.ndarray, msg_type=None, raw: bool = False):
    try:
        obs = wire.check_image(obs)
    except wire.WireError as exc:
        raise MessageError("size", str(exc)) from None
    if raw:
        return encode_image_cdr(uid, t, obs)
    if msg_type is None:
        from sensor_msgs.msg import Image as msg_type
    msg = msg_type()
    msg.header.stamp.sec = int(uid)
    msg.header.stamp.nanosec = int(t)
    msg.header.frame_id = IMAGE_FRAME_ID
    msg.height, msg.width = int(obs.shape[0]), int(obs.shape[1])
    msg.encoding = IMAGE_ENCODING
    msg.is_bigendian = 0
    msg.step = int(obs.shape[1]) * 3
    msg.data = array.array("B", obs.tobytes())
    return msg


def decode_image(msg, shape: tuple[int, ...] | None = None) -> tuple[int, int, np.ndarray]:
    """``(uid, t, obs)`` from an Image message object or its serialized bytes (the image is a
    read-only view of the message buffer)."""
    if isinstance(msg, (bytes, bytearray, memoryview)):
        sec, nsec, h, w, enc, step, data = decode_image_cdr(msg)
    else:
        sec, nsec, h, w, enc, step, data = (
            msg.header.stamp.sec,
            msg.header.stamp.nanosec,
            msg.height,
            msg.width,
            msg.encoding,
            msg.step,
            msg.data,
        )
    if enc != IMAGE_ENCODING:
        raise MessageError("encoding", f"image: encoding '{enc}', expected '{IMAGE_ENCODING}'")
    h, w = int(h), int(w)
    if shape is not None and (h, w) != tuple(shape[:2]):
        raise MessageError("size", f"image: {h}x{w} pixels, expected {shape[0]}x{shape[1]}")
    try:
        img = wire.image_from_bytes(data, h, w, enc, step)
    except wire.WireError as exc:
        raise MessageError("size", f"image: {exc}") from None
    uid, t = _check_key(sec, nsec, "image")
    return uid, t, img


def peek_key(msg, image: bool = False) -> tuple[float, float] | None:
    """The raw ``(uid, t)`` of an observation / step / action message (object or serialized
    bytes; ``image``: bytes of an Image) without decoding the rest (``None`` if it has none);
    used to skip a node's own publications cheaply."""
    try:
        if isinstance(msg, (bytes, bytearray, memoryview)):
            if image:
                return struct.unpack_from("<iI", msg, 4) if msg[1] == 1 else None
            d = decode_f64_cdr(msg)
        elif hasattr(msg, "header"):
            return (msg.header.stamp.sec, msg.header.stamp.nanosec)
        else:
            d = msg.data
    except (MessageError, struct.error, IndexError):
        return None
    return (d[0], d[1]) if len(d) >= 2 else None


# --- step record ----------------------------------------------------------------------------
def encode_step(step: StepMsg, msg_type=None, raw: bool = False):
    """The ``step`` record of a :class:`StepMsg` (its observation goes out separately)."""
    if raw:
        return encode_f64_cdr(wire.encode_step(step))
    if msg_type is None:
        from std_msgs.msg import Float64MultiArray as msg_type
    msg = msg_type()
    msg.data = _f64(wire.encode_step(step))
    return msg


def _key(v0: float, v1: float, what: str) -> tuple[int, int]:
    """Fast path of :func:`wire.check_key` on Python floats (its message on failure)."""
    if 1.0 <= v0 <= EPISODE_UID_MAX and 0.0 <= v1 <= wire.T_MAX and v0 == int(v0) and v1 == int(v1):
        return int(v0), int(v1)
    return _check_key(v0, v1, what)


def _finite(values) -> bool:
    return all(map(math.isfinite, values))


def decode_step(msg, action_spec: ActionSpec | None = None) -> StepMsg:
    """Decode and validate a ``step`` record; the returned :class:`StepMsg` has ``obs=None``
    (:class:`ppod_ros.core.sessions.pairing.StepPairer` joins it with its observation).

    Same layout and checks as :func:`wire.decode_step` plus finiteness, the t = 0 rules and the
    action space; done on Python floats (a step record is a handful of numbers: numpy per-call
    overhead would dominate)."""
    a = _as_f64(msg, "step", STEP_HEADER)
    v = a.tolist()
    uid, t = _key(v[0], v[1], "step")
    reward, term, trunc, logp = v[2], v[3], v[4], v[5]
    if term not in (0.0, 1.0) or trunc not in (0.0, 1.0):
        raise MessageError("range", f"step ({uid}, {t}): terminated/truncated must be 0 or 1, got {[term, trunc]}")
    if not (math.isfinite(reward) and math.isfinite(logp)):
        raise MessageError("nan", f"step ({uid}, {t}): reward {reward} / logp {logp} not finite")
    act = v[STEP_HEADER:]
    if t == 0:
        if act:
            raise MessageError(
                "size", f"step ({uid}, 0): the first step of an episode carries no action, got {len(act)} values"
            )
        if term or trunc:
            raise MessageError("range", f"step ({uid}, 0): an episode cannot end at t = 0")
        action = None
    elif not act:
        raise MessageError("size", f"step ({uid}, {t}): no executed action (only t = 0 has none)")
    else:
        if action_spec is not None:
            action_spec.check_values(act, f"step ({uid}, {t})")
        elif not _finite(act):
            raise MessageError("nan", f"step ({uid}, {t}): action {act} is not finite")
        action = np.array(act, dtype=np.float64)
    return StepMsg(
        episode=uid,
        t=t,
        obs=None,
        reward=reward,
        terminated=term == 1.0,
        truncated=trunc == 1.0,
        action=action,
        logp=logp,
    )


# --- action ---------------------------------------------------------------------------------
def encode_action(msg_in: ActionMsg, msg_type=None, raw: bool = False):
    if raw:
        return encode_f64_cdr(wire.encode_action(msg_in))
    if msg_type is None:
        from std_msgs.msg import Float64MultiArray as msg_type
    msg = msg_type()
    msg.data = _f64(wire.encode_action(msg_in))
    return msg


def decode_action(msg, action_spec: ActionSpec | None = None) -> ActionMsg:
    """Decode and validate an ``action`` message; the layout of :func:`wire.decode_action`, checked
    on Python floats. The value may be NaN (unknown, as in the bags). An answer without action
    values is accepted: it is all the final step of an episode needs, and a source that must
    execute it rejects it (``invalid_action``)."""
    a = _as_f64(msg, "action", ACTION_HEADER)
    v = a.tolist()
    uid, t = _key(v[0], v[1], "action")
    logp, value = v[2], v[3]
    if not math.isfinite(logp):
        raise MessageError("nan", f"action ({uid}, {t}): logp {logp} not finite")
    act = v[ACTION_HEADER:]
    if not act:
        pass  # no action: enough to answer an episode's final step (its value is what counts there)
    elif action_spec is not None:
        action_spec.check_values(act, f"action ({uid}, {t})")
    elif not _finite(act):
        raise MessageError("nan", f"action ({uid}, {t}): action {act} is not finite")
    return ActionMsg(episode=uid, t=t, action=np.array(act, dtype=np.float64), logp=logp, value=value)


def encode_step_pair(codec: ObsCodec, step: StepMsg, raw: bool = False):
    """``(obs_msg, step_msg)`` for one :class:`StepMsg` (serialized bytes with ``raw``)."""
    return codec.encode(step.episode, step.t, step.obs, raw=raw), encode_step(step, raw=raw)


class StepDecoder:
    """A node's input side for one kind of source: decodes each slot's observation and step record
    messages, reports malformed ones through ``reject(kind, detail)`` and returns the complete
    :class:`StepMsg` once both halves of a key are in (:class:`~ppod_ros.core.sessions.pairing.StepPairer`).
    ``skip(slot, episode_uid)`` drops messages before decoding (the replay node's own replays).
    ``max_pending``: unmatched halves kept per slot (see :class:`StepPairer`); the halves travel on
    two topics, and a node that lags behind (the replay node records passively, outside the
    lockstep loop) can see one topic's backlog run ahead of the other's by more than a few keys."""

    def __init__(self, codec: ObsCodec, action_spec: ActionSpec, reject, skip=None, max_pending: int = 8):
        self.codec, self.action_spec, self.reject, self.skip = codec, action_spec, reject, skip
        self.pairer = StepPairer(max_pending)

    def _skipped(self, slot: int, msg, image: bool) -> bool:
        if self.skip is None:
            return False
        key = peek_key(msg, image=image)
        # a non-finite uid is nobody's: it goes on to decoding, which rejects it (int() would raise)
        return key is not None and math.isfinite(key[0]) and self.skip(slot, int(key[0]))

    def obs(self, slot: int, msg) -> StepMsg | None:
        if self._skipped(slot, msg, self.codec.kind == "image"):
            return None
        try:
            uid, t, obs = self.codec.decode(msg)
        except MessageError as exc:
            self.reject(exc.kind, f"slot {slot} {self.codec.topic}: {exc.detail}")
            return None
        return self.pairer.add_obs(slot, uid, t, obs)

    def record(self, slot: int, msg) -> StepMsg | None:
        if self._skipped(slot, msg, False):
            return None
        try:
            rec = decode_step(msg, self.action_spec)
        except MessageError as exc:
            self.reject(exc.kind, f"slot {slot} step: {exc.detail}")
            return None
        return self.pairer.add_record(slot, rec)

    def action(self, slot: int, msg) -> ActionMsg | None:
        try:
            return decode_action(msg, self.action_spec)
        except MessageError as exc:
            self.reject(exc.kind, f"slot {slot} action: {exc.detail}")
            return None
