"""The PPO / PPO+D update (DESIGN.md §4, Eq. 4 of the paper) and the PPO+BC baseline.

Per step, with ``logp_b = log mu(a_t|s_t)`` the *behaviour* log-prob stored in the rollout and
``A_t`` the (normalised) GAE advantage::

    ratio_t  = exp(log pi_theta(a_t|s_t) - logp_b)
    L_clip_t = min(ratio_t * A_t, clip(ratio_t, 1 - eps, 1 + eps) * A_t)
    L_vf_t   = (V_theta(s_t) - R_t)^2
    loss     = mean_t[-L_clip_t] + value_coef * mean_t[L_vf_t] - entropy_coef * mean_t[H(pi_theta(.|s_t))]

PPO+D needs no special case: a replayed step was "chosen" with probability 1 by the replay
policy, so its stored ``logp_b`` is 0 and ``ratio_t = pi_theta(a_t|s_t)``, the importance weight
of the paper's ``pi^{phi,rho}`` behaviour policy. The clipped surrogate then applies unchanged.

PPO+BC (``algo: ppo_bc``): steps whose behaviour log-prob is exactly 0 (replayed with probability
1) get a behaviour-cloning term instead of the clipped surrogate::

    discrete:   L_bc_t = cross_entropy(logits_t, a_t) = -log_softmax(logits_t)[a_t]
    continuous: L_bc_t = mean_j (mu_j(s_t) - a_t,j)^2
    policy term = mean_t[(1 - m_t) * (-L_clip_t) + m_t * bc_coef * L_bc_t],   m_t = [logp_b == 0]

(cross-entropy on the logits, not on probabilities: a known defect of the authors' code). The value
loss and the entropy bonus are unchanged for all steps.

The value loss is the plain squared error of the paper and SB3 (no 1/2 factor, no value clipping;
pytorch-a2c-ppo-acktr uses ``0.5 * MSE``, i.e. half the effective ``value_coef``). Gradients are
clipped to ``max_grad_norm`` (global L2 norm) and applied with Adam (``eps = adam_eps``).

Reported statistics (means over all minibatches of all epochs): ``policy_loss`` (clipped
surrogate over the PPO steps), ``value_loss``, ``entropy``, ``approx_kl`` (``E[(r - 1) - log r]``,
over all steps: replayed steps contribute, so under PPO+D it is not an on-policy KL),
``clip_fraction`` (fraction of steps with ``|r - 1| > eps``, all steps too), ``bc_loss`` (0 unless
``ppo_bc``), ``grad_norm`` (before clipping) and ``explained_variance`` of the rollout values.
Because a replayed step's ratio is ``pi_theta(a_t|s_t)`` itself, three more split the two sources
(pooled over every step of the update, NaN when it had none of them): ``approx_kl_live`` and
``clip_fraction_live``, the usual PPO health signals over the live steps only, and
``replay_prob``, the mean probability (discrete) or density (continuous) the policy gives a
replayed step's action, which rises as the policy takes up the demonstrations.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import torch
import torch.nn.functional as F

from ppod_ros.algo.storage import RolloutStorage
from ppod_ros.core.config import PPOConfig

__all__ = ["PPO", "ppo_losses", "bc_losses"]


def bc_losses(
    actions: torch.Tensor, logits: torch.Tensor | None = None, mean: torch.Tensor | None = None
) -> torch.Tensor:
    """Per-step behaviour-cloning loss, shape ``actions.shape[:-1]``.

    Discrete: ``F.cross_entropy`` on the *logits* against the action index (``actions[..., 0]``).
    Continuous: squared error between the Gaussian mean and the action, averaged over action dims.
    """
    if logits is not None:
        n = logits.shape[-1]
        target = actions[..., 0].long().reshape(-1)
        return F.cross_entropy(logits.reshape(-1, n), target, reduction="none").reshape(actions.shape[:-1])
    if mean is None:
        raise ValueError("bc_losses needs logits (discrete) or mean (continuous)")
    return (mean - actions).pow(2).mean(-1)


def ppo_losses(
    new_logp,
    old_logp,
    adv,
    values,
    returns,
    entropy,
    clip: float,
    value_coef: float = 0.5,
    entropy_coef: float = 0.0,
    bc_mask=None,
    bc_loss=None,
    bc_coef: float = 1.0,
) -> dict[str, torch.Tensor]:
    """The PPO (+BC) loss terms for one minibatch (all inputs of the same shape; see module docstring).

    ``bc_mask`` (bool, optional) marks steps that take ``bc_coef * bc_loss`` instead of the clipped
    surrogate. Returns tensors: ``loss`` (to minimise), ``policy_loss`` (mean ``-L_clip`` over the
    non-BC steps), ``bc_loss`` (mean over BC steps, 0 if none), ``value_loss``, ``entropy``,
    ``ratio`` (per step), ``approx_kl``, ``clip_fraction``.
    """
    log_ratio = new_logp - old_logp
    ratio = torch.exp(log_ratio)
    surr1 = ratio * adv
    surr2 = torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * adv
    pg = -torch.min(surr1, surr2)
    zero = pg.new_zeros(())
    if bc_mask is not None:
        m = bc_mask.to(pg.dtype)
        n_bc = m.sum()
        n_pg = m.numel() - n_bc
        pi_term = ((1.0 - m) * pg + m * (bc_coef * bc_loss)).mean()
        policy_loss = ((1.0 - m) * pg).sum() / n_pg.clamp(min=1.0)
        bc_mean = (m * bc_loss).sum() / n_bc.clamp(min=1.0)
    else:
        pi_term = pg.mean()
        policy_loss = pi_term
        bc_mean = zero
    value_loss = (values - returns).pow(2).mean()
    ent = entropy.mean()
    loss = pi_term + value_coef * value_loss - entropy_coef * ent
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
        clip_fraction = ((ratio - 1.0).abs() > clip).float().mean()
    return {
        "loss": loss,
        "policy_loss": policy_loss,
        "bc_loss": bc_mean,
        "value_loss": value_loss,
        "entropy": ent,
        "ratio": ratio,
        "approx_kl": approx_kl,
        "clip_fraction": clip_fraction,
    }


def explained_variance(pred: np.ndarray, target: np.ndarray) -> float:
    var = float(np.var(target))
    return float("nan") if var == 0.0 else 1.0 - float(np.var(target - pred)) / var


class PPO:
    """Clipped-surrogate PPO on a :class:`RolloutStorage`.

    ``bc_on_replays`` makes it the PPO+BC baseline: steps with behaviour log-prob 0 (replayed
    demonstrations) update with the behaviour-cloning loss instead of the surrogate. ``seed``
    seeds minibatch shuffling (``None``: torch's global RNG).
    """

    def __init__(self, model, cfg: PPOConfig | None = None, *, bc_on_replays: bool = False, seed: int | None = None):
        self.cfg = PPOConfig() if cfg is None else cfg
        self.bc_on_replays = bool(bc_on_replays)
        self.model = model
        self.optimizer = torch.optim.Adam(model.parameters(), lr=float(self.cfg.lr), eps=float(self.cfg.adam_eps))
        self.generator = None if seed is None else torch.Generator().manual_seed(int(seed))

    def set_lr(self, lr: float) -> None:
        for g in self.optimizer.param_groups:
            g["lr"] = float(lr)

    def minibatch_loss(self, mb: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Evaluate the model on one minibatch and return :func:`ppo_losses`' terms."""
        c = self.cfg
        out = self.model.evaluate(mb["obs"], mb["hidden0"], mb["starts"], mb["actions"])
        bc_mask = bc = None
        if self.bc_on_replays:
            bc_mask = mb["logps"] == 0.0
            bc = bc_losses(mb["actions"], logits=out.get("logits"), mean=out.get("mean"))
        return ppo_losses(
            out["logp"],
            mb["logps"],
            mb["advantages"],
            out["value"],
            mb["returns"],
            out["entropy"],
            clip=c.clip,
            value_coef=c.value_coef,
            entropy_coef=c.entropy_coef,
            bc_mask=bc_mask,
            bc_loss=bc,
            bc_coef=c.bc_coef,
        )

    def update(self, storage: RolloutStorage) -> dict[str, float]:
        """``epochs`` passes of minibatch SGD over a full storage with returns computed."""
        c = self.cfg
        self.model.train()
        sums: dict[str, float] = defaultdict(float)
        split: dict[str, float] = defaultdict(float)  # the live / replayed split, pooled over steps
        n = 0
        for _ in range(c.epochs):
            for mb in storage.minibatches(
                c.num_minibatches,
                recurrent=self.model.is_recurrent,
                normalize_advantages=c.norm_adv,
                generator=self.generator,
            ):
                terms = self.minibatch_loss(mb)
                self.optimizer.zero_grad(set_to_none=True)
                terms["loss"].backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), c.max_grad_norm)
                self.optimizer.step()
                for k in ("loss", "policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "bc_loss"):
                    sums[k] += float(terms[k].detach())
                sums["grad_norm"] += float(grad_norm)
                n += 1
                with torch.no_grad():
                    ratio = terms["ratio"].detach()
                    replayed = mb["logps"] == 0.0  # behaviour probability 1: the marker of a replayed step
                    live = ~replayed
                    kl = (ratio - 1.0) - torch.log(ratio)
                    split["live"] += float(live.sum())
                    split["kl_live"] += float(kl[live].sum())
                    split["clipped_live"] += float(((ratio[live] - 1.0).abs() > c.clip).sum())
                    split["replayed"] += float(replayed.sum())
                    split["prob_replayed"] += float(ratio[replayed].sum())
        stats = {k: v / max(n, 1) for k, v in sums.items()}
        nan = float("nan")
        stats["approx_kl_live"] = split["kl_live"] / split["live"] if split["live"] else nan
        stats["clip_fraction_live"] = split["clipped_live"] / split["live"] if split["live"] else nan
        stats["replay_prob"] = split["prob_replayed"] / split["replayed"] if split["replayed"] else nan
        stats["explained_variance"] = explained_variance(storage.values.ravel(), storage.returns.ravel())
        stats["updates"] = n
        return stats
