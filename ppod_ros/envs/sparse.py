"""Sparse-reward versions of LunarLander and PyBullet Reacher (DESIGN.md §5).

Both environments have exactly one reward source and set ``info["is_success"]`` on the step that
ends the episode (terminated or truncated). Observations are float32 vectors. Neither env needs a
``TimeLimit`` wrapper: the step limit is part of the env (``max_steps``) and reported as
``truncated``.

* :class:`SparseLunarLander` -- ``ppod_ros/SparseLunarLander-v0``
* :class:`SparseReacher`     -- ``ppod_ros/SparseReacher-v0``
"""

from __future__ import annotations

import functools
import math
import os

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.box2d.lunar_lander import LunarLander
from gymnasium.utils import EzPickle

__all__ = ["SparseLunarLander", "SparseReacher", "REACHER_SUCCESS_RADIUS"]


class SparseLunarLander(LunarLander):
    """LunarLander-v3 (discrete, 4 actions, 8-d float32 observation) with a single sparse reward.

    Rule, evaluated after every step:

    * **success** -- the base env's rest condition holds (the lander body is *not awake*, i.e.
      Box2D put it to sleep because it stopped moving) **and both leg contacts** (``obs[6]`` and
      ``obs[7]``) are 1, and the step is not a crash: reward 1, ``terminated=True``,
      ``info["is_success"]=True``. Where it rests does not matter (pad or not), as in the base env.
    * **crash / out of bounds** -- the lander body touched the ground (``game_over``) or
      ``|obs[0]| >= 1``: reward 0, ``terminated=True``, ``is_success=False``. A crash takes
      precedence over rest (the base env gives +100 if both happen on the same step; here it is a
      failure).
    * **rest without both legs down** -- the base env also terminates when the lander falls asleep
      with fewer than two leg contacts: reward 0, ``terminated=True``, ``is_success=False``.
    * otherwise reward 0; after ``max_steps`` (default 300) steps the episode is
      **truncated** (``truncated=True``, ``is_success=False``).

    Leg contacts: ``obs[6]``/``obs[7]`` (and ``legs[i].ground_contact``) are recomputed after each
    step from Box2D's *touching* contacts of each leg. The base env's contact listener keeps one
    boolean per leg and clears it when *any* contact of that leg ends, so a leg standing across two
    terrain edges (the pad is several edge fixtures) is reported as up after touching the second
    edge. With the raw flags, 14 of the heuristic's landings on seeds 0..49 came to rest on the pad
    with a leg reported up (29/50 successes; 43/50 with the recomputed flags). Otherwise the
    observation is LunarLander-v3's.

    Every other reward component of the base env (shaping, fuel) is dropped; the base env's reward
    is kept in ``info["base_reward"]``.
    """

    def __init__(self, render_mode: str | None = None, max_steps: int = 300, **kwargs):
        kwargs.pop("continuous", None)
        super().__init__(render_mode=render_mode, continuous=False, **kwargs)
        # LunarLander records its own positional args for pickling; record ours instead
        EzPickle.__init__(self, render_mode=render_mode, max_steps=max_steps, **kwargs)
        self.max_steps = int(max_steps)
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        # LunarLander.reset() ends with one no-op self.step(0): that step is part of reset.
        obs, info = super().reset(seed=seed, options=options)
        self._t = 0
        return self._fix_leg_contacts(obs), info

    def _fix_leg_contacts(self, obs: np.ndarray) -> np.ndarray:
        for i, leg in enumerate(self.legs):
            touching = any(edge.contact.touching for edge in leg.contacts)
            leg.ground_contact = touching
            obs[6 + i] = 1.0 if touching else 0.0
        return obs

    def step(self, action):
        obs, base_reward, base_terminated, _, info = super().step(action)
        obs = self._fix_leg_contacts(obs)
        self._t += 1
        crashed = bool(self.game_over or abs(float(obs[0])) >= 1.0)
        both_legs = bool(obs[6] > 0.5 and obs[7] > 0.5)
        rested = not self.lander.awake
        success = rested and both_legs and not crashed
        terminated = bool(base_terminated or crashed or rested)
        truncated = (not terminated) and self._t >= self.max_steps
        info = dict(info)
        info["base_reward"] = float(base_reward)
        if terminated or truncated:
            info["is_success"] = bool(success)
        return obs, (1.0 if success else 0.0), terminated, truncated, info


# ----------------------------------------------------------------------------------------------
# Reacher

REACHER_SUCCESS_RADIUS = 0.01  # metres
_L0 = 0.1  # shoulder -> elbow (mjcf/reacher.xml: body1 at x=0.1)
_L1 = 0.11  # elbow -> fingertip (fingertip body at x=0.11)
_TORQUE_SCALE = 0.05  # pybullet_envs Reacher.apply_action: torque = 0.05 * clip(a, -1, 1)
_TIMESTEP = 0.0165  # pybullet_envs ReacherBulletEnv scene: timestep 0.0165, frame_skip 1, g = 0


class _DirectClient:
    """A headless pybullet client with its ``physicsClientId`` bound to every call.

    What ``pybullet_utils.bullet_client.BulletClient`` does, without its ``options=''`` argument,
    which makes pybullet print ``argv[0]=`` to stdout on every connect (64 lines per vector env).
    """

    def __init__(self, pybullet):
        self._pb = pybullet
        self._client = pybullet.connect(pybullet.DIRECT)

    def __getattr__(self, name):
        attr = getattr(self._pb, name)
        if callable(attr) and not isinstance(attr, type):
            attr = functools.partial(attr, physicsClientId=self._client)
        return attr


class SparseReacher(gym.Env):
    """PyBullet Reacher (``pybullet_data/mjcf/reacher.xml``) with a sparse reach reward.

    Physics as ``pybullet_envs.gym_manipulator_envs.ReacherBulletEnv``: no gravity, 0.0165 s per
    step (one sub-step, 5 solver iterations), torques ``0.05 * clip(a, -1, 1)`` N·m on the
    shoulder (``joint0``, unlimited) and the elbow (``joint1``, limits ±3 rad). At reset the two
    joint angles are uniform in [-3.14, 3.14] (the elbow clipped to its ±3 rad limits) with zero
    velocity, and the target is drawn uniformly in the reachable disc: radius in [0.03, 0.20] m
    from the shoulder (the fingertip reaches 0.018--0.21 m), by rejection from the square
    [-0.2, 0.2]^2. (pybullet_envs draws it from [-0.27, 0.27]^2, partly out of reach.)

    Actions: ``Box(-1, 1, (2,), float32)``, the two normalised torques.

    Observation (float32, 10-d), like pybullet_envs' Reacher but with sin/cos for both joints::

        [target_x, target_y,             # target relative to the shoulder (the arm base)
         to_target_x, to_target_y,       # fingertip - target (pybullet_envs' sign)
         cos(theta), sin(theta), 0.1*theta_dot,     # shoulder
         cos(gamma), sin(gamma), 0.1*gamma_dot]     # elbow

    Reward, after every step: with ``d`` the fingertip--target distance (metres, 3-D, both at
    z = 0.01), ``r = 1 - d / 0.01`` if ``d < 0.01`` else ``0`` (so r is in (0, 1] and 0 at and
    beyond the 1 cm boundary). Reaching does **not** end the episode: there is no termination at
    all (``terminated`` is always False), and the episode is **truncated** after ``max_steps``
    (default 150) steps; staying on the target keeps earning reward. ``info["is_success"]`` (on
    the last step) is True iff the fingertip was within 1 cm at least once, i.e. iff the return
    is > 0. ``info["distance"]`` is ``d`` on every step.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 60}

    # A PyBullet physics client lives in its process only: a pickled copy would point at a client id
    # that does not exist where it is unpickled. ppod train then checkpoints without the running
    # world and restarts the episodes on --resume.
    def __getstate__(self):
        raise TypeError(f"{type(self).__name__} holds a PyBullet client and cannot be pickled")

    def __setstate__(self, state):
        raise TypeError(f"{type(self).__name__} holds a PyBullet client and cannot be unpickled")

    def __init__(self, render_mode: str | None = None, max_steps: int = 150):
        import pybullet
        import pybullet_data

        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"unsupported render_mode {render_mode!r}")
        self.render_mode = render_mode
        self.max_steps = int(max_steps)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(10,), dtype=np.float32)

        self._pb = pybullet
        self._p = _DirectClient(pybullet)
        p = self._p
        p.resetSimulation()
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1)
        p.setGravity(0, 0, 0)
        p.setDefaultContactERP(0.9)
        p.setPhysicsEngineParameter(fixedTimeStep=_TIMESTEP, numSolverIterations=5, numSubSteps=1)
        bodies = p.loadMJCF(
            os.path.join(pybullet_data.getDataPath(), "mjcf", "reacher.xml"),
            flags=pybullet.URDF_USE_SELF_COLLISION | pybullet.URDF_USE_SELF_COLLISION_EXCLUDE_ALL_PARENTS,
        )
        self._joints: dict[str, tuple[int, int]] = {}
        self._links: dict[str, tuple[int, int]] = {}
        for b in bodies:
            for j in range(p.getNumJoints(b)):
                info = p.getJointInfo(b, j)
                self._joints[info[1].decode()] = (b, j)
                self._links[info[12].decode()] = (b, j)
                # pybullet enables velocity motors by default: switch them off (pybullet_envs does)
                p.setJointMotorControl2(b, j, pybullet.VELOCITY_CONTROL, force=0)
        for name in ("joint0", "joint1", "target_x", "target_y"):
            if name not in self._joints:
                raise RuntimeError(f"reacher.xml: joint {name!r} not found")
        for name in ("fingertip", "target"):
            if name not in self._links:
                raise RuntimeError(f"reacher.xml: link {name!r} not found")
        self._t = 0
        self._ever_reached = False

    # -- state access (also used by tests and the scripted controller) --------------------------
    def _joint_state(self, name: str) -> tuple[float, float]:
        b, j = self._joints[name]
        pos, vel, _, _ = self._p.getJointState(b, j)
        return float(pos), float(vel)

    def _set_joint(self, name: str, pos: float, vel: float = 0.0) -> None:
        b, j = self._joints[name]
        self._p.resetJointState(b, j, targetValue=float(pos), targetVelocity=float(vel))

    def _link_pos(self, name: str) -> np.ndarray:
        b, j = self._links[name]
        return np.asarray(self._p.getLinkState(b, j)[0], dtype=np.float64)

    def set_state(self, theta: float, gamma: float, target_xy=None, theta_dot=0.0, gamma_dot=0.0):
        """Place the arm (and optionally the target) directly; returns the new observation."""
        self._set_joint("joint0", theta, theta_dot)
        self._set_joint("joint1", gamma, gamma_dot)
        if target_xy is not None:
            self._set_joint("target_x", target_xy[0])
            self._set_joint("target_y", target_xy[1])
        return self._obs()

    def fingertip(self) -> np.ndarray:
        """World position of the fingertip (3,)."""
        return self._link_pos("fingertip")

    def target(self) -> np.ndarray:
        """World position of the target (3,)."""
        return self._link_pos("target")

    def distance(self) -> float:
        return float(np.linalg.norm(self.fingertip() - self.target()))

    @staticmethod
    def reward_for_distance(d: float) -> float:
        return 1.0 - d / REACHER_SUCCESS_RADIUS if d < REACHER_SUCCESS_RADIUS else 0.0

    def _obs(self) -> np.ndarray:
        theta, theta_dot = self._joint_state("joint0")
        gamma, gamma_dot = self._joint_state("joint1")
        tx, _ = self._joint_state("target_x")
        ty, _ = self._joint_state("target_y")
        to_target = self.fingertip() - self.target()
        return np.array(
            [
                tx,
                ty,
                to_target[0],
                to_target[1],
                math.cos(theta),
                math.sin(theta),
                0.1 * theta_dot,
                math.cos(gamma),
                math.sin(gamma),
                0.1 * gamma_dot,
            ],
            dtype=np.float32,
        )

    # -- gymnasium API --------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        while True:
            txy = rng.uniform(-0.2, 0.2, size=2)
            if 0.03 <= np.linalg.norm(txy) <= 0.2:
                break
        theta = rng.uniform(-3.14, 3.14)
        gamma = float(np.clip(rng.uniform(-3.14, 3.14), -3.0, 3.0))
        obs = self.set_state(theta, gamma, txy)
        self._t = 0
        self._ever_reached = False
        return obs, {"distance": self.distance()}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"non-finite action {action!r}")
        p = self._p
        for name, u in (("joint0", a[0]), ("joint1", a[1])):
            b, j = self._joints[name]
            p.setJointMotorControl2(b, j, self._pb.TORQUE_CONTROL, force=_TORQUE_SCALE * float(u))
        p.stepSimulation()
        self._t += 1
        d = self.distance()
        reward = self.reward_for_distance(d)
        if reward > 0.0:
            self._ever_reached = True
        truncated = self._t >= self.max_steps
        info = {"distance": d}
        if truncated:
            info["is_success"] = bool(self._ever_reached)
        return self._obs(), float(reward), False, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        p = self._p
        view = p.computeViewMatrix(
            cameraEyePosition=[0, -0.25, 0.45], cameraTargetPosition=[0, 0, 0], cameraUpVector=[0, 0, 1]
        )
        proj = p.computeProjectionMatrixFOV(fov=60, aspect=1.0, nearVal=0.01, farVal=2.0)
        _, _, rgba, _, _ = p.getCameraImage(128, 128, view, proj, renderer=self._pb.ER_TINY_RENDERER)
        return np.asarray(rgba, dtype=np.uint8).reshape(128, 128, 4)[..., :3].copy()

    def close(self):
        if getattr(self, "_p", None) is not None:
            try:
                self._p.disconnect()
            except Exception:  # already disconnected
                pass
            self._p = None
        super().close()
