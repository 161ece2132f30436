"""Checkpoints shared by ``ppod train`` and ``learner_node``: one format, written atomically.

A checkpoint holds the learner (model, optimiser, counters, per-slot state), every RNG, the
training history and, for the in-process trainer, the pickled running world when it can be
pickled (envs, sources, coordinator, in-flight steps). It is written with
:func:`ppod_ros.io.files.atomic_write`: a crash or a power cut leaves the previous checkpoint or
the new one, synced to disk.
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import torch

from ppod_ros.io.files import atomic_write


def rng_state() -> dict:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


def set_rng_state(s: dict) -> None:
    random.setstate(s["python"])
    np.random.set_state(s["numpy"])
    torch.set_rng_state(s["torch"])


def save_checkpoint(path: Path, learner, history: list, world: bytes | None = None, **extra) -> Path:
    state = {"learner": learner.state_dict(), "rng": rng_state(), "history": list(history), "world": world, **extra}
    return atomic_write(Path(path), lambda f: torch.save(state, f))


def load_checkpoint(path: Path, learner) -> dict:
    """Restore the learner from ``path`` and return the whole state (RNGs are restored by the caller
    with :func:`set_rng_state` once everything else is rebuilt)."""
    state = torch.load(Path(path), weights_only=False)
    learner.load_state_dict(state["learner"])
    return state


def saved_updates(path: Path) -> int:
    """The learner's update count in the checkpoint at ``path`` (what a resume continues from)."""
    state = torch.load(Path(path), map_location="cpu", weights_only=False, mmap=True)
    return int(state["learner"]["updates"])
