"""Wire layouts of the step protocol: the one place that says which number goes where.

Pure numpy, no rclpy: the ROS nodes (:mod:`ppod_ros.ros.codecs`), the in-process transport and the
episode bags (:mod:`ppod_ros.core.episode`) all encode and decode with these helpers, so a bag replayed
with ``ros2 bag play`` is exactly what the learner sees live.

Every per-step quantity travels as a flat ``float64`` vector (``std_msgs/msg/Float64MultiArray.data``,
empty ``layout``) whose first two entries are the step key ``(episode_uid, t)``:

==================  ==================================  ===========================================================
topic (per slot)    type                                content
==================  ==================================  ===========================================================
``camera/image_raw`` ``sensor_msgs/msg/Image``          observation s_t of camera tasks: ``rgb8``, H x W x 3,
                                                        ``step`` = 3 W, ``header.stamp.sec`` = episode uid,
                                                        ``header.stamp.nanosec`` = t, ``header.frame_id`` = ``camera``
``state``           ``std_msgs/msg/Float64MultiArray``  observation s_t of vector tasks:
                                                        ``[uid, t, obs_0 .. obs_{D-1}]``
``step``            ``std_msgs/msg/Float64MultiArray``  step record of s_t: ``[uid, t, reward r_t, terminated,
                                                        truncated, behaviour_logp, a_{t-1} ...]``; flags 0/1;
                                                        no action entries at t = 0; replays report logp 0
``action``          ``std_msgs/msg/Float64MultiArray``  learner -> source, answer to step (uid, t):
                                                        ``[uid, t, logp, value V(s_t), a_t ...]``
==================  ==================================  ===========================================================

Actions are 1-D float64 vectors (a discrete action is one entry, its index). ``uid`` lies in
``[1, 2**31)`` and ``t`` in ``[0, 10**9)`` (``builtin_interfaces/Time.nanosec`` must stay below 1e9);
both are exact in float64. :func:`markdown_table` prints the table above for the README.
"""

from __future__ import annotations

import numpy as np

from ppod_ros.core.protocol import EPISODE_UID_MAX, ActionMsg, StepMsg

# --- topics and types ----------------------------------------------------------------------
TOPIC_IMAGE = "camera/image_raw"
TOPIC_STATE = "state"
TOPIC_STEP = "step"
TOPIC_ACTION = "action"

MSGTYPE_IMAGE = "sensor_msgs/msg/Image"
MSGTYPE_FLOAT_ARRAY = "std_msgs/msg/Float64MultiArray"

TOPIC_TYPES = {
    TOPIC_IMAGE: MSGTYPE_IMAGE,
    TOPIC_STATE: MSGTYPE_FLOAT_ARRAY,
    TOPIC_STEP: MSGTYPE_FLOAT_ARRAY,
    TOPIC_ACTION: MSGTYPE_FLOAT_ARRAY,
}

IMAGE_ENCODING = "rgb8"
IMAGE_FRAME_ID = "camera"

# --- float layouts: the fixed header fields, then the variable tail -------------------------
STATE_FIELDS = ("episode", "t")  # then obs...
STEP_FIELDS = ("episode", "t", "reward", "terminated", "truncated", "logp")  # then a_{t-1}...
ACTION_FIELDS = ("episode", "t", "logp", "value")  # then a_t...

STATE_HEADER = len(STATE_FIELDS)
STEP_HEADER = len(STEP_FIELDS)
ACTION_HEADER = len(ACTION_FIELDS)

#: index of each named field, per layout: ``STEP_INDEX['reward'] == 2``
STATE_INDEX = {k: i for i, k in enumerate(STATE_FIELDS)}
STEP_INDEX = {k: i for i, k in enumerate(STEP_FIELDS)}
ACTION_INDEX = {k: i for i, k in enumerate(ACTION_FIELDS)}

T_MAX = 10**9 - 1  # builtin_interfaces/Time.nanosec < 1e9

#: (topic, type, direction, layout) rows for the README table
WIRE_TABLE = (
    (
        TOPIC_IMAGE,
        MSGTYPE_IMAGE,
        "source -> learner",
        f"`{IMAGE_ENCODING}` H x W x 3, `header.stamp.sec` = episode uid, `header.stamp.nanosec` = t, "
        f"`header.frame_id` = `{IMAGE_FRAME_ID}`",
    ),
    (TOPIC_STATE, MSGTYPE_FLOAT_ARRAY, "source -> learner", "`data` = [episode_uid, t, obs_0, ..., obs_{D-1}]"),
    (
        TOPIC_STEP,
        MSGTYPE_FLOAT_ARRAY,
        "source -> learner",
        "`data` = [episode_uid, t, reward r_t, terminated, truncated, behaviour_logp, a_{t-1}...]; "
        "flags 0/1; no action entries at t = 0; replays report logp 0",
    ),
    (TOPIC_ACTION, MSGTYPE_FLOAT_ARRAY, "learner -> source", "`data` = [episode_uid, t, logp, value V(s_t), a_t...]"),
)


class WireError(ValueError):
    """A float vector that does not follow its layout."""


def markdown_table() -> str:
    """The wire layout as a Markdown table (for the README)."""
    lines = ["| topic | type | direction | layout |", "|---|---|---|---|"]
    lines += [f"| `{t}` | `{ty}` | {d} | {lay} |" for t, ty, d, lay in WIRE_TABLE]
    return "\n".join(lines)


# --- keys ------------------------------------------------------------------------------------
def check_key(episode, t) -> tuple[int, int]:
    """Validate a step key given as numbers (float or int); returns it as ``(int, int)``."""
    try:
        fe, ft = float(episode), float(t)
    except (TypeError, ValueError):
        raise WireError(f"step key ({episode!r}, {t!r}) is not numeric") from None
    if not (np.isfinite(fe) and np.isfinite(ft)) or fe != int(fe) or ft != int(ft):
        raise WireError(f"step key ({episode}, {t}) is not a pair of integers")
    ie, it = int(fe), int(ft)
    if not 1 <= ie <= EPISODE_UID_MAX:
        raise WireError(f"episode uid {ie} outside [1, {EPISODE_UID_MAX}]")
    if not 0 <= it <= T_MAX:
        raise WireError(f"step index t = {it} outside [0, {T_MAX}]")
    return ie, it


def stamp_from_key(episode: int, t: int) -> tuple[int, int]:
    """The ``(sec, nanosec)`` of an Image ``header.stamp`` for step ``(episode, t)``."""
    return check_key(episode, t)


def key_from_stamp(sec: int, nanosec: int) -> tuple[int, int]:
    """The step key carried by an Image ``header.stamp``."""
    return check_key(sec, nanosec)


def _as_vector(data, header: int, what: str) -> np.ndarray:
    arr = np.asarray(data, dtype=np.float64)
    if arr.ndim != 1:
        raise WireError(f"{what}: expected a flat vector, got shape {arr.shape}")
    if arr.size < header:
        raise WireError(f"{what}: {arr.size} values, the layout needs at least {header}")
    return arr


# --- step record -----------------------------------------------------------------------------
def encode_step_fields(
    episode: int, t: int, reward: float, terminated: bool, truncated: bool, logp: float, action=None
) -> np.ndarray:
    """``[uid, t, reward, terminated, truncated, logp, action...]`` as float64."""
    act = np.zeros(0) if action is None else np.asarray(action, dtype=np.float64).reshape(-1)
    out = np.empty(STEP_HEADER + act.size, dtype=np.float64)
    out[0], out[1], out[2] = episode, t, reward
    out[3], out[4], out[5] = float(bool(terminated)), float(bool(truncated)), logp
    out[STEP_HEADER:] = act
    return out


def encode_step(msg: StepMsg) -> np.ndarray:
    """The ``step`` topic's data for a :class:`StepMsg` (the observation travels separately)."""
    return encode_step_fields(msg.episode, msg.t, msg.reward, msg.terminated, msg.truncated, msg.logp, msg.action)


def decode_step(data, obs=None) -> StepMsg:
    """A :class:`StepMsg` from ``step`` data (plus the observation, if already paired).

    An empty action tail decodes as ``action=None`` (the t = 0 convention).
    """
    arr = _as_vector(data, STEP_HEADER, "step record")
    uid, t = check_key(arr[0], arr[1])
    flags = arr[3:5]
    if not np.all((flags == 0.0) | (flags == 1.0)):
        raise WireError(f"step record ({uid}, {t}): terminated/truncated must be 0 or 1, got {flags.tolist()}")
    action = arr[STEP_HEADER:].copy() if arr.size > STEP_HEADER else None
    return StepMsg(
        episode=uid,
        t=t,
        obs=obs,
        reward=float(arr[2]),
        terminated=bool(arr[3]),
        truncated=bool(arr[4]),
        action=action,
        logp=float(arr[5]),
    )


# --- action --------------------------------------------------------------------------------
def encode_action_fields(episode: int, t: int, logp: float, value: float, action=None) -> np.ndarray:
    """``[uid, t, logp, value, action...]`` as float64."""
    act = np.zeros(0) if action is None else np.asarray(action, dtype=np.float64).reshape(-1)
    out = np.empty(ACTION_HEADER + act.size, dtype=np.float64)
    out[0], out[1], out[2], out[3] = episode, t, logp, value
    out[ACTION_HEADER:] = act
    return out


def encode_action(msg: ActionMsg) -> np.ndarray:
    return encode_action_fields(msg.episode, msg.t, msg.logp, msg.value, msg.action)


def decode_action(data) -> ActionMsg:
    arr = _as_vector(data, ACTION_HEADER, "action")
    uid, t = check_key(arr[0], arr[1])
    return ActionMsg(episode=uid, t=t, action=arr[ACTION_HEADER:].copy(), logp=float(arr[2]), value=float(arr[3]))


# --- vector observation ------------------------------------------------------------------------
def encode_state(episode: int, t: int, obs) -> np.ndarray:
    """``[uid, t, obs...]`` as float64 (float32 observations convert exactly)."""
    o = np.asarray(obs).reshape(-1)
    out = np.empty(STATE_HEADER + o.size, dtype=np.float64)
    out[0], out[1] = episode, t
    out[STATE_HEADER:] = o
    return out


def decode_state(data, dtype=np.float32) -> tuple[int, int, np.ndarray]:
    """``(uid, t, obs)`` from ``state`` data; ``obs`` is cast to ``dtype`` (protocol: float32)."""
    arr = _as_vector(data, STATE_HEADER, "state")
    uid, t = check_key(arr[0], arr[1])
    return uid, t, arr[STATE_HEADER:].astype(dtype, copy=True)


# --- image observation -------------------------------------------------------------------------
def check_image(obs) -> np.ndarray:
    """Validate a camera observation (``uint8 (H, W, 3)``) and return it C-contiguous."""
    o = np.asarray(obs)
    if o.dtype != np.uint8 or o.ndim != 3 or o.shape[2] != 3:
        raise WireError(f"camera observation must be uint8 (H, W, 3), got {o.dtype} {o.shape}")
    return np.ascontiguousarray(o)


def image_from_bytes(
    data, height: int, width: int, encoding: str = IMAGE_ENCODING, step: int | None = None
) -> np.ndarray:
    """``uint8 (H, W, 3)`` from an Image's ``data`` (rows of ``step`` bytes, padding dropped)."""
    if encoding != IMAGE_ENCODING:
        raise WireError(f"image encoding '{encoding}', expected '{IMAGE_ENCODING}'")
    buf = np.frombuffer(data, dtype=np.uint8)  # bytes, memoryview, array.array or ndarray
    row = 3 * width
    step = row if step is None else int(step)
    if step < row or buf.size != step * height:
        raise WireError(f"image data has {buf.size} bytes, expected {height} rows of {step} >= {row}")
    img = buf.reshape(height, step)[:, :row].reshape(height, width, 3)
    return img
