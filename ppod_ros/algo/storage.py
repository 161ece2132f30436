"""Rollout storage for PPO / PPO+D: per-env write pointers, GAE(lambda), minibatches.

Layout (numpy, time-major, ``T = num_steps``, ``N = num_envs``). Row ``t`` of env ``i`` is one
transition ``(s_t, a_t, r_t, s_{t+1})``:

=============== ====================== ====================================================
``obs``          (T, N, *obs_shape)     ``s_t`` as fed to the model (frame stack included);
                                         uint8 for images, so 1000 x 14 x 84x84x12 is 1.2 GB
``hidden``       (T, N, H) float32      recurrent state passed to ``act`` at ``s_t`` (before
                                         the start mask; the model applies ``starts``)
``starts``       (T, N) float32         1 where ``s_t`` is the first observation of an episode
``actions``      (T, N, A) float32      the *executed* ``a_t`` (discrete: the index)
``logps``        (T, N) float32         behaviour ``log mu(a_t|s_t)`` (0 for replayed steps)
``values``       (T, N) float32         ``V(s_t)`` at collection time
``rewards``      (T, N) float32         ``r_t`` received on arriving in ``s_{t+1}``
``terminated``   (T, N) bool            ``s_{t+1}`` is terminal
``truncated``    (T, N) bool            ``s_{t+1}`` ends the episode by time limit
``final_values`` (T, N) float32         ``V(s_{t+1})`` of the truncated state (used only where
                                         ``truncated`` and not ``terminated``)
=============== ====================== ====================================================

Each env has its own write pointer: :meth:`RolloutStorage.insert` writes one row for each of the
given env ids, so slots may fill at different rates (a replayed slot answers faster than a live
one). :attr:`RolloutStorage.full` is true once every env holds ``num_steps`` rows.

GAE with the truncation rule (ARCHITECTURE.md), ``done_t = terminated_t or truncated_t``::

    delta_t = r_t + gamma * (V_{t+1} * (1 - done_t) + truncated_t * (1 - terminated_t) * Vfinal_t) - V_t
    A_t     = delta_t + gamma * lam * (1 - done_t) * A_{t+1}
    R_t     = A_t + V_t                                    (value targets)

where ``V_{t+1}`` is the next row's stored value and, for the last row, ``last_values`` (the
value of the observation that follows the rollout). When an episode ends at ``t`` the next row is
the first step of the next episode, whose value is masked out by ``1 - done_t``; a time-limit
truncation instead bootstraps from the value of the truncated state ``Vfinal_t``. The
``(1 - terminated_t)`` factor makes termination win if a source sets both flags (a terminal
state has no future value); it is a no-op whenever the flags are exclusive.

Minibatches (:meth:`RolloutStorage.minibatches`) are dicts of torch tensors, always time-major
so that they go straight into ``ActorCritic.evaluate``:

* feed-forward: the ``T*N`` transitions are shuffled and split into ``num_minibatches`` parts;
  each part is a length-1 "sequence" ``(1, B, ...)``.
* recurrent: the envs are shuffled and split into ``num_minibatches`` groups; each minibatch is
  the whole ``(T, n)`` sequence of its envs with ``hidden0`` = the hidden state stored at
  ``t = 0`` and the ``starts`` mask, so the GRU is re-run exactly as during the rollout. (When
  there are fewer envs than minibatches, the number of minibatches is reduced to ``N``.)

Advantage normalisation is over the whole rollout, ``(A - mean) / (std + 1e-5)`` once per
update, as in pytorch-a2c-ppo-acktr (the code base of the paper); SB3 normalises per minibatch
instead. Whole-rollout statistics keep recurrent minibatches, which can be small groups of envs
with very different returns, on one scale.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

__all__ = ["RolloutStorage"]


def _np(x, dtype=None) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def _permutation(n: int, generator) -> np.ndarray:
    if isinstance(generator, torch.Generator):
        return torch.randperm(n, generator=generator).numpy()
    if isinstance(generator, np.random.Generator):
        return generator.permutation(n)
    if generator is None:
        return torch.randperm(n).numpy()
    return np.random.default_rng(generator).permutation(n)


class RolloutStorage:
    """Fixed-size on-policy rollout buffer with per-env write pointers (see module docstring)."""

    ADV_EPS = 1e-5

    def __init__(self, num_steps: int, num_envs: int, obs_shape, obs_dtype, action_dim: int, hidden_size: int):
        self.num_steps = T = int(num_steps)
        self.num_envs = N = int(num_envs)
        self.obs_shape = tuple(int(s) for s in obs_shape)
        self.obs_dtype = np.dtype(obs_dtype)
        self.action_dim = int(action_dim)
        self.hidden_size = int(hidden_size)
        self.obs = np.zeros((T, N, *self.obs_shape), dtype=self.obs_dtype)
        self.hidden = np.zeros((T, N, self.hidden_size), dtype=np.float32)
        self.starts = np.zeros((T, N), dtype=np.float32)
        self.actions = np.zeros((T, N, self.action_dim), dtype=np.float32)
        self.logps = np.zeros((T, N), dtype=np.float32)
        self.values = np.zeros((T, N), dtype=np.float32)
        self.rewards = np.zeros((T, N), dtype=np.float32)
        self.terminated = np.zeros((T, N), dtype=bool)
        self.truncated = np.zeros((T, N), dtype=bool)
        self.final_values = np.zeros((T, N), dtype=np.float32)
        self.advantages = np.zeros((T, N), dtype=np.float32)
        self.returns = np.zeros((T, N), dtype=np.float32)
        self.ptr = np.zeros(N, dtype=np.int64)
        self.returns_computed = False

    # ------------------------------------------------------------------ filling
    def insert(
        self, env_ids, obs, hidden, starts, actions, logps, values, rewards, terminated, truncated, final_values=None
    ) -> None:
        """Write one transition for each env in ``env_ids`` (arrays are over those envs, in order).

        ``hidden`` may be ``None`` for feed-forward models and ``final_values`` ``None`` when no
        env was truncated. Each env's pointer advances by one; writing to a full env raises.
        """
        ids = np.atleast_1d(_np(env_ids, np.int64))
        k = ids.shape[0]
        if k == 0:
            return
        if np.unique(ids).shape[0] != k:
            raise ValueError(f"duplicate env ids in insert: {ids.tolist()}")
        if ids.min() < 0 or ids.max() >= self.num_envs:
            raise IndexError(f"env ids {ids.tolist()} out of range for {self.num_envs} envs")
        t = self.ptr[ids]
        if (t >= self.num_steps).any():
            full = ids[t >= self.num_steps].tolist()
            raise RuntimeError(f"rollout storage full for envs {full}; call reset() after the update")
        self.obs[t, ids] = _np(obs).reshape(k, *self.obs_shape)
        if self.hidden_size:
            self.hidden[t, ids] = _np(hidden, np.float32).reshape(k, self.hidden_size)
        self.starts[t, ids] = _np(starts, np.float32).reshape(k)
        self.actions[t, ids] = _np(actions, np.float32).reshape(k, self.action_dim)
        self.logps[t, ids] = _np(logps, np.float32).reshape(k)
        self.values[t, ids] = _np(values, np.float32).reshape(k)
        self.rewards[t, ids] = _np(rewards, np.float32).reshape(k)
        self.terminated[t, ids] = _np(terminated, bool).reshape(k)
        self.truncated[t, ids] = _np(truncated, bool).reshape(k)
        self.final_values[t, ids] = 0.0 if final_values is None else _np(final_values, np.float32).reshape(k)
        self.ptr[ids] = t + 1
        self.returns_computed = False

    @property
    def full(self) -> bool:
        """Every env holds ``num_steps`` transitions."""
        return bool((self.ptr >= self.num_steps).all())

    def env_full(self, env_id: int) -> bool:
        return bool(self.ptr[env_id] >= self.num_steps)

    def reset(self) -> None:
        """Rewind all write pointers (after the update); the arrays are overwritten in place."""
        self.ptr[:] = 0
        self.returns_computed = False

    def subset(self, env_ids) -> RolloutStorage:
        """A new storage holding a copy of the given envs' rows (in that order), pointers included:
        the update of a rollout some envs could not finish (their source was lost) runs on the rest."""
        ids = np.asarray(env_ids, dtype=np.int64).reshape(-1)
        sub = RolloutStorage.__new__(RolloutStorage)
        sub.num_steps, sub.num_envs = self.num_steps, int(ids.shape[0])
        sub.obs_shape, sub.obs_dtype = self.obs_shape, self.obs_dtype
        sub.action_dim, sub.hidden_size = self.action_dim, self.hidden_size
        for name in self._PER_ENV:
            setattr(sub, name, np.ascontiguousarray(getattr(self, name)[:, ids]))
        sub.ptr = self.ptr[ids].copy()
        sub.returns_computed = False
        return sub

    _PER_ENV = (
        "obs",
        "hidden",
        "starts",
        "actions",
        "logps",
        "values",
        "rewards",
        "terminated",
        "truncated",
        "final_values",
        "advantages",
        "returns",
    )

    def _require_full(self, what: str) -> None:
        if not self.full:
            raise RuntimeError(f"{what} needs a full rollout; env pointers are {self.ptr.tolist()} of {self.num_steps}")

    # ------------------------------------------------------------------ returns
    def compute_returns(self, last_values, gamma: float, lam: float) -> None:
        """GAE(lambda) advantages and returns with the truncation rule (module docstring).

        ``last_values (N,)`` = ``V`` of each env's observation after its last stored row.
        """
        self._require_full("compute_returns")
        last = _np(last_values, np.float64).reshape(self.num_envs)
        values = self.values.astype(np.float64)
        rewards = self.rewards.astype(np.float64)
        done = self.terminated | self.truncated
        not_done = 1.0 - done.astype(np.float64)
        boot = (self.truncated & ~self.terminated) * self.final_values.astype(np.float64)
        gae = np.zeros(self.num_envs)
        adv = np.empty((self.num_steps, self.num_envs))
        for t in range(self.num_steps - 1, -1, -1):
            next_v = last if t == self.num_steps - 1 else values[t + 1]
            delta = rewards[t] + gamma * (next_v * not_done[t] + boot[t]) - values[t]
            gae = delta + gamma * lam * not_done[t] * gae
            adv[t] = gae
        self.advantages[:] = adv
        self.returns[:] = adv + values
        self.returns_computed = True

    def normalized_advantages(self) -> np.ndarray:
        a = self.advantages
        std = a.std(ddof=1) if a.size > 1 else 0.0
        return ((a - a.mean()) / (std + self.ADV_EPS)).astype(np.float32)

    # ------------------------------------------------------------------ minibatches
    def minibatches(
        self, num_minibatches: int, recurrent: bool, normalize_advantages: bool = True, generator=None
    ) -> Iterator[dict[str, torch.Tensor]]:
        """Yield time-major minibatches (see module docstring).

        Keys: ``obs (T', n, *obs)``, ``hidden0 (n, H)``, ``starts``, ``logps``, ``values``,
        ``returns``, ``advantages`` (all ``(T', n)``) and ``actions (T', n, A)``; ``T' = 1`` for
        feed-forward minibatches. ``generator``: a ``torch.Generator``, a ``numpy`` Generator, an
        int seed or ``None`` (torch's global RNG).
        """
        self._require_full("minibatches")
        if not self.returns_computed:
            raise RuntimeError("call compute_returns() before minibatches()")
        adv = self.normalized_advantages() if normalize_advantages else self.advantages
        T, N = self.num_steps, self.num_envs
        if recurrent:
            groups = np.array_split(_permutation(N, generator), min(int(num_minibatches), N))
            for g in groups:
                g = np.sort(g)
                yield {
                    "obs": torch.from_numpy(self.obs[:, g]),
                    "hidden0": torch.from_numpy(self.hidden[0, g]),
                    "starts": torch.from_numpy(self.starts[:, g]),
                    "actions": torch.from_numpy(self.actions[:, g]),
                    "logps": torch.from_numpy(self.logps[:, g]),
                    "values": torch.from_numpy(self.values[:, g]),
                    "returns": torch.from_numpy(self.returns[:, g]),
                    "advantages": torch.from_numpy(np.ascontiguousarray(adv[:, g])),
                }
            return
        flat = {
            "obs": self.obs.reshape(T * N, *self.obs_shape),
            "hidden0": self.hidden.reshape(T * N, self.hidden_size),
            "starts": self.starts.reshape(T * N),
            "actions": self.actions.reshape(T * N, self.action_dim),
            "logps": self.logps.reshape(T * N),
            "values": self.values.reshape(T * N),
            "returns": self.returns.reshape(T * N),
            "advantages": adv.reshape(T * N),
        }
        for idx in np.array_split(_permutation(T * N, generator), min(int(num_minibatches), T * N)):
            mb = {k: torch.from_numpy(v[idx]) for k, v in flat.items()}
            for k in mb:
                if k != "hidden0":
                    mb[k] = mb[k].unsqueeze(0)
            yield mb
