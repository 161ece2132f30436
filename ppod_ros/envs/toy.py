"""Two small, fast environments that ship with the tests.

* :class:`Corridor` (``ppod_ros/Corridor-v0``): a combination-lock corridor, a sparse
  hard-exploration task that one demonstration makes easy.
* :class:`MemoryCue` (``ppod_ros/MemoryCue-v0``, image; ``ppod_ros/MemoryCueVector-v0``, vector):
  a cue shown only at the first step must be recalled several steps later; needs memory.

Both set ``info["is_success"]`` on the step that ends the episode.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = ["Corridor", "MemoryCue", "corridor_random_success_probability"]


def corridor_random_success_probability(length: int, n_actions: int, max_steps: int, n_start: int) -> float:
    """Exact probability that a uniformly random policy solves :class:`Corridor` in one episode.

    Dynamic programme over (cell, steps used): every action is correct with probability
    ``1/n_actions`` whatever the cell, a correct one advances, a wrong one returns to cell 0.
    """
    p = 1.0 / n_actions
    dist = np.zeros(length)
    dist[:n_start] = 1.0 / n_start
    solved = 0.0
    for _ in range(max_steps):
        new = np.zeros(length)
        solved += dist[length - 1] * p
        new[1:] += dist[:-1] * p
        new[0] += dist.sum() * (1.0 - p)
        dist = new
    return float(solved)


class Corridor(gym.Env):
    """Combination-lock corridor: sparse reward, hard exploration, one demonstration suffices.

    Cells ``0 .. L-1`` (``length`` L, default 12). Each cell ``c`` has one correct action
    ``layout[c]`` out of ``n_actions`` K (default 4), drawn once from ``layout_seed`` (default 0):
    the layout is fixed for the env, **not** redrawn per episode, so one demonstration shows the
    whole combination. In cell ``c`` the correct action moves to ``c + 1`` (from ``L-1``: reaches
    the goal); any other action sends the agent back to cell 0.

    * Start: uniform over cells ``0 .. n_start-1`` (default 3) -- all on the path of a
      demonstration that starts in cell 0 (``reset(options={"start": c})`` forces the start;
      ``make_demos(..., reset_options={"start": 0})``), and a wrong action always leads back to
      cell 0. A demo from a later start leaves at most ``n_start - 1`` cells to discover by
      exploration (a 1/K^2 event), which in the check below made no difference.
    * Reward: 1 on reaching the goal (``terminated=True``, ``is_success=True``), else 0.
    * Time limit: ``max_steps`` (default ``3 L`` = 36) steps, then ``truncated=True``.
    * Observation: float32 ``(L + noise_dims,)``: one-hot of the current cell, then
      ``noise_dims`` (default 0) dims of i.i.d. uniform [-1, 1) noise (from the episode's seed).
    * Actions: ``Discrete(K)``.

    **Random-policy success probability.** Under a uniform random policy each action is correct
    with probability q = 1/K independently of the state. Starting in cell s, success needs the
    ``L - s`` first actions all correct, or -- after the last wrong action, which resets to cell 0
    at some step tau in 1 .. T-L -- L correct actions in a row. By the union bound, averaged over
    the n start cells::

        P  <=  (1/n) * sum_{s<n} q^(L-s)  +  (T - L) * q^L

    For L = 12, K = 4, T = 36, n = 3: (4^-12 + 4^-11 + 4^-10)/3 + 24 * 4^-12
    = 4.2e-7 + 1.43e-6 = 1.85e-6 per episode; the exact value
    (:func:`corridor_random_success_probability`) is 1.49e-6. About 3,000 episodes fit in 1e5
    frames, so vanilla PPO, whose policy stays near uniform without any reward, expects
    ~0.005 successes in that budget, whereas a single demonstration shows the 12-step
    combination.

    Measured with a standalone PPO (8 envs x 128-step rollouts, 64x64 tanh MLPs, 4 epochs, lr
    3e-4, entropy 0.01) on the defaults: vanilla PPO had 0 successes in 1e5 frames (2 of 2
    seeds); with one demonstration (from cell 0) replayed as whole episodes with probability
    rho = 0.1, logp 0, no self-imitation, live success was 100 % by ~40-50k frames (3 of 3
    seeds; L = 16 and noise_dims = 2 also by 1e5; a demo starting in cell 2, 2 of 2 seeds).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        length: int = 12,
        n_actions: int = 4,
        n_start: int = 3,
        max_steps: int | None = None,
        layout_seed: int = 0,
        noise_dims: int = 0,
    ):
        if length < 2 or n_actions < 2 or not 1 <= n_start <= length:
            raise ValueError("need length >= 2, n_actions >= 2, 1 <= n_start <= length")
        self.length = int(length)
        self.n_actions = int(n_actions)
        self.n_start = int(n_start)
        self.max_steps = int(max_steps) if max_steps is not None else 3 * self.length
        self.layout_seed = int(layout_seed)
        self.noise_dims = int(noise_dims)
        self.layout = np.random.default_rng(self.layout_seed).integers(0, self.n_actions, size=self.length)
        self.action_space = spaces.Discrete(self.n_actions)
        lo = np.concatenate([np.zeros(self.length), -np.ones(self.noise_dims)]).astype(np.float32)
        hi = np.ones(self.length + self.noise_dims, dtype=np.float32)
        self.observation_space = spaces.Box(lo, hi, dtype=np.float32)
        self.cell = 0
        self._t = 0

    def random_success_probability(self) -> float:
        return corridor_random_success_probability(self.length, self.n_actions, self.max_steps, self.n_start)

    def correct_action(self, cell: int | None = None) -> int:
        """The action that advances from ``cell`` (default: the current cell)."""
        return int(self.layout[self.cell if cell is None else cell])

    def _obs(self) -> np.ndarray:
        obs = np.zeros(self.length + self.noise_dims, dtype=np.float32)
        if self.cell < self.length:
            obs[self.cell] = 1.0
        if self.noise_dims:
            obs[self.length :] = self.np_random.uniform(-1.0, 1.0, size=self.noise_dims)
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        start = (options or {}).get("start")
        if start is None:
            start = int(self.np_random.integers(0, self.n_start))
        if not 0 <= int(start) < self.length:
            raise ValueError(f"start cell {start} outside 0..{self.length - 1}")
        self.cell = int(start)
        self._t = 0
        return self._obs(), {"cell": self.cell}

    def step(self, action):
        a = int(np.asarray(action).reshape(-1)[0])
        if not 0 <= a < self.n_actions:
            raise ValueError(f"action {action!r} outside Discrete({self.n_actions})")
        self._t += 1
        reward, terminated = 0.0, False
        if a == self.layout[self.cell]:
            self.cell += 1
            if self.cell == self.length:
                reward, terminated = 1.0, True
        else:
            self.cell = 0
        truncated = (not terminated) and self._t >= self.max_steps
        info = {"cell": self.cell}
        if terminated or truncated:
            info["is_success"] = bool(terminated)
        return self._obs(), reward, terminated, truncated, info


class MemoryCue(gym.Env):
    """Remember a cue shown once: solvable only with memory (a memoryless policy gets 0.5).

    An episode is ``delay + 2`` steps. The cue ``c`` (0 or 1, uniform per episode) is visible only
    in the first observation ``s_0``; ``s_1 .. s_delay`` (``delay`` default 8) are blank; the last
    observation ``s_{delay+1}`` is a "query" frame, identical for both cues. Actions
    (``Discrete(2)``) in ``s_0 .. s_delay`` have no effect and earn 0; the action ``a`` taken in the
    query state ends the episode (``terminated=True``) with reward 1 and ``is_success=True`` iff
    ``a == c``, else reward 0. There is no truncation.

    Observation modes (``obs_mode``):

    * ``"image"`` (default): uint8 ``(size, size, 3)``, ``size`` default 36, the smallest input the
      Nature CNN (8x8/4, 4x4/2, 3x3/1) accepts. Cue 0: the left half red (255, 0, 0); cue 1: the
      right half blue (0, 0, 255) (so colour and position both tell them apart); blank: all
      zeros; query: all mid-grey (128).
    * ``"vector"``: float32 ``(3,)`` = ``[c == 0 shown, c == 1 shown, query]``; blank is zeros.

    With frame stacking the cue must drop out of the stack before the query, i.e. ``delay`` must
    be at least the stack size (8 > the usual 4) for memory to be required; recurrent training
    must back-propagate through the whole episode (``delay + 2`` steps).
    """

    metadata = {"render_modes": []}

    def __init__(self, delay: int = 8, obs_mode: str = "image", size: int = 36):
        if obs_mode not in ("image", "vector"):
            raise ValueError(f"obs_mode must be 'image' or 'vector', not {obs_mode!r}")
        if delay < 0:
            raise ValueError("delay must be >= 0")
        self.delay = int(delay)
        self.obs_mode = obs_mode
        self.size = int(size)
        self.action_space = spaces.Discrete(2)
        if obs_mode == "image":
            self.observation_space = spaces.Box(0, 255, shape=(self.size, self.size, 3), dtype=np.uint8)
        else:
            self.observation_space = spaces.Box(0.0, 1.0, shape=(3,), dtype=np.float32)
        self.cue = 0
        self._t = 0

    @property
    def query_step(self) -> int:
        """Index t of the query observation s_t."""
        return self.delay + 1

    def _obs(self) -> np.ndarray:
        t = self._t
        if self.obs_mode == "vector":
            obs = np.zeros(3, dtype=np.float32)
            if t == 0:
                obs[self.cue] = 1.0
            elif t == self.query_step:
                obs[2] = 1.0
            return obs
        obs = np.zeros((self.size, self.size, 3), dtype=np.uint8)
        half = self.size // 2
        if t == 0:
            if self.cue == 0:
                obs[:, :half, 0] = 255
            else:
                obs[:, half:, 2] = 255
        elif t == self.query_step:
            obs[:] = 128
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        cue = (options or {}).get("cue")
        self.cue = int(self.np_random.integers(0, 2)) if cue is None else int(cue)
        if self.cue not in (0, 1):
            raise ValueError(f"cue must be 0 or 1, not {cue!r}")
        self._t = 0
        return self._obs(), {}

    def step(self, action):
        a = int(np.asarray(action).reshape(-1)[0])
        if a not in (0, 1):
            raise ValueError(f"action {action!r} outside Discrete(2)")
        if self._t > self.query_step:
            raise RuntimeError("step() after the episode ended; call reset()")
        info = {}
        if self._t == self.query_step:
            success = a == self.cue
            self._t += 1
            info["is_success"] = bool(success)
            # the terminal observation: blank
            obs = (
                np.zeros(3, dtype=np.float32)
                if self.obs_mode == "vector"
                else np.zeros((self.size, self.size, 3), dtype=np.uint8)
            )
            return obs, (1.0 if success else 0.0), True, False, info
        self._t += 1
        return self._obs(), 0.0, False, False, info
