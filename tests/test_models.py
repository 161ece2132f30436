"""Actor-critic models: shapes, SB3-equivalent MLP, distribution maths, GRU masking, replay exactness."""

import math
import warnings

import numpy as np
import pytest
import torch
from gymnasium.spaces import Box, Discrete

from ppod_ros.algo.models import CnnGruActorCritic, MlpActorCritic, _MaskedGRU, build_model, masked_gru
from ppod_ros.core.config import ModelConfig

SMALL_IMG = (40, 40, 6)  # small but valid for the Nature CNN: keeps the tests fast
SMALL_CFG = ModelConfig(gru_hidden=32)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


# ---------------------------------------------------------------------------- MLP
def test_default_kinds():
    assert isinstance(build_model((8,), np.float32, Discrete(4), ModelConfig()), MlpActorCritic)
    assert isinstance(build_model(SMALL_IMG, np.uint8, Discrete(9), SMALL_CFG), CnnGruActorCritic)
    with pytest.raises(ValueError):
        build_model((8,), np.float32, Discrete(4), ModelConfig(kind="transformer"))


def test_mlp_matches_sb3_layout_and_init():
    m = build_model((8,), np.float32, Discrete(4), ModelConfig())
    assert not m.is_recurrent and m.hidden_size == 0 and m.discrete
    # SB3 MlpPolicy for LunarLander: two separate 8-64-64 tanh trunks, action head 64->4, value 64->1.
    trunk = (8 * 64 + 64) + (64 * 64 + 64)
    assert sum(p.numel() for p in m.parameters()) == 2 * trunk + (64 * 4 + 4) + (64 + 1)
    assert all(isinstance(layer, torch.nn.Tanh) for layer in m.policy_net if not isinstance(layer, torch.nn.Linear))
    # Orthogonal init: W W^T = gain^2 I on the smaller side.
    w = m.policy_net[2].weight.detach()
    assert torch.allclose(w @ w.T, 2.0 * torch.eye(64), atol=1e-4)
    w = m.policy_head.weight.detach()
    assert torch.allclose(w @ w.T, 1e-4 * torch.eye(4), atol=1e-7)
    w = m.value_head.weight.detach()
    assert torch.allclose(w @ w.T, torch.ones(1, 1), atol=1e-5)
    assert all(float(lin.bias.detach().abs().max()) == 0.0 for lin in m.modules() if isinstance(lin, torch.nn.Linear))
    assert m.initial_state(3).shape == (3, 0)


def test_mlp_discrete_act_and_evaluate():
    m = build_model((8,), np.float32, Discrete(4), ModelConfig())
    obs = torch.randn(5, 8)
    a, logp, v, h = m.act(obs, m.initial_state(5), torch.zeros(5))
    assert a.shape == (5, 1) and a.dtype == torch.float32 and logp.shape == (5,) and v.shape == (5,)
    assert set(a[:, 0].tolist()) <= {0.0, 1.0, 2.0, 3.0} and h.shape == (5, 0)
    logits = m.policy_head(m.policy_net(obs))
    dist = torch.distributions.Categorical(logits=logits)
    assert torch.allclose(logp, dist.log_prob(a[:, 0].long()), atol=1e-6)
    ad, _, _, _ = m.act(obs, None, None, deterministic=True)
    assert torch.equal(ad[:, 0].long(), logits.argmax(-1))
    # evaluate on (T, N) by flattening
    out = m.evaluate(obs.reshape(1, 5, 8), m.initial_state(5), torch.zeros(1, 5), a.reshape(1, 5, 1))
    assert out["logits"].shape == (1, 5, 4)
    assert torch.allclose(out["logp"][0], logp, atol=1e-6)
    assert torch.allclose(out["value"][0], v, atol=1e-6)
    assert torch.allclose(out["entropy"][0], dist.entropy(), atol=1e-6)


def test_mlp_continuous_gaussian():
    m = build_model((3,), np.float32, Box(-1, 1, (2,)), ModelConfig(log_std_init=-0.5))
    assert not m.discrete and m.action_dim == 2
    assert torch.allclose(m.log_std.detach(), torch.full((2,), -0.5))
    obs = np.random.default_rng(0).normal(size=(6, 3)).astype(np.float32)  # numpy input accepted
    a, logp, v, _ = m.act(obs)
    assert a.shape == (6, 2)
    mean = m.policy_head(m.policy_net(torch.from_numpy(obs)))
    normal = torch.distributions.Normal(mean, m.log_std.exp())
    assert torch.allclose(logp, normal.log_prob(a).sum(-1), atol=1e-5)
    out = m.evaluate(torch.from_numpy(obs).reshape(2, 3, 3), None, torch.zeros(2, 3), a.reshape(2, 3, 2))
    assert torch.allclose(out["logp"].reshape(-1), logp, atol=1e-5)
    assert torch.allclose(out["entropy"].reshape(-1), normal.entropy().sum(-1), atol=1e-5)
    assert torch.allclose(out["mean"].reshape(6, 2), mean, atol=1e-6)
    ad, _, _, _ = m.act(obs, deterministic=True)
    assert torch.allclose(ad, mean, atol=1e-6)
    # unbounded: the env clips
    m.log_std.data.fill_(2.0)
    a, _, _, _ = m.act(np.zeros((200, 3), np.float32))
    assert float(a.abs().max()) > 1.0


# ---------------------------------------------------------------------------- CNN + GRU
def test_cnn_gru_shapes_and_resolutions():
    m = build_model((84, 84, 12), np.uint8, Discrete(9), ModelConfig())
    assert m.is_recurrent and m.hidden_size == 256 and m.fc[0].in_features == 64 * 7 * 7
    obs = torch.randint(0, 256, (3, 84, 84, 12), dtype=torch.uint8)
    a, logp, v, h = m.act(obs, m.initial_state(3), torch.ones(3))
    assert a.shape == (3, 1) and logp.shape == (3,) and v.shape == (3,) and h.shape == (3, 256)
    m64 = build_model((64, 64, 12), np.uint8, Discrete(9), ModelConfig(gru_hidden=64))
    assert m64.fc[0].in_features == 64 * 4 * 4 and m64.hidden_size == 64
    with pytest.raises(ValueError, match="too small"):
        build_model((24, 24, 3), np.uint8, Discrete(9), ModelConfig())


def test_cnn_input_is_channel_last_scaled():
    m = build_model(SMALL_IMG, np.uint8, Discrete(9), SMALL_CFG)
    obs = torch.randint(0, 256, (2, *SMALL_IMG), dtype=torch.uint8)
    manual = m.fc(m.cnn(obs.permute(0, 3, 1, 2).float() / 255.0))
    assert torch.allclose(m._encode(obs.float() / 255.0), manual)
    _, _, v, h = m.act(obs, m.initial_state(2), torch.ones(2))
    h_ref = m.gru(manual.unsqueeze(0), torch.zeros(1, 2, m.hidden_size))[1][0]
    assert torch.allclose(h, h_ref, atol=1e-6)
    assert torch.allclose(v, m.value_head(h_ref).squeeze(-1), atol=1e-6)


def test_gru_state_zeroed_at_starts():
    m = build_model(SMALL_IMG, np.uint8, Discrete(9), SMALL_CFG)
    obs = torch.randint(0, 256, (6, 2, *SMALL_IMG), dtype=torch.uint8)
    junk = torch.randn(2, m.hidden_size)
    # act: a start step ignores whatever hidden state it is given
    _, lp1, v1, h1 = m.act(obs[0], junk, torch.ones(2), deterministic=True)
    _, lp2, v2, h2 = m.act(obs[0], m.initial_state(2), torch.ones(2), deterministic=True)
    assert torch.equal(lp1, lp2) and torch.equal(v1, v2) and torch.equal(h1, h2)
    _, _, _, h3 = m.act(obs[0], junk, torch.zeros(2))
    assert not torch.allclose(h1, h3)
    # evaluate: the sequence after a start equals a fresh sequence from a zero state
    actions = torch.randint(0, 9, (6, 2, 1)).float()
    starts = torch.zeros(6, 2)
    starts[3] = 1.0
    full = m.evaluate(obs, junk, starts, actions)
    fresh = m.evaluate(obs[3:], m.initial_state(2), torch.ones(3, 2) * torch.tensor([1.0, 0, 0])[:, None], actions[3:])
    for k in ("logp", "value", "entropy"):
        assert torch.allclose(full[k][3:], fresh[k], atol=1e-6)
    # ... and before the start the junk state does matter
    zero = m.evaluate(obs, m.initial_state(2), starts, actions)
    assert not torch.allclose(full["value"][:3], zero["value"][:3])


def _rollout_with_resets(m, T, N, rng, mid_episode_start=False):
    """act() step by step over several episodes per env with resets in the middle."""
    obs = torch.from_numpy(rng.integers(0, 256, (T, N, *SMALL_IMG), dtype=np.uint8))
    starts = torch.from_numpy((rng.random((T, N)) < 0.1).astype(np.float32))
    starts[0] = 1.0
    starts[7, 0] = 1.0
    if mid_episode_start:  # envs 1.. are in the middle of an episode at t = 0
        starts[0, 1:] = 0.0
    h = torch.randn(N, m.hidden_size) * 0.5  # masked at t = 0 where starts[0] == 1
    h0 = h.clone()
    acts, lps, vals = [], [], []
    for t in range(T):
        a, lp, v, h = m.act(obs[t], h, starts[t])
        acts.append(a), lps.append(lp), vals.append(v)
    return obs, h0, starts, torch.stack(acts), torch.stack(lps), torch.stack(vals)


def test_evaluate_reproduces_act_exactly():
    m = build_model(SMALL_IMG, np.uint8, Discrete(9), SMALL_CFG)
    rng = np.random.default_rng(1)
    obs, h0, starts, acts, lps, vals = _rollout_with_resets(m, T=40, N=4, rng=rng, mid_episode_start=True)
    assert starts[1:].sum() >= 3  # several resets inside the sequence
    out = m.evaluate(obs, h0, starts, acts)
    assert (out["logp"] - lps).abs().max() < 1e-6
    assert (out["value"] - vals).abs().max() < 1e-6
    # a subset of envs (a recurrent minibatch) too
    sub = [1, 3]
    out = m.evaluate(obs[:, sub], h0[sub], starts[:, sub], acts[:, sub])
    assert (out["logp"] - lps[:, sub]).abs().max() < 1e-6
    assert (out["value"] - vals[:, sub]).abs().max() < 1e-6


def test_continuous_cnn_gru():
    m = build_model(SMALL_IMG, np.uint8, Box(-1, 1, (3,)), SMALL_CFG)
    rng = np.random.default_rng(2)
    obs, h0, starts, acts, lps, vals = _rollout_with_resets(m, T=12, N=2, rng=rng)
    assert acts.shape == (12, 2, 3)
    out = m.evaluate(obs, h0, starts, acts)
    assert out["mean"].shape == (12, 2, 3)
    assert (out["logp"] - lps).abs().max() < 1e-5 and (out["value"] - vals).abs().max() < 1e-6
    assert math.isclose(float(out["entropy"][0, 0].detach()), 3 * (0.5 + 0.5 * math.log(2 * math.pi)), rel_tol=1e-6)


def test_value_matches_act():
    m = build_model(SMALL_IMG, np.uint8, Discrete(9), SMALL_CFG)
    obs = torch.randint(0, 256, (3, *SMALL_IMG), dtype=torch.uint8)
    h = torch.randn(3, m.hidden_size)
    s = torch.tensor([1.0, 0.0, 0.0])
    _, _, v, _ = m.act(obs, h, s)
    assert torch.equal(m.value(obs, h, s), v)


# ---------------------------------------------------------------------------- the GRU with its own backward
def _gru_reference(gru, x, h0, masks):
    """``nn.GRU`` one step at a time, the state multiplied by the mask before each step."""
    h, outs = h0.unsqueeze(0), []
    for t in range(x.shape[0]):
        o, h = gru(x[t : t + 1], h * masks[t].view(1, -1, 1))
        outs.append(o)
    return torch.cat(outs), h.squeeze(0)


def test_masked_gru_equals_nn_gru_step_by_step_values_and_gradients():
    gru = torch.nn.GRU(7, 5).double()
    T, N = 11, 3
    x = torch.randn(T, N, 7, dtype=torch.float64, requires_grad=True)
    h0 = torch.randn(N, 5, dtype=torch.float64, requires_grad=True)
    masks = (torch.rand(T, N) > 0.3).double()
    masks[0, 0], masks[5, 1] = 0.0, 0.0  # resets at the first step and in the middle
    w = torch.randn(T, N, 5, dtype=torch.float64)
    ref_out, ref_h = _gru_reference(gru, x, h0, masks)
    out, h = masked_gru(gru, x, h0, masks)
    assert torch.allclose(out, ref_out, atol=1e-12) and torch.allclose(h, ref_h, atol=1e-12)
    inputs = [x, h0, *gru.parameters()]
    ref_g = torch.autograd.grad((ref_out * w).sum() + ref_h.sum(), inputs)
    got_g = torch.autograd.grad((out * w).sum() + h.sum(), inputs)
    for a, b in zip(ref_g, got_g):
        assert torch.allclose(a, b, atol=1e-10)
    # and the hand-written backward against finite differences
    weights = tuple(p.detach().clone().requires_grad_(True) for p in gru.parameters())

    def f(x, h0, w_ih, w_hh, b_ih, b_hh):
        return _MaskedGRU.apply(x, h0, masks, w_ih, w_hh, b_ih, b_hh)

    assert torch.autograd.gradcheck(f, (x, h0, *weights))


def test_masked_gru_float32_matches_nn_gru_to_round_off():
    gru = torch.nn.GRU(16, 8)
    x, h0 = torch.randn(40, 2, 16), torch.randn(2, 8)
    masks = torch.ones(40, 2)
    masks[17, 0] = 0.0
    ref_out, _ = _gru_reference(gru, x, h0, masks)
    out, _ = masked_gru(gru, x, h0, masks)
    assert (out - ref_out).abs().max() < 1e-5


def test_masked_gru_saturated_gates_match_nn_gru_without_overflow_warnings():
    # inputs of +-1000 drive exp(-x) of the sigmoid past float32's range (x < -88)
    gru = torch.nn.GRU(4, 3)
    x = torch.tensor([[[1000.0, -1000.0, 500.0, -500.0]], [[-1000.0, 1000.0, -500.0, 500.0]]]).expand(2, 2, 4)
    h0 = torch.randn(2, 3)
    masks = torch.ones(2, 2)
    ref_out, _ = _gru_reference(gru, x, h0, masks)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out, _ = masked_gru(gru, x, h0, masks)
    assert torch.isfinite(out).all() and (out - ref_out).abs().max() < 1e-5


def test_cnn_in_chunks_gives_the_same_features_as_one_pass():
    m = build_model(SMALL_IMG, np.uint8, Discrete(9), SMALL_CFG)
    obs = torch.randint(0, 256, (37, *SMALL_IMG), dtype=torch.uint8)
    whole = m._encode(obs)
    m.encode_chunk_bytes = 4 * int(np.prod(SMALL_IMG)) * 5  # five frames per call: 8 calls
    chunked = m._encode(obs)
    assert chunked.shape == whole.shape and torch.allclose(chunked, whole, atol=1e-6)


def test_a_bfloat16_cnn_is_the_float32_one_to_bfloat16_round_off_and_trains():
    import dataclasses

    f32 = build_model(SMALL_IMG, np.uint8, Discrete(9), SMALL_CFG)
    b16 = build_model(SMALL_IMG, np.uint8, Discrete(9), dataclasses.replace(SMALL_CFG, cnn_precision="bfloat16"))
    b16.load_state_dict(f32.state_dict())
    obs = torch.randint(0, 256, (16, *SMALL_IMG), dtype=torch.uint8)
    with torch.no_grad():
        a, b = f32._encode(obs), b16._encode(obs)
    assert b.dtype == torch.float32 and all(p.dtype == torch.float32 for p in b16.parameters())
    assert not torch.equal(a, b)  # it did run in bfloat16 (8 bits of mantissa)
    assert torch.allclose(a, b, rtol=0.05, atol=0.05 * float(a.abs().max()))
    out = b16.evaluate(obs.unsqueeze(1), b16.initial_state(1), torch.ones(16, 1), torch.zeros(16, 1, 1))
    (out["logp"].sum() + out["value"].sum()).backward()
    grads = [p.grad for p in b16.cnn.parameters()]
    assert all(g is not None and g.dtype == torch.float32 and torch.isfinite(g).all() for g in grads)


def test_evaluate_with_the_fast_gru_equals_evaluate_with_nn_gru():
    m = build_model(SMALL_IMG, np.uint8, Discrete(9), SMALL_CFG)
    rng = np.random.default_rng(3)
    obs, h0, starts, acts, _, _ = _rollout_with_resets(m, T=30, N=3, rng=rng, mid_episode_start=True)
    fast = m.evaluate(obs, h0, starts, acts)
    m.fast_gru = False
    slow = m.evaluate(obs, h0, starts, acts)
    for k in ("logp", "value", "entropy"):
        assert torch.allclose(fast[k], slow[k], atol=1e-6)
    g_fast = torch.autograd.grad(fast["value"].sum() + fast["logp"].sum(), list(m.gru.parameters()))
    g_slow = torch.autograd.grad(slow["value"].sum() + slow["logp"].sum(), list(m.gru.parameters()))
    for a, b in zip(g_fast, g_slow):
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-4)
