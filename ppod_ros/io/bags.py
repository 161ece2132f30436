"""Episode bags: one rosbag2 MCAP bag per episode (DESIGN.md §6).

An :class:`Episode` holds ``s_0 .. s_T`` and the ``T`` transitions between them. On disk it is one
rosbag2 bag in MCAP storage, written and read with the ``rosbags`` library (no ROS install needed;
``ros2 bag`` and Foxglove open it). The recorded topics are exactly the step topics of one env slot,
encoded as in :mod:`ppod_ros.core.wire`, so playing the bag back is replaying the episode:

* ``camera/image_raw`` (``sensor_msgs/msg/Image``, ``rgb8``) or ``state``
  (``std_msgs/msg/Float64MultiArray``) : ``s_t`` for t = 0..T;
* ``step`` : the step record of ``s_t`` for t = 0..T, ``[uid, t, r_t, terminated, truncated,
  behaviour_logp, a_{t-1}...]`` (no action at t = 0);
* ``action`` : the learner's answer for t = 0..T, ``[uid, t, logp, V(s_t), a_t...]``; this is
  where the values are kept (the answer to ``s_T`` carries ``V(s_T)`` and no action).

With ``uid`` the bag's episode uid (custom data ``ppod.episode_uid``), message ``k`` of step ``t``
(obs, step, action = 0, 1, 2) is stamped ``start_ns + t * step_ns + k``: strictly monotonic.

Metadata lives in the bag's ``custom_data`` (``metadata.yaml`` and the MCAP's own ``rosbag2``
metadata record, so a bare ``.mcap`` file is self-contained): ``ppod.format_version``,
``ppod.task``, ``ppod.seed``, ``ppod.success``, ``ppod.return``, ``ppod.length``, ``ppod.source``,
``ppod.episode_uid``, ``ppod.obs_topic``, ``ppod.obs_dtype``, ``ppod.step_ns``, ``ppod.meta`` (the
whole ``meta`` dict as JSON, so it round-trips exactly; values JSON cannot hold are stored as their
``str``) and ``ppod.checksum`` (CRC-32 of every message payload in bag order, then of ``ppod.meta``:
rosbags does not check MCAP chunk CRCs, this catches overwritten bytes).

A path ending in ``.mcap`` is written as a single MCAP file (the rosbag2 metadata inside it); any
other path as a bag directory (``metadata.yaml`` + one ``.mcap``). Writes are atomic (temp + rename).
:func:`read_episode` reads either form and raises :class:`EpisodeFileError` naming the file and the
problem for anything it cannot turn into a valid episode.

The :class:`~ppod_ros.core.episode.Episode` type and its recorder live in :mod:`ppod_ros.core.episode`.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import shutil
import struct
import time
import zlib
from pathlib import Path

import numpy as np

from ppod_ros.core import wire
from ppod_ros.core.episode import Episode, validate_episode
from ppod_ros.core.protocol import new_episode_uid
from ppod_ros.io.files import fsync_path

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
ROSBAG2_VERSION = 9  # the rosbag2 metadata version Jazzy writes
MCAP_MAGIC = b"\x89MCAP0\r\n"
DEFAULT_STEP_NS = 50_000_000  # 20 Hz between steps in bag time

META_KEYS = ("task", "seed", "success", "return", "length", "source")  # individual custom_data keys
CD = "ppod."  # custom_data key prefix


class EpisodeFileError(ValueError):
    """An episode file that cannot be used; the message names the file and the problem."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


# ---------------------------------------------------------------------------------------------
# validation and (de)serialisation helpers
# ---------------------------------------------------------------------------------------------
_TYPESTORE = None


def _typestore():
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


_CDR_LE = b"\x00\x01\x00\x00"


def _f64_data(raw, deser) -> np.ndarray:
    """``Float64MultiArray.data`` from CDR bytes; a fast path for the empty layout we write."""
    if len(raw) >= 16 and raw[:4] == _CDR_LE and raw[4:8] == b"\x00\x00\x00\x00":
        (n,) = struct.unpack_from("<I", raw, 12)
        if n == 0 and len(raw) == 16:
            return np.zeros(0)
        if len(raw) == 20 + 8 * n:
            return np.frombuffer(raw, dtype="<f8", count=n, offset=20).astype(np.float64)
    return np.asarray(deser(raw, wire.MSGTYPE_FLOAT_ARRAY).data, dtype=np.float64)


def _obs_kind(obs: np.ndarray) -> str:
    if obs.dtype == np.uint8 and obs.ndim == 4 and obs.shape[3] == 3:
        return "image"
    if obs.ndim == 2 and obs.dtype.kind in "fiub":
        return "state"
    raise ValueError(f"observations must be uint8 (T+1, H, W, 3) or numeric (T+1, D); got {obs.dtype} {obs.shape}")


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)  # anything else is kept as its string


def _custom_data(ep: Episode, uid: int, obs_topic: str, checksum: int, step_ns: int) -> dict[str, str]:
    """The bag's custom data; the checksum covers the message payloads and then ``ppod.meta``."""
    meta = ep.meta
    meta_json = json.dumps(meta, default=_json_default, sort_keys=True)
    checksum = zlib.crc32(meta_json.encode("utf8"), checksum)
    cd = {
        "format_version": str(FORMAT_VERSION),
        "task": str(meta.get("task", "")),
        "seed": "" if meta.get("seed") is None else str(meta.get("seed")),
        "success": "true" if bool(meta.get("success", False)) else "false",
        "return": repr(float(meta.get("return", ep.ret))),
        "length": str(len(ep)),
        "source": str(meta.get("source", "")),
        "episode_uid": str(uid),
        "obs_topic": obs_topic,
        "obs_dtype": ep.obs.dtype.str,
        "step_ns": str(step_ns),
        "checksum": f"{checksum:08x}",
        "meta": meta_json,
    }
    return {CD + k: v for k, v in cd.items()}


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------
def episode_bags(folder) -> list[Path]:
    """The episode bags in ``folder``: its ``*.mcap`` files, then its bag folders (with ``metadata.yaml``)."""
    folder = Path(folder)
    return sorted(folder.glob("*.mcap")) + sorted(
        p for p in folder.iterdir() if p.is_dir() and (p / "metadata.yaml").exists()
    )


def write_episode(
    path,
    ep: Episode,
    *,
    uid: int | None = None,
    overwrite: bool = False,
    start_ns: int | None = None,
    step_ns: int = DEFAULT_STEP_NS,
    compress: bool = True,
    fsync: bool = False,
) -> Path:
    """Write ``ep`` as one rosbag2 MCAP bag at ``path``; returns the path.

    ``path`` ending in ``.mcap``: a single self-contained MCAP file; otherwise a bag directory.
    ``uid``: the episode uid in the message keys (default ``meta['episode_uid']`` or a fresh one).
    ``start_ns``: bag time of ``s_0`` (default: now); ``step_ns``: bag time between steps.
    ``compress``: zstd-compressed MCAP chunks (standard MCAP chunk compression, which ``ros2 bag``
    and Foxglove read). The write is atomic: a temporary bag next to ``path`` is renamed into place
    only when complete. Raises ``FileExistsError`` if ``path`` exists and ``overwrite`` is false,
    ``ValueError`` for a malformed episode.
    """
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    path = Path(path)
    validate_episode(ep)
    kind = _obs_kind(ep.obs)
    if uid is None:
        uid = ep.meta.get("episode_uid") or new_episode_uid()
    uid, _ = wire.check_key(uid, 0)
    wire.check_key(uid, len(ep))
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: exists already (pass overwrite=True to replace it)")
    step_ns = int(step_ns)
    if step_ns < 3:
        raise ValueError("step_ns must be >= 3 (three messages per step)")
    start_ns = time.time_ns() if start_ns is None else int(start_ns)

    ts = _typestore()
    Image = ts.types["sensor_msgs/msg/Image"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    F64 = ts.types["std_msgs/msg/Float64MultiArray"]
    Layout = ts.types["std_msgs/msg/MultiArrayLayout"]
    layout = Layout(dim=[], data_offset=0)
    ser = ts.serialize_cdr

    obs_topic = wire.TOPIC_IMAGE if kind == "image" else wire.TOPIC_STATE
    T = len(ep)
    actions = np.asarray(ep.actions, dtype=np.float64)

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_root = path.parent / f".{path.name}.tmp-{secrets.token_hex(4)}"
    tmp_root.mkdir()
    try:
        stem = path.stem if path.suffix == ".mcap" else path.name
        bag_dir = tmp_root / stem
        writer = Writer(bag_dir, version=9, storage_plugin=StoragePlugin.MCAP)  # ROSBAG2_VERSION
        if compress:
            writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        crc = 0
        with writer:
            c_obs = writer.add_connection(obs_topic, wire.TOPIC_TYPES[obs_topic], typestore=ts)
            c_step = writer.add_connection(wire.TOPIC_STEP, wire.MSGTYPE_FLOAT_ARRAY, typestore=ts)
            c_act = writer.add_connection(wire.TOPIC_ACTION, wire.MSGTYPE_FLOAT_ARRAY, typestore=ts)
            if kind == "image":
                H, W = int(ep.obs.shape[1]), int(ep.obs.shape[2])
            for t in range(T + 1):
                base = start_ns + t * step_ns
                if kind == "image":
                    msg = Image(
                        header=Header(stamp=Time(sec=uid, nanosec=t), frame_id=wire.IMAGE_FRAME_ID),
                        height=H,
                        width=W,
                        encoding=wire.IMAGE_ENCODING,
                        is_bigendian=0,
                        step=3 * W,
                        data=np.ascontiguousarray(ep.obs[t]).reshape(-1),
                    )
                    raw_obs = ser(msg, wire.MSGTYPE_IMAGE)
                else:
                    state = wire.encode_state(uid, t, ep.obs[t])
                    raw_obs = ser(F64(layout=layout, data=state), wire.MSGTYPE_FLOAT_ARRAY)
                if t == 0:
                    step = wire.encode_step_fields(uid, 0, 0.0, False, False, 0.0, None)
                else:
                    step = wire.encode_step_fields(
                        uid,
                        t,
                        ep.rewards[t - 1],
                        ep.terminated[t - 1],
                        ep.truncated[t - 1],
                        ep.logps[t - 1],
                        actions[t - 1],
                    )
                raw_step = ser(F64(layout=layout, data=step), wire.MSGTYPE_FLOAT_ARRAY)
                if t < T:
                    act = wire.encode_action_fields(uid, t, ep.logps[t], ep.values[t], actions[t])
                else:
                    act = wire.encode_action_fields(uid, t, 0.0, ep.values[t], None)
                raw_act = ser(F64(layout=layout, data=act), wire.MSGTYPE_FLOAT_ARRAY)
                for conn, k, raw in ((c_obs, 0, raw_obs), (c_step, 1, raw_step), (c_act, 2, raw_act)):
                    writer.write(conn, base + k, raw)
                    crc = zlib.crc32(raw, crc)
            for key, text in _custom_data(ep, uid, obs_topic, crc, step_ns).items():
                writer.set_custom_data(key, text)
        if fsync:  # the bytes on disk before the name appears (a crash leaves the old state or the new one)
            for f in bag_dir.iterdir():
                fsync_path(f)
        if path.suffix == ".mcap":
            src = bag_dir / f"{stem}.mcap"
            if overwrite or not path.exists():
                os.replace(src, path)
            else:
                raise FileExistsError(f"{path}: exists already")
        else:
            if path.exists():
                if not overwrite:
                    raise FileExistsError(f"{path}: exists already")
                trash = tmp_root / "old"
                os.rename(path, trash)
            os.rename(bag_dir, path)
        if fsync:
            fsync_path(path.parent)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    return path


# ---------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------
def _mcap_custom_data(file: Path) -> dict | None:
    """``custom_data`` from the ``rosbag2`` metadata record inside an MCAP file (None if absent).

    Reads the footer, the summary section and the one metadata record (seeks, not the whole file).
    """
    with file.open("rb") as f:
        size = f.seek(0, 2)
        if size < 8 + 37:
            raise ValueError(f"file of {size} bytes is too short for an MCAP file")
        f.seek(size - 37)
        footer = f.read(37)
        if footer[-8:] != MCAP_MAGIC:
            raise ValueError("MCAP end magic missing (truncated file?)")
        (summary_start,) = struct.unpack_from("<Q", footer, 9)
        if summary_start:
            if not 8 <= summary_start <= size - 37:
                raise ValueError("invalid MCAP summary offset")
            f.seek(summary_start)
            section = f.read(size - 37 - summary_start)
        else:  # unindexed file: scan everything after the magic
            f.seek(8)
            section = f.read(size - 37 - 8)

        def records():
            pos = 0
            while pos + 9 <= len(section):
                op = section[pos]
                (n,) = struct.unpack_from("<Q", section, pos + 1)
                if pos + 9 + n > len(section):
                    raise ValueError("MCAP record runs past the end of its section")
                yield op, pos + 9, n
                pos += 9 + n

        def string(buf: bytes, pos: int) -> tuple[str, int]:
            (n,) = struct.unpack_from("<I", buf, pos)
            if pos + 4 + n > len(buf):
                raise ValueError("MCAP string runs past the end of its record")
            return buf[pos + 4 : pos + 4 + n].decode("utf8"), pos + 4 + n

        record = None
        for op, body, n in records():
            if summary_start and op == 0x0D:  # metadata index: offset, length, name
                off, length = struct.unpack_from("<QQ", section, body)
                name, _ = string(section, body + 16)
                if name == "rosbag2":
                    if not 8 <= off <= size - 37 or off + length > size - 37:
                        raise ValueError("invalid MCAP metadata index")
                    f.seek(off)
                    record = f.read(length)
                    break
            elif not summary_start and op == 0x0C:
                name, _ = string(section, body)
                if name == "rosbag2":
                    record = section[body - 9 : body + n]
                    break
    if record is None:
        return None
    if len(record) < 9 or record[0] != 0x0C:
        raise ValueError("MCAP metadata index points at a non-metadata record")
    name, pos = string(record, 9)
    (mapsize,) = struct.unpack_from("<I", record, pos)
    pos, end = pos + 4, pos + 4 + mapsize
    if end > len(record):
        raise ValueError("MCAP metadata map runs past its record")
    entries = {}
    while pos < end:
        k, pos = string(record, pos)
        v, pos = string(record, pos)
        entries[k] = v
    info = _yaml_load(entries.get("serialized_metadata", "")) or {}
    if not isinstance(info, dict):
        raise ValueError("rosbag2 metadata record is not a mapping")
    info = info.get("rosbag2_bagfile_information", info)
    return info.get("custom_data") or {}


def _yaml_load(text: str):
    import yaml

    return yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))


def _resolve(path: Path) -> tuple[Path, str]:
    """(the path to open with rosbags, 'dir' | 'file'); raises EpisodeFileError for non-bags."""
    if not path.exists():
        raise EpisodeFileError(path, "no such file or directory")
    if path.is_dir():
        if (path / "metadata.yaml").exists():
            return path, "dir"
        mcaps = sorted(path.glob("*.mcap"))
        if len(mcaps) == 1 and mcaps[0].is_file():
            return mcaps[0], "file"
        raise EpisodeFileError(path, "not a rosbag2 bag (a directory without metadata.yaml)")
    try:
        with path.open("rb") as f:
            head = f.read(8)
    except OSError as exc:
        raise EpisodeFileError(path, f"cannot read: {exc.strerror or exc}") from None
    if head != MCAP_MAGIC:
        if path.name == "metadata.yaml":
            return path.parent, "dir"
        raise EpisodeFileError(path, "not a rosbag2 bag (no MCAP magic; expected an .mcap file or a bag directory)")
    if path.suffix != ".mcap":  # rosbags picks the storage plugin by suffix
        raise EpisodeFileError(path, "MCAP file without the .mcap suffix (rename it to *.mcap)")
    return path, "file"


def _match_topic(conns, name: str):
    """Connections whose topic is ``name`` or ends with ``/name`` (a namespaced recording)."""
    found = [c for c in conns if c.topic == name or c.topic.endswith("/" + name)]
    topics = sorted({c.topic for c in found})
    return found, topics


def read_episode_info(path) -> dict:
    """The bag's ``custom_data`` (strings, ``ppod.*`` keys) without reading the messages."""
    from rosbags.rosbag2 import Reader

    p, form = _resolve(Path(path))
    try:
        if form == "file":
            return dict(_mcap_custom_data(p) or {})
        with Reader(p) as r:
            return dict(r.storage.metadata.custom or {})
    except EpisodeFileError:
        raise
    except Exception as exc:  # noqa: BLE001 - anything rosbags/yaml raise means an unusable bag
        raise EpisodeFileError(path, f"corrupt or truncated bag ({type(exc).__name__}: {exc})") from None


def _meta_from_custom(cd: dict, T: int, ret: float) -> dict:
    if CD + "meta" in cd:
        stored = json.loads(cd[CD + "meta"])
        if not isinstance(stored, dict):
            raise ValueError("ppod.meta is not a JSON object")
        return stored
    meta: dict = {"length": T, "return": ret}
    if cd.get(CD + "task"):
        meta["task"] = cd[CD + "task"]
    if cd.get(CD + "seed"):
        s = cd[CD + "seed"]
        meta["seed"] = int(s) if s.lstrip("-").isdigit() else s
    if CD + "success" in cd:
        meta["success"] = cd[CD + "success"].lower() == "true"
    if cd.get(CD + "source"):
        meta["source"] = cd[CD + "source"]
    return meta


def read_episode(path, *, expect_task: str | None = None, verify: bool = True) -> Episode:
    """Read one episode bag (an ``.mcap`` file or a bag directory) written by :func:`write_episode`
    or recorded from the step topics.

    ``expect_task``: also require ``meta['task'] == expect_task``. ``verify``: check the content
    checksum when the bag carries one. Raises :class:`EpisodeFileError` (naming the file and the
    problem) for a missing file, a non-bag, a truncated/corrupt MCAP, missing topics, inconsistent
    keys or lengths, or the wrong task.
    """
    path = Path(path)
    p, form = _resolve(path)
    try:
        ep = _read(p, form, verify)
    except EpisodeFileError as exc:
        raise EpisodeFileError(path, exc.problem) from None
    except Exception as exc:  # noqa: BLE001 - anything rosbags/numpy/yaml raise means an unusable bag
        raise EpisodeFileError(path, f"corrupt or truncated bag ({type(exc).__name__}: {exc})") from None
    if expect_task is not None and ep.meta.get("task") != expect_task:
        raise EpisodeFileError(path, f"episode of task '{ep.meta.get('task')}', expected '{expect_task}'")
    return ep


def _read(p: Path, form: str, verify: bool) -> Episode:
    from rosbags.rosbag2 import Reader

    ts = _typestore()
    deser = ts.deserialize_cdr
    err = lambda problem: EpisodeFileError(p, problem)  # noqa: E731

    with Reader(p) as reader:
        cd = dict(reader.storage.metadata.custom or {}) if form == "dir" else None
        if cd is None:
            cd = dict(_mcap_custom_data(p) or {})
        fv = cd.get(CD + "format_version")
        if fv is not None and int(fv) > FORMAT_VERSION:
            raise err(f"episode format version {fv} is newer than this reader ({FORMAT_VERSION})")
        conns = reader.connections
        img_c, img_t = _match_topic(conns, wire.TOPIC_IMAGE)
        st_c, st_t = _match_topic(conns, wire.TOPIC_STATE)
        step_c, step_t = _match_topic(conns, wire.TOPIC_STEP)
        act_c, act_t = _match_topic(conns, wire.TOPIC_ACTION)
        for topics in (img_t, st_t, step_t, act_t):
            if len(topics) > 1:
                raise err(f"several candidate topics {topics} (a recording of several slots?)")
        missing = []
        if not step_c:
            missing.append(wire.TOPIC_STEP)
        if not img_c and not st_c:
            missing.append(f"{wire.TOPIC_IMAGE} or {wire.TOPIC_STATE}")
        if missing:
            have = sorted({c.topic for c in conns})
            raise err(f"missing topics: {', '.join(missing)} (bag has {have or 'no topics'})")
        if img_c and st_c:
            raise err(f"both observation topics {img_t[0]} and {st_t[0]} present")
        obs_c = img_c or st_c
        image = bool(img_c)
        obs_topic = wire.TOPIC_IMAGE if image else wire.TOPIC_STATE
        for cs, topic in ((obs_c, obs_topic), (step_c, wire.TOPIC_STEP), (act_c, wire.TOPIC_ACTION)):
            expected = wire.TOPIC_TYPES[topic]
            for c in cs:
                if c.msgtype != expected:
                    raise err(f"topic {c.topic} has type {c.msgtype}, expected {expected}")
        obs_ids = {c.id for c in obs_c}
        step_ids = {c.id for c in step_c}
        act_ids = {c.id for c in act_c}

        obs: dict[int, np.ndarray] = {}
        steps: dict[int, np.ndarray] = {}
        acts: dict[int, np.ndarray] = {}
        uids: set[int] = set()
        crc = 0
        wanted = list(obs_c) + list(step_c) + list(act_c)
        for conn, _stamp, raw in reader.messages(connections=wanted):
            crc = zlib.crc32(raw, crc)
            cid = conn.id
            if cid in obs_ids:
                if image:
                    m = deser(raw, wire.MSGTYPE_IMAGE)
                    u, t = wire.key_from_stamp(m.header.stamp.sec, m.header.stamp.nanosec)
                    o = wire.image_from_bytes(m.data, m.height, m.width, m.encoding, m.step)
                else:
                    u, t, o = wire.decode_state(_f64_data(raw, deser), dtype=np.float64)
                target = obs
            else:
                data = _f64_data(raw, deser)
                if cid in step_ids:
                    if data.size < wire.STEP_HEADER:
                        raise err(f"step record with {data.size} values (needs >= {wire.STEP_HEADER})")
                    target = steps
                elif cid in act_ids:
                    if data.size < wire.ACTION_HEADER:
                        raise err(f"action record with {data.size} values (needs >= {wire.ACTION_HEADER})")
                    target = acts
                else:  # pragma: no cover - filtered by connections
                    continue
                u, t = wire.check_key(data[0], data[1])
                o = data
            if t in target:
                raise err(f"duplicate message for step t = {t} on {conn.topic}")
            target[t] = o
            uids.add(u)

    if CD + "meta" in cd:
        crc = zlib.crc32(cd[CD + "meta"].encode("utf8"), crc)
    if verify and CD + "checksum" in cd and f"{crc:08x}" != cd[CD + "checksum"]:
        raise err("corrupt bag: content checksum mismatch (bytes changed after writing)")
    if len(uids) > 1:
        raise err(f"messages of several episodes (uids {sorted(uids)[:5]})")
    if not obs or not steps:
        raise err("no observation or no step messages (empty episode)")
    T = max(steps)
    if sorted(steps) != list(range(T + 1)):
        raise err(f"inconsistent lengths: step records for t = {_ranges(steps)}, expected 0..{T}")
    if sorted(obs) != list(range(T + 1)):
        raise err(f"inconsistent lengths: {len(obs)} observations for t = {_ranges(obs)}, {T + 1} step records")
    if acts and max(acts) > T:
        raise err(f"inconsistent lengths: action for t = {max(acts)} beyond the last step {T}")
    if CD + "length" in cd and cd[CD + "length"] != "" and int(cd[CD + "length"]) != T:
        raise err(f"inconsistent lengths: metadata says {cd[CD + 'length']} steps, the bag holds {T}")

    shape0 = obs[0].shape
    for t in range(T + 1):
        if obs[t].shape != shape0:
            raise err(f"inconsistent observation shapes: {shape0} at t = 0, {obs[t].shape} at t = {t}")
    if image:
        obs_arr = np.stack([obs[t] for t in range(T + 1)])
    else:
        dtype = np.dtype(cd.get(CD + "obs_dtype", "<f4"))
        obs_arr = np.stack([obs[t] for t in range(T + 1)]).astype(dtype, copy=False)

    if steps[0].size != wire.STEP_HEADER:
        raise err(f"step record at t = 0 carries {steps[0].size - wire.STEP_HEADER} action values (expected none)")
    act_dim = steps[1].size - wire.STEP_HEADER if T > 0 else 0
    if T > 0 and act_dim < 1:
        raise err("step record at t = 1 carries no action")
    S = np.empty((T, wire.STEP_HEADER + act_dim)) if T > 0 else np.empty((0, wire.STEP_HEADER))
    for t in range(1, T + 1):
        if steps[t].size != wire.STEP_HEADER + act_dim:
            raise err(f"inconsistent action sizes: {act_dim} at t = 1, {steps[t].size - wire.STEP_HEADER} at t = {t}")
        S[t - 1] = steps[t]
    flags = S[:, 3:5]
    if not np.all((flags == 0.0) | (flags == 1.0)):
        raise err("terminated/truncated flags other than 0/1")
    values = np.full(T + 1, np.nan)
    for t, a in acts.items():
        values[t] = a[wire.ACTION_INDEX["value"]]

    rewards = S[:, 2].copy()
    meta = _meta_from_custom(cd, T, float(np.sum(rewards)))
    return Episode(
        obs=obs_arr,
        actions=S[:, wire.STEP_HEADER :].copy() if T > 0 else np.zeros((0, max(act_dim, 1))),
        rewards=rewards,
        terminated=S[:, 3] == 1.0,
        truncated=S[:, 4] == 1.0,
        logps=S[:, 5].copy(),
        values=values,
        meta=meta,
    )


def _ranges(d) -> str:
    ks = sorted(d)
    if not ks:
        return "none"
    out, start, prev = [], ks[0], ks[0]
    for k in ks[1:] + [None]:
        if k is not None and k == prev + 1:
            prev = k
            continue
        out.append(f"{start}" if start == prev else f"{start}..{prev}")
        if k is not None:
            start = prev = k
    return ", ".join(out[:6]) + (" ..." if len(out) > 6 else "")
