"""Scripted demonstration controllers and episode recording.

A controller is a callable ``controller(env, obs) -> action``; it may read privileged state from
``env.unwrapped``. Controllers here are stateless.

* :func:`lunar_lander_heuristic` -- gymnasium's own LunarLander heuristic (imported, not copied).
* :func:`reacher_ik`             -- analytic 2-link inverse kinematics + PD on the joint angles.
* :func:`corridor_solver`        -- the Corridor's correct action (privileged layout).
* :func:`memory_cue_solver`      -- MemoryCue's cue, answered at the query step (privileged).
* :class:`HumanLike`             -- a deliberately imperfect demonstrator around a controller:
  reaction delay and lapses (``ppod demos make sparse_lunar_lander --demonstrator human``).
* :func:`record_episode`         -- run one episode, return an :class:`~ppod_ros.core.episode.Episode`.
* :func:`make_demos`             -- ``n`` successful episodes of an env id.
* :data:`CONTROLLERS`            -- env id -> its controller.

Success over seeds 0..49 (``python -m ppod_ros.envs.scripted`` re-measures it):

* heuristic on SparseLunarLander: 43/50 (mean length 223 steps). Failures: seeds 8, 16, 19, 33,
  46 still airborne or settling at the 300-step limit, 37 crashes, 44 drifts out of bounds.
  :func:`make_demos` keeps successes only.
* reacher_ik on SparseReacher: 50/50; first within 1 cm after median 19 steps (max 49), mean
  return 114.6 of at most 150.
* corridor_solver on Corridor: 50/50 (from every start cell); memory_cue_solver: 50/50.
* ``HumanLike(lunar_lander_heuristic)`` (2-step delay, 10 % lapses of 3 steps) on SparseLunarLander:
  34/100 successes over seeds 0..99 (``bench/demo_quality.py``; the heuristic: 85/100).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import gymnasium as gym
import numpy as np
from gymnasium.envs.box2d.lunar_lander import heuristic as _gym_lunar_lander_heuristic

from ppod_ros.core.episode import Episode

__all__ = [
    "lunar_lander_heuristic",
    "reacher_ik",
    "corridor_solver",
    "memory_cue_solver",
    "record_episode",
    "make_demos",
    "CONTROLLERS",
]

Controller = Callable[[gym.Env, np.ndarray], object]


def lunar_lander_heuristic(env: gym.Env, obs: np.ndarray) -> int:
    """Discrete action of ``gymnasium.envs.box2d.lunar_lander.heuristic`` for ``obs``."""
    return int(_gym_lunar_lander_heuristic(env.unwrapped, obs))


# -- Reacher ------------------------------------------------------------------------------------
_L0, _L1 = 0.1, 0.11  # link lengths of mjcf/reacher.xml (shoulder->elbow, elbow->fingertip)
_ELBOW_LIMIT = 3.0
REACHER_KP = 2.5  # normalised torque per rad
REACHER_KD = 0.25  # normalised torque per rad/s


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def reacher_ik_angles(tx: float, ty: float, theta: float, gamma: float) -> tuple[float, float]:
    """Joint angles (shoulder, elbow) that put the fingertip on (tx, ty).

    Of the two elbow solutions ``gamma* = +-acos((r^2 - L0^2 - L1^2) / (2 L0 L1))`` the one that
    needs the smaller joint motion from (theta, gamma) is taken; the elbow is kept within its
    +-3 rad limits. Targets out of reach give the nearest reachable point on the same ray.
    """
    r2 = tx * tx + ty * ty
    c = float(np.clip((r2 - _L0 * _L0 - _L1 * _L1) / (2.0 * _L0 * _L1), -1.0, 1.0))
    g = math.acos(c)
    best = None
    for gs in (g, -g):
        gs = float(np.clip(gs, -_ELBOW_LIMIT, _ELBOW_LIMIT))
        ts = math.atan2(ty, tx) - math.atan2(_L1 * math.sin(gs), _L0 + _L1 * math.cos(gs))
        cost = abs(_wrap(ts - theta)) + abs(gs - gamma)
        if best is None or cost < best[0]:
            best = (cost, ts, gs)
    return best[1], best[2]


def reacher_ik(env: gym.Env, obs: np.ndarray) -> np.ndarray:
    """Analytic IK to the target, then PD on the joint angles (reads only ``obs``).

    ``a = clip(KP * (q* - q) - KD * q_dot, -1, 1)`` per joint, the shoulder error wrapped to
    [-pi, pi]. Observation layout as :class:`~ppod_ros.envs.sparse.SparseReacher`.
    """
    o = np.asarray(obs, dtype=np.float64)
    theta = math.atan2(o[5], o[4])
    gamma = math.atan2(o[8], o[7])
    theta_dot, gamma_dot = 10.0 * o[6], 10.0 * o[9]
    ts, gs = reacher_ik_angles(o[0], o[1], theta, gamma)
    a = [REACHER_KP * _wrap(ts - theta) - REACHER_KD * theta_dot, REACHER_KP * (gs - gamma) - REACHER_KD * gamma_dot]
    return np.clip(np.asarray(a, dtype=np.float32), -1.0, 1.0)


# -- toy envs -----------------------------------------------------------------------------------
def corridor_solver(env: gym.Env, obs: np.ndarray) -> int:
    """The action that advances from the current cell (read from the env's layout)."""
    return env.unwrapped.correct_action()


def memory_cue_solver(env: gym.Env, obs: np.ndarray) -> int:
    """Answer the episode's cue (privileged); the action is irrelevant before the query."""
    return int(env.unwrapped.cue)


CONTROLLERS: dict[str, Controller] = {
    "ppod_ros/SparseLunarLander-v0": lunar_lander_heuristic,
    "ppod_ros/SparseReacher-v0": reacher_ik,
    "ppod_ros/Corridor-v0": corridor_solver,
    "ppod_ros/MemoryCue-v0": memory_cue_solver,
    "ppod_ros/MemoryCueVector-v0": memory_cue_solver,
}


# -- recording ----------------------------------------------------------------------------------
class HumanLike:
    """``controller`` as a person would run it: late and with lapses, so that imitation does not get
    an unrealistically perfect teacher.

    * **Reaction delay**: it acts on the observation of ``delay`` steps ago (LunarLander runs at 50
      steps per second: 2 steps are 40 ms, about as late as the heuristic's tight loop survives).
    * **Lapses**: at each step, with probability ``lapse``, it stops paying attention for
      ``lapse_steps`` steps: half of the time it keeps pressing what it pressed, else it lets go
      (action 0, no engine).

    Stateful: :func:`record_episode` calls :meth:`reset` at every episode start. ``seed`` makes the
    lapses reproducible."""

    def __init__(self, controller: Controller, delay: int = 2, lapse: float = 0.1, lapse_steps: int = 3, seed: int = 0):
        if delay < 0 or not 0.0 <= lapse <= 1.0 or lapse_steps < 1:
            raise ValueError(
                f"HumanLike: delay >= 0, 0 <= lapse <= 1, lapse_steps >= 1; got {delay}, {lapse}, {lapse_steps}"
            )
        self.controller, self.delay, self.lapse, self.lapse_steps = (
            controller,
            int(delay),
            float(lapse),
            int(lapse_steps),
        )
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        self.seen: list[np.ndarray] = []
        self.lapsed = 0
        self.held: object = 0
        self.last: object = 0

    def __call__(self, env: gym.Env, obs: np.ndarray):
        self.seen.append(np.array(obs, copy=True))
        if len(self.seen) > self.delay + 1:
            self.seen.pop(0)
        if self.lapsed > 0:
            self.lapsed -= 1
            return self.held
        if self.rng.random() < self.lapse:
            self.lapsed = self.lapse_steps - 1
            self.held = self.last if self.rng.random() < 0.5 else 0
            return self.held
        self.last = self.controller(env, self.seen[0])  # the oldest kept: ``delay`` steps ago
        return self.last


def lunar_lander_human(seed: int = 0) -> HumanLike:
    """The human-like demonstrator of sparse LunarLander (:data:`HUMAN_LIKE`'s settings)."""
    return HumanLike(lunar_lander_heuristic, seed=seed, **HUMAN_LIKE)


HUMAN_LIKE = {"delay": 2, "lapse": 0.1, "lapse_steps": 3}


def _action_row(action) -> np.ndarray:
    return np.atleast_1d(np.asarray(action, dtype=np.float64)).reshape(-1)


def record_episode(
    env: gym.Env,
    controller: Controller,
    seed: int,
    task: str,
    max_steps: int = 100_000,
    reset_options: dict | None = None,
) -> Episode:
    """Run one episode of ``env`` from ``reset(seed=seed, options=reset_options)``.

    Fills :class:`~ppod_ros.core.episode.Episode` as its docstring says: ``obs`` (T+1, ...) in the
    env's dtype, ``actions`` (T, act_dim) float64 (a discrete action is its index, act_dim 1),
    ``rewards`` (T,) float64, ``terminated``/``truncated`` (T,) bool (True only at the last step),
    ``logps`` (T,) zeros (scripted actions have probability 1), ``values`` (T+1,) NaN.
    ``meta = {task, seed, success, return, length, source: "scripted"}``, ``success`` from the
    last step's ``info["is_success"]`` (falling back to ``return > 0`` if an env does not set it).
    """
    obs, _ = env.reset(seed=int(seed), options=reset_options)
    reset = getattr(controller, "reset", None)
    if callable(reset):  # a stateful demonstrator (HumanLike) starts each episode afresh
        reset()
    observations = [np.asarray(obs).copy()]
    actions, rewards, terms, truncs = [], [], [], []
    info: dict = {}
    for _ in range(max_steps):
        action = controller(env, obs)
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(np.asarray(obs).copy())
        actions.append(_action_row(action))
        rewards.append(float(reward))
        terms.append(bool(terminated))
        truncs.append(bool(truncated))
        if terminated or truncated:
            break
    else:
        raise RuntimeError(f"episode of {task!r} (seed {seed}) did not end in {max_steps} steps")
    T = len(rewards)
    ret = float(np.sum(rewards))
    success = bool(info.get("is_success", ret > 0.0))
    return Episode(
        obs=np.stack(observations),
        actions=np.stack(actions).astype(np.float64),
        rewards=np.asarray(rewards, dtype=np.float64),
        terminated=np.asarray(terms, dtype=bool),
        truncated=np.asarray(truncs, dtype=bool),
        logps=np.zeros(T, dtype=np.float64),
        values=np.full(T + 1, np.nan, dtype=np.float64),
        meta={"task": task, "seed": int(seed), "success": success, "return": ret, "length": T, "source": "scripted"},
    )


def make_demos(
    env_id: str,
    controller: Controller | None = None,
    n: int = 1,
    seed0: int = 0,
    max_tries: int | None = None,
    reset_options: dict | None = None,
    **make_kwargs,
) -> list[Episode]:
    """``n`` successful scripted episodes of ``env_id``, from seeds ``seed0, seed0+1, ...``.

    ``reset_options`` go to every ``reset`` (e.g. ``{"start": 0}`` for a Corridor demo that
    covers every start cell); ``make_kwargs`` to ``gym.make``.

    Unsuccessful episodes are skipped (demonstrations are successes only), so the seeds of the
    result need not be consecutive; ``meta["task"]`` is ``env_id``. ``controller`` defaults to
    ``CONTROLLERS[env_id]``. Raises ``RuntimeError`` after ``max_tries`` (default ``10 n + 20``)
    seeds without ``n`` successes.
    """
    import ppod_ros.envs  # noqa: F401  (registers the ids)

    if controller is None:
        key = env_id.split(":", 1)[-1]
        key = key if key.startswith("ppod_ros/") else f"ppod_ros/{key}"
        if key not in CONTROLLERS:
            raise KeyError(f"no default controller for {env_id!r}")
        controller = CONTROLLERS[key]
    max_tries = 10 * n + 20 if max_tries is None else max_tries
    env = gym.make(env_id, **make_kwargs)
    demos: list[Episode] = []
    try:
        for k in range(max_tries):
            if len(demos) == n:
                break
            ep = record_episode(env, controller, seed0 + k, env_id, reset_options=reset_options)
            if ep.success:
                demos.append(ep)
    finally:
        env.close()
    if len(demos) < n:
        raise RuntimeError(f"{env_id}: only {len(demos)} of {n} successes in {max_tries} seeds")
    return demos


def _measure(n_seeds: int = 50) -> None:  # pragma: no cover - a report, not a test
    for env_id, controller in CONTROLLERS.items():
        env = gym.make(env_id)
        eps = [record_episode(env, controller, s, env_id) for s in range(n_seeds)]
        env.close()
        ok = [e for e in eps if e.success]
        print(
            f"{env_id:32s} success {len(ok)}/{n_seeds}  mean length "
            f"{np.mean([len(e) for e in eps]):6.1f}  mean return {np.mean([e.ret for e in eps]):7.2f}"
            f"  failed seeds {[e.meta['seed'] for e in eps if not e.success]}"
        )


if __name__ == "__main__":  # pragma: no cover
    _measure()
