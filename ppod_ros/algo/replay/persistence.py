"""The replay store on disk: one MCAP bag per entry under ``episodes/`` and an ``index.json`` with
the schedule, the RNG state, the order of both buffers and which entries are demonstrations.

Incremental: a bag is written once per (entry, value revision), and a bag on disk is taken as
written only if this store wrote or loaded it there. Atomic: bags are written to
temporary names and renamed, the index is replaced atomically, and only then are bags no longer
referenced deleted, so a crash at any point leaves the previous or the new state. Loading restores
everything, so the next samples after a restart are those the saved store would have drawn.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np

from ppod_ros.algo.replay.buffers import ReplayStore, ReplayStoreError, _Entry
from ppod_ros.algo.replay.schedule import Schedule, episode_priority
from ppod_ros.core.config import ReplayConfig
from ppod_ros.core.protocol import EPISODE_UID_MAX
from ppod_ros.io.bags import EpisodeFileError, read_episode, write_episode
from ppod_ros.io.files import atomic_write

log = logging.getLogger(__name__)

INDEX_NAME = "index.json"
EPISODE_DIR = "episodes"
INDEX_FORMAT = "ppod_ros.replay"  # the on-disk format name (kept when the module moved)
INDEX_VERSION = 1


def _bag_uid(e: _Entry) -> int:
    uid = e.ep.meta.get("episode_uid")
    if isinstance(uid, (int, np.integer)) and 1 <= int(uid) <= EPISODE_UID_MAX:
        return int(uid)
    return (e.id - 1) % EPISODE_UID_MAX + 1


def save_store(store: ReplayStore, directory, extra: dict | None = None, link_from=None) -> Path:
    """Persist the store under ``directory`` (incremental, atomic); returns the index path.

    ``link_from``: another store folder whose bags are hard-linked instead of written again (a
    bag's name fixes its content: entry id and value revision), for copies beside the live one."""
    d = Path(directory)
    epdir = d / EPISODE_DIR
    epdir.mkdir(parents=True, exist_ok=True)
    if extra is not None:
        store.extra = dict(extra)
    written = 0
    # A bag is skipped only if this store wrote it here (or loaded it from here): a bag of the same
    # name that an interrupted save left behind, before its index was written, may hold another
    # episode (the restarted store hands out those ids again) and is written anew.
    ours = _saved_bags(store, epdir)
    src = Path(link_from) / EPISODE_DIR if link_from is not None else None
    src_ours = _saved_bags(store, src) if src is not None else set()
    for e in store._dr + store._dv:
        p = epdir / e.bag_name
        if e.bag_name in ours and p.exists():
            continue
        if src is None or e.bag_name not in src_ours or not _link(src / e.bag_name, p):
            write_episode(p, e.ep, uid=_bag_uid(e), start_ns=0, fsync=True, overwrite=True)
            written += 1
        ours.add(e.bag_name)
    index = {
        "format": INDEX_FORMAT,
        "version": INDEX_VERSION,
        "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "cfg": {**dataclasses.asdict(store.cfg), "seed": store.seed},
        "schedule": store.schedule.state_dict(),
        "rng": store.rng.bit_generator.state,
        "next_id": store._next_id,
        "counters": store.counters,
        "dr": [{"id": e.id, "rev": e.rev, "demo": e.demo, "bag": f"{EPISODE_DIR}/{e.bag_name}"} for e in store._dr],
        "dv": [
            {
                "id": e.id,
                "rev": e.rev,
                "bag": f"{EPISODE_DIR}/{e.bag_name}",
                "priority": e.priority if math.isfinite(e.priority) else None,
            }
            for e in store._dv
        ],
        "extra": store.extra,
    }
    path = atomic_write(d / INDEX_NAME, lambda f: f.write(json.dumps(index, indent=1, default=_json_default).encode()))
    keep = {e.bag_name for e in store._dr + store._dv}
    for bag in epdir.iterdir():
        if bag.name in keep:
            continue
        if bag.name.startswith(".") and ".tmp-" in bag.name:  # an interrupted write
            if bag.is_dir():
                shutil.rmtree(bag, ignore_errors=True)
            else:
                bag.unlink(missing_ok=True)
        elif bag.suffix == ".mcap" and bag.name.startswith("ep"):
            bag.unlink(missing_ok=True)
    ours &= keep
    log.debug("replay store saved to %s (%d new bags)", d, written)
    return path


def _saved_bags(store: ReplayStore, epdir: Path) -> set[str]:
    """The names of the bags ``store`` has written to (or loaded from) ``epdir``, kept on the store
    (shared with its :meth:`~ReplayStore.snapshot` copies, which save on its behalf, and pickled
    with it, so a resumed world knows which bags on disk are its own)."""
    known = store.__dict__.setdefault("_saved_bags", {})  # stores pickled before it existed
    return known.setdefault(str(epdir.resolve()), set())


def _link(src: Path, dst: Path) -> bool:
    try:
        os.link(src, dst)
    except OSError:  # not there (yet), or another file system
        return False
    return True


def load_store(
    directory, cfg: ReplayConfig | None = None, seed: int | None = None, *, strict: bool = False
) -> ReplayStore:
    """Restore a store saved with :meth:`save`.

    The schedule, RNG state, buffer order, ids and demo flags come from the directory; the
    policies (``alpha``, ``priority_shift``, ``protect_demos``, ``success_threshold``, ``refresh_values``,
    ``dr_capacity`` as the FIFO bound) from ``cfg``, as on a fresh start. A bag that cannot be
    read is skipped with a warning (listed in :attr:`load_problems`), or raises with ``strict``.
    """
    d = Path(directory)
    path = d / INDEX_NAME
    if not path.exists():
        raise FileNotFoundError(f"{path}: no replay index (nothing saved here?)")
    try:
        index = json.loads(path.read_text())
        if index.get("format") != INDEX_FORMAT:
            raise ValueError(f"not a {INDEX_FORMAT} index")
        if int(index.get("version", 0)) > INDEX_VERSION:
            raise ValueError(f"index version {index['version']} is newer than this code ({INDEX_VERSION})")
    except (ValueError, TypeError) as exc:
        raise ReplayStoreError(f"{path}: unreadable replay index ({exc})") from None
    saved = dict(index.get("cfg") or {})
    known = {f.name for f in dataclasses.fields(ReplayConfig)}
    if cfg is None:
        cfg = ReplayConfig(**{k: v for k, v in saved.items() if k in known})
    for k in ("rho", "phi", "dv_capacity", "dr_capacity"):
        if k in saved and getattr(cfg, k) != saved[k]:
            log.warning(
                "replay store %s: cfg %s = %r differs from the saved %r; the saved schedule is kept",
                d,
                k,
                getattr(cfg, k),
                saved[k],
            )
    store = ReplayStore(cfg, seed=saved.get("seed") if seed is None else seed)
    store.schedule = Schedule.from_state(index["schedule"])
    store.rng.bit_generator.state = index["rng"]
    store._next_id = int(index["next_id"])
    store.counters.update(index.get("counters") or {})
    store.extra = dict(index.get("extra") or {})
    for kind in ("dr", "dv"):
        for item in index.get(kind) or []:
            bag = d / item["bag"]
            try:
                ep = read_episode(bag)
            except EpisodeFileError as exc:
                if strict:
                    raise
                store.load_problems.append(str(exc))
                log.warning("replay store: skipping %s", exc)
                continue
            e = _Entry(
                int(item["id"]),
                ep,
                kind,
                bool(item.get("demo", False)),
                episode_priority(ep.values, ep.ends_terminal),
                int(item.get("rev", 0)),
            )
            (store._dr if kind == "dr" else store._dv).append(e)
            store._by_id[e.id] = e
    _saved_bags(store, d / EPISODE_DIR).update(e.bag_name for e in store._dr + store._dv)
    return store


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


class BackgroundSaver:
    """Saves a store to ``directory`` without stalling its owner: writing the bags of new entries
    takes seconds for camera episodes, so :meth:`save` with ``background`` writes a
    :meth:`ReplayStore.snapshot` from a thread (one save at a time; a trigger that finds one
    running is dropped, the next trigger saves again); without it, it waits and saves in place."""

    def __init__(self, store: ReplayStore, directory: Path, on_error=None):
        self.store, self.directory, self.on_error = store, Path(directory), on_error
        self._thread: threading.Thread | None = None

    def save(self, background: bool = False, strict: bool = False) -> None:
        """Save now (``background``: from a thread). A failed save is reported to ``on_error`` and
        the owner goes on (the next save retries), unless ``strict`` or there is no ``on_error``:
        then it raises (a node's last save at shutdown)."""
        if self._thread is not None and self._thread.is_alive():
            if background:
                return
            self._thread.join()
        if not background:
            try:
                self.store.save(self.directory)
            except Exception as exc:  # noqa: BLE001 - a full disk must not take the node down
                if strict or self.on_error is None:
                    raise
                self.on_error(f"saving the replay store to {self.directory} failed: {exc!r}")
            return
        self._thread = threading.Thread(
            target=self._write, args=(self.store.snapshot(),), daemon=True, name="replay-store-save"
        )
        self._thread.start()

    def _write(self, snap: ReplayStore) -> None:
        try:
            snap.save(self.directory)
        except Exception as exc:  # noqa: BLE001 - report, keep running; the next save retries
            if self.on_error is not None:
                self.on_error(f"saving the replay store to {self.directory} failed: {exc!r}")
