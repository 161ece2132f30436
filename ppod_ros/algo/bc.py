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


@torch.no_grad()
def max_value_on(model, seqs) -> float:
    """``max_t V(s_t)`` over demonstration sequences (from :func:`demo_sequences`), the GRU state
    reset at each one's start: how much the critic has learned to expect along the demonstration."""
    best = -float("inf")
    for obs, actions in seqs:
        T = obs.shape[0]
        starts = torch.zeros(T, 1)
        starts[0] = 1.0
        out = model.evaluate(
            torch.as_tensor(obs).unsqueeze(1),
            model.initial_state(1),
            starts,
            torch.as_tensor(actions, dtype=torch.float32).unsqueeze(1),
        )
        best = max(best, float(out["value"].max()))
    return best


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
    learner: Learner,
    env,
    episodes: int,
    seed: int,
    success_threshold: float = 0.0,
    deterministic: bool = True,
    observer=None,
) -> dict:
    """Run the policy for ``episodes`` live episodes on seeds ``seed, seed + 1, ...``: success rate,
    mean return, mean and median episode length, per episode whether it succeeded, and how the
    episodes ended (``endings``: success, failed (ended by the task without success) or time_limit
    (truncated)). ``observer(i, env, obs)``, if given, sees episode ``i``'s every observation (after the reset and
    after each step), e.g. to keep frames or the simulator's state."""
    model = learner.model
    rets, succ, lengths = [], [], []
    endings = {"success": 0, "failed": 0, "time_limit": 0}
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        if observer is not None:
            observer(i, env, obs)
        st = FrameStacker(learner.k)
        o = st.reset(np.asarray(obs))
        h = model.initial_state(1)
        start = torch.ones(1)
        ret, done, n = 0.0, False, 0
        while not done:
            with torch.no_grad():
                a, _, _, h = model.act(torch.as_tensor(o[None]), h, start, deterministic=deterministic)
            start = torch.zeros(1)
            a = a[0].numpy()
            obs, r, term, trunc, _ = env.step(int(a[0]) if model.discrete else a)
            ret += float(r)
            n += 1
            done = term or trunc
            if observer is not None:
                observer(i, env, obs)
            o = st.push(np.asarray(obs))
        rets.append(ret)
        succ.append(ret > success_threshold)
        lengths.append(n)
        endings["success" if succ[-1] else "time_limit" if trunc and not term else "failed"] += 1
    return {
        "mean_return": float(np.mean(rets)),
        "success_rate": float(np.mean(succ)),
        "episodes": episodes,
        "mean_length": float(np.mean(lengths)),
        "median_length": float(np.median(lengths)),
        "successes": [bool(x) for x in succ],
        "endings": endings,
    }


class PolicyServer:
    """Serves a fixed policy through the step protocol (what the learner node runs for BC over ROS):
    per-slot frame stack and GRU state reset at every ``t == 0``, the mode of the policy (as
    :func:`evaluate_policy`), no update. Each slot's episode return is tracked from the step
    rewards; ``done`` once ``episodes`` episodes have ended, then :meth:`results` are those of
    :func:`evaluate_policy` (``episodes`` 0: never done, the inference-only learner node). Same
    interface as the learner for the node's batching session."""

    def __init__(self, model, k: int, num_slots: int, episodes: int, success_threshold: float = 0.0):
        self.model, self.k, self.num_slots = model, k, num_slots
        self.episodes, self.success_threshold = int(episodes), float(success_threshold)
        self.stackers = [FrameStacker(k) for _ in range(num_slots)]
        self.hidden = model.initial_state(num_slots)
        self.returns = [0.0] * num_slots
        self.finished: list[float] = []
        self.held: dict[int, object] = {}  # never holds: there is no update
        self.frames = 0
        self.rejected: dict[str, int] = {}

    @property
    def done(self) -> bool:
        return 0 < self.episodes <= len(self.finished)  # episodes 0: serve until stopped

    def update_without(self, quiet) -> dict:
        return {}  # no update to wait for

    def act(self, msgs: dict) -> dict:
        from ppod_ros.core.protocol import ActionMsg

        if not msgs:
            return {}
        slots = sorted(msgs)
        obs, starts = [], []
        for s in slots:
            m = msgs[s]
            if m.t == 0:
                obs.append(self.stackers[s].reset(np.asarray(m.obs)))
                self.returns[s] = 0.0
            else:
                obs.append(self.stackers[s].push(np.asarray(m.obs)))
                self.returns[s] += float(m.reward)
                self.frames += 1
            starts.append(1.0 if m.t == 0 else 0.0)
            if m.done and len(self.finished) < self.episodes:
                self.finished.append(self.returns[s])
        with torch.no_grad():
            a, logp, v, h = self.model.act(
                torch.as_tensor(np.stack(obs)), self.hidden[slots], torch.as_tensor(starts), deterministic=True
            )
        if self.model.hidden_size:
            self.hidden[slots] = h
        return {
            s: ActionMsg(
                msgs[s].episode, msgs[s].t, a[i].numpy().astype(np.float64).reshape(-1), float(logp[i]), float(v[i])
            )
            for i, s in enumerate(slots)
        }

    def results(self) -> dict:
        rets = self.finished
        return {
            "mean_return": float(np.mean(rets)) if rets else float("nan"),
            "success_rate": float(np.mean([r > self.success_threshold for r in rets])) if rets else float("nan"),
            "episodes": len(rets),
        }

    def stats(self) -> dict:
        return {"frames": self.frames, "updates": 0, "fps": 0.0, "episodes": len(self.finished)}
