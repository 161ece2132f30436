"""GAIL baseline: a discriminator on (s, a) whose reward replaces the environment reward in PPO.

The discriminator ``D(s, a) = sigmoid(f(s, a))`` estimates the probability that ``(s, a)`` comes
from the expert. It is trained with binary cross-entropy, expert pairs labelled 1 and policy pairs
labelled 0 (as in pytorch-a2c-ppo-acktr's GAIL, the code base of the paper)::

    L_D = BCE(f(s_E, a_E), 1) + BCE(f(s_pi, a_pi), 0) + grad_pen * E[(||grad_x f(x_mix)||_2 - 1)^2]

with the optional gradient penalty on random interpolations ``x_mix`` of expert and policy inputs
(``grad_pen``, default 10 as there; 0 disables it). The policy reward (``gail.reward``) is::

    logit (default):  r(s, a) = log D - log(1 - D) = f(s, a),            clipped to [-reward_clip, reward_clip]
    positive:         r(s, a) = -log(1 - D(s, a)) = softplus(f(s, a)),   clipped to [0, reward_clip]

Both grow as the policy fools the discriminator. ``logit`` is what the paper's code base gives PPO
(which also divides it by a running std of its discounted sum; not done here); it is 0 where the
discriminator cannot tell (D = 1/2). ``positive`` (Ho and Ermon's form) pays about
0.69 for every step the policy survives there, so on tasks that end at their goal (the arenas, the
corridor) it rewards *not* finishing: a survival bonus no expert showed.

Inputs: vector observations go through an MLP together with the action; camera observations
(uint8 ``(H, W, 3k)``, scaled by 1/255) through a small CNN whose features are concatenated with
the action. Discrete actions are one-hot encoded, continuous ones used as they are.

:func:`relabel_rewards` writes the discriminator reward into a :class:`RolloutStorage` *before*
``compute_returns``, so the GAIL reward actually drives the PPO update (the authors' public code
computed it but never put it into the rollouts).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ppod_ros.algo.models import _ACTIVATIONS, _init_layer, action_space_info, to_tensor
from ppod_ros.algo.storage import RolloutStorage
from ppod_ros.core.config import GailConfig

__all__ = ["Discriminator", "GailReward", "relabel_rewards"]


class Discriminator(nn.Module):
    """``f(s, a)`` logits; ``D = sigmoid(f)`` is the probability that ``(s, a)`` is expert data.

    Settings: :class:`ppod_ros.core.config.GailConfig` (``hidden``, ``activation``, ``lr``,
    ``grad_pen``, ``reward_clip``, ``cnn_features``).
    """

    def __init__(self, obs_shape, obs_dtype, action_space, cfg: GailConfig | None = None):
        super().__init__()
        self.cfg = GailConfig() if cfg is None else cfg
        self.obs_shape = tuple(int(s) for s in obs_shape)
        self.obs_dtype = np.dtype(obs_dtype)
        self.discrete, self.n_outputs, self.action_dim = action_space_info(action_space)
        self.is_image = self.obs_dtype == np.uint8 and len(self.obs_shape) == 3
        if self.is_image:
            h, w, c = self.obs_shape
            self.encoder = nn.Sequential(
                nn.Conv2d(c, 32, 8, stride=4),
                nn.ReLU(),
                nn.Conv2d(32, 64, 4, stride=2),
                nn.ReLU(),
                nn.Conv2d(64, 32, 3, stride=1),
                nn.ReLU(),
                nn.Flatten(),
            )
            with torch.no_grad():
                flat = int(self.encoder(torch.zeros(1, c, h, w)).shape[1])
            feat = int(self.cfg.cnn_features)
            self.encoder.append(nn.Linear(flat, feat))
            self.encoder.append(nn.ReLU())
        else:
            self.encoder = nn.Sequential(nn.Flatten())
            feat = int(np.prod(self.obs_shape))
        act = _ACTIVATIONS[self.cfg.activation]
        layers: list[nn.Module] = []
        d = feat + self.n_outputs
        for hdim in self.cfg.hidden:
            layers += [_init_layer(nn.Linear(d, int(hdim)), math.sqrt(2.0)), act()]
            d = int(hdim)
        layers.append(_init_layer(nn.Linear(d, 1), 1.0))
        self.head = nn.Sequential(*layers)
        self.optimizer = torch.optim.Adam(self.parameters(), lr=float(self.cfg.lr))

    # ------------------------------------------------------------------ inputs
    def _obs(self, obs) -> torch.Tensor:
        x = to_tensor(obs)
        x = x.float().div(255.0) if x.dtype == torch.uint8 else x.float()
        if self.is_image:
            x = x.reshape(-1, *self.obs_shape).permute(0, 3, 1, 2)
        else:
            x = x.reshape(-1, *self.obs_shape)
        return x

    def _act(self, actions, n: int) -> torch.Tensor:
        a = to_tensor(actions, torch.float32).reshape(n, self.action_dim)
        if self.discrete:
            return F.one_hot(a[:, 0].long(), self.n_outputs).float()
        return a

    def _logits_from(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([self.encoder(x), a], dim=-1)).squeeze(-1)

    def logits(self, obs, actions) -> torch.Tensor:
        """``f(s, a)`` ``(B,)`` for batches of observations ``(B, *obs_shape)`` and actions ``(B, A)``."""
        x = self._obs(obs)
        return self._logits_from(x, self._act(actions, x.shape[0]))

    # ------------------------------------------------------------------ training
    def _grad_penalty(self, xe, ae, xp, ap) -> torch.Tensor:
        n = min(xe.shape[0], xp.shape[0])
        xe, ae, xp, ap = xe[:n], ae[:n], xp[:n], ap[:n]
        eps = torch.rand(n, *([1] * (xe.dim() - 1)))
        x = (eps * xe + (1 - eps) * xp).requires_grad_(True)
        eps_a = eps.reshape(n, 1)
        a = (eps_a * ae + (1 - eps_a) * ap).requires_grad_(True)
        out = self._logits_from(x, a)
        gx, ga = torch.autograd.grad(out.sum(), (x, a), create_graph=True)
        g = torch.cat([gx.reshape(n, -1), ga], dim=-1)
        return (g.norm(2, dim=-1) - 1.0).pow(2).mean()

    def update(self, expert_obs, expert_actions, policy_obs, policy_actions) -> float:
        """One Adam step on the BCE loss (+ gradient penalty) for one batch; returns the loss."""
        self.train()
        xe, xp = self._obs(expert_obs), self._obs(policy_obs)
        ae, ap = self._act(expert_actions, xe.shape[0]), self._act(policy_actions, xp.shape[0])
        fe, fp = self._logits_from(xe, ae), self._logits_from(xp, ap)
        loss = F.binary_cross_entropy_with_logits(fe, torch.ones_like(fe)) + F.binary_cross_entropy_with_logits(
            fp, torch.zeros_like(fp)
        )
        if float(self.cfg.grad_pen) > 0:
            loss = loss + float(self.cfg.grad_pen) * self._grad_penalty(xe, ae, xp, ap)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.last_stats = {
            "disc_loss": loss.item(),
            "expert_acc": (fe.detach() > 0).float().mean().item(),
            "policy_acc": (fp.detach() < 0).float().mean().item(),
        }
        return self.last_stats["disc_loss"]

    def fit(
        self,
        expert_obs,
        expert_actions,
        policy_obs,
        policy_actions,
        epochs: int = 1,
        batch_size: int = 128,
        generator: torch.Generator | None = None,
    ) -> float:
        """``epochs`` passes over the policy data in batches, each paired with a random expert batch.

        Returns the mean loss. Observations may be numpy or torch arrays of ``(B, *obs_shape)``.
        """
        pol_o, pol_a = to_tensor(policy_obs), to_tensor(policy_actions)
        exp_o, exp_a = to_tensor(expert_obs), to_tensor(expert_actions)
        n_pol, n_exp = pol_o.shape[0], exp_o.shape[0]
        losses = []
        for _ in range(int(epochs)):
            perm = torch.randperm(n_pol, generator=generator)
            for i in range(0, n_pol, batch_size):
                idx = perm[i : i + batch_size]
                eidx = torch.randint(n_exp, (idx.shape[0],), generator=generator)
                losses.append(self.update(exp_o[eidx], exp_a[eidx], pol_o[idx], pol_a[idx]))
        return float(np.mean(losses)) if losses else float("nan")

    # ------------------------------------------------------------------ reward
    @torch.no_grad()
    def reward(self, obs, actions, chunk: int = 4096) -> torch.Tensor:
        """The policy reward, shape ``(B,)``: ``f(s, a)`` clipped to ``[-reward_clip, reward_clip]``
        (``logit``), or ``softplus(f(s, a))`` clipped to ``[0, reward_clip]`` (``positive``)."""
        self.eval()
        obs, actions = to_tensor(obs), to_tensor(actions)
        n = obs.shape[0]
        out = [self.logits(obs[i : i + chunk], actions[i : i + chunk]) for i in range(0, n, chunk)]
        f = torch.cat(out) if out else torch.zeros(0)
        clip = float(self.cfg.reward_clip)
        if self.cfg.reward == "positive":
            return F.softplus(f).clamp(0.0, clip)
        if self.cfg.reward != "logit":
            raise ValueError(f"gail.reward must be 'logit' or 'positive', got {self.cfg.reward!r}")
        return f.clamp(-clip, clip)


def relabel_rewards(
    storage: RolloutStorage, disc: Discriminator, env_reward_coef: float = 0.0, chunk: int = 4096
) -> np.ndarray:
    """Replace ``storage.rewards`` by the discriminator reward (call before ``compute_returns``).

    ``r_t <- r_D(s_t, a_t) + env_reward_coef * r_t`` for every stored row (``env_reward_coef``
    0 = pure GAIL). Returns the new ``(T, N)`` reward array (also written into the storage).
    """
    T, N = storage.num_steps, storage.num_envs
    obs = storage.obs.reshape(T * N, *storage.obs_shape)
    actions = storage.actions.reshape(T * N, storage.action_dim)
    r = disc.reward(obs, actions, chunk=chunk).numpy().reshape(T, N).astype(np.float32)
    if env_reward_coef:
        r = r + np.float32(env_reward_coef) * storage.rewards
    storage.rewards[:] = r
    storage.returns_computed = False
    return storage.rewards


class GailReward:
    """The learner's reward transform for GAIL: before returns are computed, fit the discriminator
    on the expert pairs vs. this rollout's ``(s, a)``, then let its reward (``gail.reward``)
    replace the env reward in the rollout (the authors' code never let it reach the rollouts)."""

    def __init__(self, disc: Discriminator, expert_obs: np.ndarray, expert_actions: np.ndarray, cfg: GailConfig):
        self.disc = disc
        self.expert_obs, self.expert_actions = expert_obs, expert_actions
        self.cfg = cfg
        self.last_loss = float("nan")

    def __call__(self, storage: RolloutStorage) -> None:
        T, N = storage.num_steps, storage.num_envs
        pol_obs = storage.obs.reshape(T * N, *storage.obs_shape)
        pol_act = storage.actions.reshape(T * N, storage.action_dim)
        self.last_loss = self.disc.fit(
            self.expert_obs,
            self.expert_actions,
            pol_obs,
            pol_act,
            epochs=self.cfg.epochs,
            batch_size=self.cfg.batch_size,
        )
        relabel_rewards(storage, self.disc)

    def state_dict(self) -> dict:
        """The discriminator and its Adam moments: a resumed run fits on as if it had not stopped."""
        return {"disc": self.disc.state_dict(), "optimizer": self.disc.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        if set(state) == {"disc", "optimizer"}:
            self.disc.load_state_dict(state["disc"])
            self.disc.optimizer.load_state_dict(state["optimizer"])
        else:  # a checkpoint from before the optimizer was kept: the weights only
            self.disc.load_state_dict(state)
