"""Actor-critic models for PPO / PPO+D.

Two families, both behind one interface (:class:`ActorCritic`), built by :func:`build_model`:

``mlp`` (vector observations, float32 ``(N, D*k)``)
    SB3 ``MlpPolicy`` equivalent: separate policy and value trunks, each
    ``Linear(D, 64) - tanh - Linear(64, 64) - tanh``; orthogonal init with gain ``sqrt(2)`` for the
    trunks, ``0.01`` for the policy head and ``1`` for the value head; biases zero. Not recurrent
    (``hidden_size == 0``).

``cnn_gru`` (camera observations, uint8 ``(N, H, W, 3*k)`` channel-last, ``k`` = frame stack)
    The architecture of the paper (pytorch-a2c-ppo-acktr's ``CNNBase`` with a GRU): the frames
    are scaled by ``1/255`` and permuted to ``(N, 3k, H, W)`` inside the model, then the Nature
    CNN ``Conv(32, 8x8, /4) - ReLU - Conv(64, 4x4, /2) - ReLU - Conv(64, 3x3, /1) - ReLU -
    Linear(flat, 512) - ReLU``, then ``GRU(512 -> gru_hidden)``, then linear policy and value
    heads on the GRU output. The flatten size comes from a dummy pass, so any resolution from
    36x36 up works (default 84x84x12).

Recurrence and episode starts
    ``starts[i] == 1`` means observation ``i`` is the first of an episode. The hidden state is
    zeroed *before* the step::

        h_t = GRU(x_t, h_{t-1} * (1 - start_t))

    :meth:`ActorCritic.act` does one step for ``N`` envs; :meth:`ActorCritic.evaluate` re-runs the
    same recurrence over a ``(T, N)`` sequence from the stored ``hidden0`` with the same masks
    (the CNN runs once over all ``T*N`` frames, in chunks; the GRU is :func:`masked_gru`, the
    ``nn.GRU`` step with the masks applied before each step and a hand-written backward pass).
    With unchanged weights it reproduces the log-probs and values that :meth:`act` produced during
    the rollout (to float round-off, about 1e-7; tested).

Distributions
    * discrete ``Discrete(n)``: ``Categorical(logits)``; the action travels as its index in a
      length-1 float last dimension (protocol convention).
    * continuous ``Box(A)``: diagonal Gaussian ``N(mu(s), exp(log_std)^2)`` with a
      state-independent ``log_std`` parameter (init ``log_std_init``); the sample is unbounded,
      the environment clips. ``log pi(a|s) = sum_j [-(a_j - mu_j)^2 / (2 sigma_j^2) - log sigma_j
      - log(2 pi) / 2]``, entropy ``sum_j [1/2 + log(2 pi)/2 + log sigma_j]``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ppod_ros.core.config import ModelConfig

__all__ = [
    "ActorCritic",
    "MlpActorCritic",
    "CnnGruActorCritic",
    "build_model",
    "action_space_info",
    "to_tensor",
    "describe",
]

_LOG_2PI = math.log(2.0 * math.pi)

_ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU}


def to_tensor(x, dtype: torch.dtype | None = None) -> torch.Tensor:
    """``torch.as_tensor`` that accepts numpy arrays, tensors, lists and scalars (no copy when possible)."""
    if isinstance(x, torch.Tensor):
        return x if dtype is None or x.dtype == dtype else x.to(dtype)
    arr = np.asarray(x)
    t = torch.from_numpy(np.ascontiguousarray(arr)) if arr.dtype != object else torch.as_tensor(x)
    return t if dtype is None or t.dtype == dtype else t.to(dtype)


def action_space_info(action_space) -> tuple[bool, int, int]:
    """``(discrete, n_outputs, action_dim)`` for a gymnasium ``Discrete`` or ``Box`` space.

    ``n_outputs`` is the number of logits (discrete) or the action size (continuous);
    ``action_dim`` is the length of the stored action vector (1 for discrete).
    Duck-typed: anything with an integer ``n`` is discrete, anything with a 1-D ``shape`` continuous.
    """
    n = getattr(action_space, "n", None)
    if n is not None:
        return True, int(n), 1
    shape = getattr(action_space, "shape", None)
    if shape is None or len(shape) != 1:
        raise ValueError(f"unsupported action space {action_space!r}: need Discrete(n) or a 1-D Box")
    return False, int(shape[0]), int(shape[0])


def _init_layer(layer: Any, gain: float) -> Any:
    nn.init.orthogonal_(layer.weight, gain=gain)
    if layer.bias is not None:
        nn.init.zeros_(layer.bias)
    return layer


def _mlp(in_dim: int, hidden: list[int], activation: str) -> tuple[nn.Sequential, int]:
    try:
        act = _ACTIVATIONS[activation]
    except KeyError:
        raise ValueError(f"unknown activation {activation!r}; choose from {sorted(_ACTIVATIONS)}") from None
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers += [_init_layer(nn.Linear(d, int(h)), math.sqrt(2.0)), act()]
        d = int(h)
    return nn.Sequential(*layers), d


class ActorCritic(nn.Module):
    """Common interface and the distribution maths.

    Subclasses implement :meth:`_features_step` (one step, ``(N, *obs)`` -> policy features,
    value features, new hidden) and :meth:`_features_seq` (a ``(T, N)`` sequence).
    """

    is_recurrent: bool = False
    kind: str = ""
    policy_head: nn.Module
    value_head: nn.Module

    def __init__(self, obs_shape, obs_dtype, action_space, cfg: ModelConfig):
        super().__init__()
        self.obs_shape = tuple(int(s) for s in obs_shape)
        self.obs_dtype = np.dtype(obs_dtype)
        self.discrete, self.n_outputs, self.action_dim = action_space_info(action_space)
        self.cfg = cfg
        if not self.discrete:
            self.log_std = nn.Parameter(torch.full((self.n_outputs,), float(cfg.log_std_init)))

    # ------------------------------------------------------------------ interface
    @property
    def hidden_size(self) -> int:
        return 0

    def initial_state(self, n: int) -> torch.Tensor:
        """Zero recurrent state ``(n, hidden_size)`` (``(n, 0)`` for feed-forward models)."""
        return torch.zeros(n, self.hidden_size)

    def _prep_obs(self, obs) -> torch.Tensor:
        obs = to_tensor(obs)
        if obs.dtype == torch.uint8:
            return obs.float().div_(255.0)
        return obs.float()

    def _prep_hidden(self, hidden, n: int) -> torch.Tensor:
        if hidden is None or self.hidden_size == 0:
            return torch.zeros(n, self.hidden_size)
        return to_tensor(hidden, torch.float32)

    @torch.no_grad()
    def act(self, obs, hidden=None, starts=None, deterministic: bool = False):
        """One step for ``N`` envs.

        obs ``(N, *obs_shape)``, hidden ``(N, H)``, starts ``(N,)`` (1 = first step of an episode:
        the hidden state is zeroed before the step). Returns ``(action (N, A) float32, logp (N,),
        value (N,), new_hidden (N, H))``; discrete actions are indices in a length-1 last dim.
        """
        obs = self._prep_obs(obs)
        n = obs.shape[0]
        hidden = self._prep_hidden(hidden, n)
        starts = torch.zeros(n) if starts is None else to_tensor(starts, torch.float32).reshape(n)
        pi_feat, v_feat, new_hidden = self._features_step(obs, hidden, starts)
        head = self.policy_head(pi_feat)
        value = self.value_head(v_feat).squeeze(-1)
        if self.discrete:
            if deterministic:
                idx = head.argmax(-1)
            else:
                idx = torch.multinomial(F.softmax(head, dim=-1), 1).squeeze(-1)
            action = idx.to(torch.float32).unsqueeze(-1)
        else:
            if deterministic:
                action = head.clone()
            else:
                action = head + self.log_std.exp() * torch.randn_like(head)
        logp, _ = self._logp_entropy(head, action)
        return action, logp, value, new_hidden

    @torch.no_grad()
    def value(self, obs, hidden=None, starts=None) -> torch.Tensor:
        """``V(s)`` ``(N,)`` for one step (the recurrent state is advanced but not returned)."""
        obs = self._prep_obs(obs)
        n = obs.shape[0]
        hidden = self._prep_hidden(hidden, n)
        starts = torch.zeros(n) if starts is None else to_tensor(starts, torch.float32).reshape(n)
        _, v_feat, _ = self._features_step(obs, hidden, starts)
        return self.value_head(v_feat).squeeze(-1)

    def evaluate(self, obs, hidden0, starts, actions) -> dict[str, torch.Tensor]:
        """Re-evaluate a ``(T, N)`` sequence with gradients.

        obs ``(T, N, *obs_shape)``, hidden0 ``(N, H)`` (the state stored at ``t = 0``), starts
        ``(T, N)``, actions ``(T, N, A)``. Returns ``logp``, ``entropy``, ``value`` (all ``(T, N)``)
        and ``logits (T, N, n)`` (discrete) or ``mean (T, N, A)`` (continuous).
        """
        obs = self._prep_obs(obs)
        T, N = obs.shape[:2]
        starts = to_tensor(starts, torch.float32).reshape(T, N)
        hidden0 = self._prep_hidden(hidden0, N)
        actions = to_tensor(actions, torch.float32).reshape(T, N, self.action_dim)
        pi_feat, v_feat = self._features_seq(obs, hidden0, starts)  # (T*N, F)
        head = self.policy_head(pi_feat)
        value = self.value_head(v_feat).squeeze(-1)
        logp, entropy = self._logp_entropy(head, actions.reshape(T * N, self.action_dim))
        out = {
            "logp": logp.reshape(T, N),
            "entropy": entropy.reshape(T, N),
            "value": value.reshape(T, N),
        }
        out["logits" if self.discrete else "mean"] = head.reshape(T, N, -1)
        return out

    # ------------------------------------------------------------------ distribution maths
    def _logp_entropy(self, head: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.discrete:
            logprobs = F.log_softmax(head, dim=-1)
            idx = action.reshape(-1, 1).long()
            logp = logprobs.gather(-1, idx).squeeze(-1)
            entropy = -(logprobs.exp() * logprobs).sum(-1)
            return logp, entropy
        log_std = self.log_std.expand_as(head)
        z = (action - head) * torch.exp(-log_std)
        logp = (-0.5 * z.pow(2) - log_std - 0.5 * _LOG_2PI).sum(-1)
        entropy = (0.5 + 0.5 * _LOG_2PI + log_std).sum(-1)
        return logp, entropy

    # ------------------------------------------------------------------ to implement
    def _features_step(self, obs, hidden, starts):  # pragma: no cover - abstract
        raise NotImplementedError

    def _features_seq(self, obs, hidden0, starts):  # pragma: no cover - abstract
        raise NotImplementedError


class MlpActorCritic(ActorCritic):
    """Separate tanh MLP trunks for policy and value (SB3 ``MlpPolicy``); not recurrent."""

    is_recurrent = False

    def __init__(self, obs_shape, obs_dtype, action_space, cfg: ModelConfig):
        super().__init__(obs_shape, obs_dtype, action_space, cfg)
        in_dim = int(np.prod(self.obs_shape))
        hidden = list(cfg.hidden)
        activation = cfg.activation
        self.policy_net, d_pi = _mlp(in_dim, hidden, activation)
        self.value_net, d_v = _mlp(in_dim, hidden, activation)
        self.policy_head = _init_layer(nn.Linear(d_pi, self.n_outputs), 0.01)
        self.value_head = _init_layer(nn.Linear(d_v, 1), 1.0)

    def _features_step(self, obs, hidden, starts):
        x = obs.reshape(obs.shape[0], -1)
        return self.policy_net(x), self.value_net(x), hidden

    def _features_seq(self, obs, hidden0, starts):
        T, N = obs.shape[:2]
        x = obs.reshape(T * N, -1)
        return self.policy_net(x), self.value_net(x)


class _MaskedGRU(torch.autograd.Function):
    """A one-layer GRU over a ``(T, N)`` sequence, its state reset by ``masks`` (0 at an episode's
    first step), with the backward pass written out.

    The same equations and gate layout as ``torch.nn.GRU`` (``r, z, n`` stacked in its weights)::

        h'  = h_{t-1} * m_t
        r   = sigmoid(W_ir x + b_ir + W_hr h' + b_hr)
        z   = sigmoid(W_iz x + b_iz + W_hz h' + b_hz)
        n   = tanh(W_in x + b_in + r * (W_hn h' + b_hn))
        h_t = (1 - z) * n + z * h'

    Why: an update's minibatch is a few envs' long sequences (2-3 envs x 1,000 steps), and
    ``nn.GRU``'s backward on the CPU costs about 0.5 ms per step at that width whatever the
    batch: most of it the per-step overhead of the cell's autograd graph, which made the GRU a
    third of a one_box_easy_mini update. Here the input projections of all steps are one matrix
    product, the backward loop does a handful of tensor ops per step, and the weight gradients
    are one matrix product each at the end. It matches ``nn.GRU`` to float round-off (tested)."""

    @staticmethod
    def forward(ctx, x, h0, masks, w_ih, w_hh, b_ih, b_hh):
        T, N = x.shape[:2]
        H = h0.shape[-1]
        gi = torch.addmm(b_ih, x.reshape(T * N, -1), w_ih.t()).view(T, N, 3 * H).numpy()
        m = masks.unsqueeze(-1).numpy()
        w_hh_t, b_hh_ = np.ascontiguousarray(w_hh.detach().t().numpy()), b_hh.detach().numpy()
        # numpy for the loop: a tensor op costs ~10 us of dispatch here, a numpy op on (N, H) ~1 us
        saved = np.empty((5, T, N, H), dtype=gi.dtype)  # h', r, z, n, W_hn h' + b_hn
        hm_all, r_all, z_all, n_all, hn_all = saved
        out = np.empty((T, N, H), dtype=gi.dtype)
        h = h0.detach().numpy()
        # exp(-x) overflows to inf for x < -88 (float32): 1 / (1 + inf) = 0 is the sigmoid's limit
        with np.errstate(over="ignore"):
            for t in range(T):
                hm = np.multiply(h, m[t], out=hm_all[t])
                gh = hm @ w_hh_t
                gh += b_hh_
                rz = gi[t, :, : 2 * H] + gh[:, : 2 * H]
                np.negative(rz, out=rz)
                np.exp(rz, out=rz)
                rz += 1.0
                np.reciprocal(rz, out=rz)  # sigmoid
                r, z = rz[:, :H], rz[:, H:]
                r_all[t], z_all[t], hn_all[t] = r, z, gh[:, 2 * H :]
                n = np.multiply(r, gh[:, 2 * H :], out=n_all[t])
                n += gi[t, :, 2 * H :]
                np.tanh(n, out=n)
                h = np.subtract(hm, n, out=out[t])
                h *= z
                h += n
        out_t, saved_t = torch.from_numpy(out), torch.from_numpy(saved)
        ctx.save_for_backward(x, masks, w_ih, w_hh, saved_t)
        return out_t, out_t[-1].clone()

    @staticmethod
    def backward(ctx, d_out, d_last):
        x, masks, w_ih, w_hh, saved_t = ctx.saved_tensors
        T, N = x.shape[:2]
        H = w_hh.shape[1]
        saved = saved_t.numpy()
        hm_all, r_all, z_all, n_all, hn_all = saved
        m = masks.unsqueeze(-1).numpy()
        whh = w_hh.detach().numpy()
        d_gi = np.empty((T, N, 3 * H), dtype=saved.dtype)
        d_gh = np.empty((T, N, 3 * H), dtype=saved.dtype)
        d_o = None if d_out is None else d_out.numpy()
        dh = np.zeros((N, H), dtype=saved.dtype) if d_last is None else d_last.numpy().copy()
        for t in range(T - 1, -1, -1):
            if d_o is not None:
                dh = dh + d_o[t]
            hm, r, z, n = hm_all[t], r_all[t], z_all[t], n_all[t]
            d_an = dh * (1.0 - z) * (1.0 - n * n)  # through n = tanh(a_n)
            d_ar = d_an * hn_all[t] * r * (1.0 - r)
            d_az = dh * (hm - n) * z * (1.0 - z)
            gi_t, gh_t = d_gi[t], d_gh[t]
            gi_t[:, :H], gi_t[:, H : 2 * H], gi_t[:, 2 * H :] = d_ar, d_az, d_an
            gh_t[:, : 2 * H] = gi_t[:, : 2 * H]
            np.multiply(d_an, r, out=gh_t[:, 2 * H :])
            dh = (dh * z + gh_t @ whh) * m[t]
        gi2 = torch.from_numpy(d_gi).view(T * N, 3 * H)
        gh2 = torch.from_numpy(d_gh).view(T * N, 3 * H)
        d_x = (gi2 @ w_ih).view_as(x) if ctx.needs_input_grad[0] else None
        d_w_ih = gi2.t() @ x.reshape(T * N, -1)
        d_w_hh = gh2.t() @ saved_t[0].reshape(T * N, H)
        return d_x, torch.from_numpy(dh), None, d_w_ih, d_w_hh, gi2.sum(0), gh2.sum(0)


def masked_gru(gru: nn.GRU, x: torch.Tensor, h0: torch.Tensor, masks: torch.Tensor):
    """``(out (T, N, H), h_T (N, H))`` of a one-layer ``nn.GRU``'s weights over ``x (T, N, I)`` from
    ``h0 (N, H)``, the state multiplied by ``masks (T, N)`` before each step (see :class:`_MaskedGRU`)."""
    return _MaskedGRU.apply(
        x, h0, masks.to(x.dtype), gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0
    )


class CnnGruActorCritic(ActorCritic):
    """Nature CNN over channel-last uint8 frames, a GRU, linear policy and value heads."""

    is_recurrent = True

    def __init__(self, obs_shape, obs_dtype, action_space, cfg: ModelConfig):
        super().__init__(obs_shape, obs_dtype, action_space, cfg)
        if len(self.obs_shape) != 3:
            raise ValueError(f"cnn_gru needs (H, W, C) image observations, got shape {self.obs_shape}")
        h, w, c = self.obs_shape
        relu_gain = nn.init.calculate_gain("relu")
        self.cnn = nn.Sequential(
            _init_layer(nn.Conv2d(c, 32, 8, stride=4), relu_gain),
            nn.ReLU(),
            _init_layer(nn.Conv2d(32, 64, 4, stride=2), relu_gain),
            nn.ReLU(),
            _init_layer(nn.Conv2d(64, 64, 3, stride=1), relu_gain),
            nn.ReLU(),
            nn.Flatten(),
        )
        try:
            with torch.no_grad():
                flat = int(self.cnn(torch.zeros(1, c, h, w)).shape[1])
        except RuntimeError as e:
            raise ValueError(f"image {h}x{w} too small for the Nature CNN (need at least 36x36): {e}") from None
        feat = int(cfg.cnn_features)
        self.fc = nn.Sequential(_init_layer(nn.Linear(flat, feat), relu_gain), nn.ReLU())
        self._hidden = int(cfg.gru_hidden)
        self.gru = nn.GRU(feat, self._hidden)
        for name, p in self.gru.named_parameters():
            if "bias" in name:
                nn.init.zeros_(p)
            else:
                nn.init.orthogonal_(p)
        self.policy_head = _init_layer(nn.Linear(self._hidden, self.n_outputs), 0.01)
        self.value_head = _init_layer(nn.Linear(self._hidden, 1), 1.0)

    #: bytes of float frames per CNN call. An update's minibatch is thousands of frames (2,300
    #: stacked 84x84 frames are 800 MB as floats); in chunks, every tensor of the pass stays below
    #: glibc's largest mmap threshold (32 MB), so the allocator reuses its memory instead of
    #: mapping, faulting in and zeroing fresh pages for every call (see ``tune_allocator``). The
    #: conv results are the same frame by frame, in chunks or not.
    encode_chunk_bytes: int = 16 << 20
    #: evaluate sequences with :func:`masked_gru` (its own backward pass; 1.6x faster for an
    #: update's minibatch, see bench/update_speed.py) rather than ``nn.GRU``; the same numbers to
    #: float round-off
    fast_gru: bool = True

    @property
    def hidden_size(self) -> int:
        return self._hidden

    def _prep_obs(self, obs) -> torch.Tensor:
        return to_tensor(obs)  # uint8 frames stay uint8 until _encode, one chunk at a time

    def _encode(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, H, W, C)`` frames (uint8, or float in [0, 1]) -> ``(B, feat)``."""
        n = max(1, self.encode_chunk_bytes // (4 * math.prod(x.shape[1:])))
        if x.shape[0] <= n:
            return self._encode_frames(x)
        return torch.cat([self._encode_frames(c) for c in x.split(n)])

    def _encode_frames(self, x: torch.Tensor) -> torch.Tensor:
        x = x.float().div_(255.0) if x.dtype == torch.uint8 else x.float()
        if self.cfg.cnn_precision == "bfloat16":  # the convolutions and fc in bfloat16, float32 out
            with torch.autocast("cpu", dtype=torch.bfloat16):
                y = self.fc(self.cnn(x.permute(0, 3, 1, 2)))
            return y.float()
        return self.fc(self.cnn(x.permute(0, 3, 1, 2)))

    def _features_step(self, obs, hidden, starts):
        x = self._encode(obs)
        h = (hidden * (1.0 - starts).unsqueeze(-1)).unsqueeze(0)
        out, h = self.gru(x.unsqueeze(0), h)
        out = out.squeeze(0)
        return out, out, h.squeeze(0)

    def _features_seq(self, obs, hidden0, starts):
        T, N = obs.shape[:2]
        x = self._encode(obs.reshape(T * N, *obs.shape[2:])).reshape(T, N, -1)
        masks = 1.0 - starts  # (T, N)
        if self.fast_gru:
            out, _ = masked_gru(self.gru, x, hidden0, masks)  # the step-by-step recurrence, resets included
            return out.reshape(T * N, -1), out.reshape(T * N, -1)
        # nn.GRU itself, split where any env starts an episode: inside a run the masks are all one,
        # so one call over the run equals the step-by-step recurrence.
        cut = (masks[1:] == 0.0).any(dim=-1).nonzero().squeeze(-1).add(1).tolist()
        bounds = [0] + cut + [T]
        h = hidden0.unsqueeze(0)
        outs = []
        for a, b in zip(bounds[:-1], bounds[1:]):
            h = h * masks[a].view(1, -1, 1)
            o, h = self.gru(x[a:b], h)
            outs.append(o)
        out = torch.cat(outs, 0).reshape(T * N, -1)
        return out, out


def build_model(obs_shape, obs_dtype, action_space, cfg: ModelConfig | None = None) -> ActorCritic:
    """Build the actor-critic for an observation shape/dtype and a gymnasium action space.

    ``obs_shape`` is the shape the model is fed (frame stack included): ``(H, W, 3k)`` uint8 or
    ``(D*k,)`` float32. ``cfg.kind`` empty: ``'cnn_gru'`` for uint8 images, ``'mlp'`` otherwise.
    """
    cfg = ModelConfig() if cfg is None else cfg
    obs_shape = tuple(int(s) for s in obs_shape)
    is_image = np.dtype(obs_dtype) == np.uint8 and len(obs_shape) == 3
    kind = cfg.kind or ("cnn_gru" if is_image else "mlp")
    if kind == "mlp":
        model: ActorCritic = MlpActorCritic(obs_shape, obs_dtype, action_space, cfg)
    elif kind == "cnn_gru":
        model = CnnGruActorCritic(obs_shape, obs_dtype, action_space, cfg)
    else:
        raise ValueError(f"unknown model kind {kind!r}; choose 'mlp' or 'cnn_gru'")
    model.kind = kind
    return model


def describe(model: ActorCritic) -> dict[str, Any]:
    """Small JSON-able description (for checkpoints and logs)."""
    return {
        "kind": getattr(model, "kind", type(model).__name__),
        "obs_shape": list(model.obs_shape),
        "obs_dtype": str(model.obs_dtype),
        "discrete": model.discrete,
        "n_outputs": model.n_outputs,
        "hidden_size": model.hidden_size,
        "parameters": sum(p.numel() for p in model.parameters()),
        "cfg": dataclasses.asdict(model.cfg),
    }
