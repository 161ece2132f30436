"""Gymnasium registration of every ppod_ros environment.

Importing :mod:`ppod_ros.envs` registers all ids (:func:`register_envs`, idempotent). Each env is
registered twice, under the ``ppod_ros/`` namespace and under its bare name, so that all of these
work, including in subprocess workers that never imported the package (gymnasium imports the
module named before the colon first)::

    gym.make("ppod_ros/SparseLunarLander-v0")          # after `import ppod_ros.envs`
    gym.make("ppod_ros.envs:SparseLunarLander-v0")     # anywhere
    gym.make("ppod_ros.envs:ppod_ros/SparseLunarLander-v0")

Ids (see each class's docstring for the exact rule):

===================================  =============================================================
``ppod_ros/SparseLunarLander-v0``    :class:`ppod_ros.envs.sparse.SparseLunarLander`, 300 steps
``ppod_ros/SparseReacher-v0``        :class:`ppod_ros.envs.sparse.SparseReacher`, 150 steps
``ppod_ros/Corridor-v0``             :class:`ppod_ros.envs.toy.Corridor` (L=12, K=4)
``ppod_ros/MemoryCue-v0``            :class:`ppod_ros.envs.toy.MemoryCue`, 36x36x3 uint8
``ppod_ros/MemoryCueVector-v0``      :class:`ppod_ros.envs.toy.MemoryCue`, ``obs_mode="vector"``
``ppod_ros/OneBoxEasy-v0`` ...       arena tasks, ``ppod_ros.envs.arena:make_arena``
``ppod_ros/OneBoxEasyMini-v0`` ...   their reduced variants (``reduced=True``)
===================================  =============================================================

Arena tasks: ``one_box_easy``, ``one_box_hard``, ``two_boxes_easy``, ``two_boxes_hard`` ->
``OneBoxEasy``, ``OneBoxHard``, ``TwoBoxesEasy``, ``TwoBoxesHard`` (+ ``Mini``). They are registered
by entry-point string, so :mod:`ppod_ros.envs.arena` is imported only when one is made.

No id gets a ``TimeLimit`` wrapper from the registry (``max_episode_steps`` is unset): every env
enforces its own limit and reports it as ``truncated``; pass ``max_steps=...`` to change the
limit of the sparse and toy envs.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

__all__ = ["register_envs", "ENV_IDS", "ARENA_TASKS", "arena_env_id", "NAMESPACE"]

NAMESPACE = "ppod_ros"
ARENA_TASKS = ("one_box_easy", "one_box_hard", "two_boxes_easy", "two_boxes_hard")


def arena_env_id(task: str, reduced: bool = False, namespace: bool = True) -> str:
    """``("one_box_easy", True)`` -> ``"ppod_ros/OneBoxEasyMini-v0"``."""
    if task not in ARENA_TASKS:
        raise ValueError(f"unknown arena task {task!r}; expected one of {ARENA_TASKS}")
    name = "".join(part.capitalize() for part in task.split("_")) + ("Mini" if reduced else "")
    return f"{NAMESPACE}/{name}-v0" if namespace else f"{name}-v0"


def _specs() -> list[tuple[str, str, dict]]:
    """(bare id, entry point, kwargs) of every project env."""
    specs: list[tuple[str, str, dict]] = [
        ("SparseLunarLander-v0", "ppod_ros.envs.sparse:SparseLunarLander", {}),
        ("SparseReacher-v0", "ppod_ros.envs.sparse:SparseReacher", {}),
        ("Corridor-v0", "ppod_ros.envs.toy:Corridor", {}),
        ("MemoryCue-v0", "ppod_ros.envs.toy:MemoryCue", {"obs_mode": "image"}),
        ("MemoryCueVector-v0", "ppod_ros.envs.toy:MemoryCue", {"obs_mode": "vector"}),
    ]
    for task in ARENA_TASKS:
        for reduced in (False, True):
            specs.append(
                (
                    arena_env_id(task, reduced, namespace=False),
                    "ppod_ros.envs.arena:make_arena",
                    {"task": task, "reduced": reduced},
                )
            )
    return specs


ENV_IDS: tuple[str, ...] = tuple(f"{NAMESPACE}/{bare}" for bare, _, _ in _specs())


def register_envs() -> list[str]:
    """Register all project ids (namespaced and bare) that are not registered yet.

    Idempotent: calling it again registers nothing (and never triggers gymnasium's "overriding
    environment" warning). Returns the ids it registered this time.
    """
    added = []
    for bare, entry_point, kwargs in _specs():
        for env_id in (f"{NAMESPACE}/{bare}", bare):
            if env_id in registry:
                continue
            register(id=env_id, entry_point=entry_point, kwargs=dict(kwargs))
            added.append(env_id)
    return added


register_envs()
