"""Behaviour cloning baseline: supervised learning on the demonstrations only, then evaluation.

Loss: cross-entropy on the policy's logits for discrete actions, mean-squared error between the
Gaussian mean and the demonstrated action for continuous ones (paper, Appendix A). Recurrent
policies are trained on whole demonstration sequences with the GRU state reset at the episode
start, exactly as the learner runs them.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ppod_ros.algo.learner import FrameStacker, Learner


def demo_sequences(episodes, k: int):
    """Per episode: stacked observations (T, *shape) and actions (T, A)."""
    out = []
    for ep in episodes:
        st = FrameStacker(k)
        obs = [st.reset(ep.obs[0])]
        for t in range(1, len(ep)):
            obs.append(st.push(ep.obs[t]))
        out.append((np.stack(obs), np.asarray(ep.actions, dtype=np.float64)))
    return out


def bc_loss(model, out: dict, actions: torch.Tensor) -> torch.Tensor:
    if model.discrete:
        logits = out["logits"].reshape(-1, out["logits"].shape[-1])
        return F.cross_entropy(logits, actions.reshape(-1).long())
    mean = out["mean"].reshape(actions.shape)
    return F.mse_loss(mean, actions.float())


def fit_bc(learner: Learner, episodes, epochs: int, lr: float, batch_size: int, seed: int = 0) -> list[float]:
    model = learner.model
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    seqs = demo_sequences(episodes, learner.k)
    gen = torch.Generator().manual_seed(seed)
    losses = []
    for _ in range(epochs):
        if model.is_recurrent:
            order = torch.randperm(len(seqs), generator=gen).tolist()
            batches = [[seqs[i]] for i in order]
        else:
            obs = np.concatenate([s[0] for s in seqs])
            act = np.concatenate([s[1] for s in seqs])
            perm = torch.randperm(len(obs), generator=gen).numpy()
            batches = [
                [(obs[perm[i : i + batch_size]], act[perm[i : i + batch_size]])] for i in range(0, len(obs), batch_size)
            ]
        for batch in batches:
            ((obs_b, act_b),) = batch
            T = obs_b.shape[0]
            obs_t = torch.as_tensor(obs_b).unsqueeze(1)  # (T, 1, *shape)
            act_t = torch.as_tensor(act_b, dtype=torch.float32).unsqueeze(1)
            starts = torch.zeros(T, 1)
            starts[0] = 1.0
            out = model.evaluate(obs_t, model.initial_state(1), starts, act_t)
            loss = bc_loss(model, out, act_t)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
    return losses


def evaluate_policy(
    learner: Learner, env, episodes: int, seed: int, success_threshold: float = 0.0, deterministic: bool = True
) -> dict:
    model = learner.model
    rets, succ = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        st = FrameStacker(learner.k)
        o = st.reset(np.asarray(obs))
        h = model.initial_state(1)
        start = torch.ones(1)
        ret, done = 0.0, False
        while not done:
            with torch.no_grad():
                a, _, _, h = model.act(torch.as_tensor(o[None]), h, start, deterministic=deterministic)
            start = torch.zeros(1)
            a = a[0].numpy()
            obs, r, term, trunc, _ = env.step(int(a[0]) if model.discrete else a)
            ret += float(r)
            done = term or trunc
            o = st.push(np.asarray(obs))
        rets.append(ret)
        succ.append(ret > success_threshold)
    return {"mean_return": float(np.mean(rets)), "success_rate": float(np.mean(succ)), "episodes": episodes}
