"""GAIL discriminator: separation, reward formula, and relabelling of rollout rewards."""

import io

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from gymnasium.spaces import Box, Discrete

from ppod_ros.algo.gail import Discriminator, GailReward, relabel_rewards
from ppod_ros.algo.storage import RolloutStorage
from ppod_ros.core.config import ConfigError, GailConfig, load_config


def gail_cfg(**kw) -> GailConfig:
    """The settings these tests were written for: the discriminator's former defaults
    (hidden [100, 100], lr 1e-3) unless a test sets them."""
    return GailConfig(**{"hidden": [100, 100], "lr": 1e-3, **kw})


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def _two_distributions(n, rng):
    """Expert: obs around +1 taking action 0; policy: obs around -1 taking random actions."""
    eo = rng.normal(1.0, 0.5, (n, 4)).astype(np.float32)
    ea = np.zeros((n, 1), np.float32)
    po = rng.normal(-1.0, 0.5, (n, 4)).astype(np.float32)
    pa = rng.integers(0, 3, (n, 1)).astype(np.float32)
    return eo, ea, po, pa


@pytest.mark.parametrize("grad_pen", [0.0, 10.0])
def test_discriminator_separates_two_distributions(grad_pen):
    rng = np.random.default_rng(0)
    disc = Discriminator((4,), np.float32, Discrete(3), gail_cfg(grad_pen=grad_pen, lr=3e-3))
    eo, ea, po, pa = _two_distributions(512, rng)
    first = disc.update(eo[:128], ea[:128], po[:128], pa[:128])
    last = disc.fit(eo, ea, po, pa, epochs=10, batch_size=128, generator=torch.Generator().manual_seed(0))
    assert last < first
    eo2, ea2, po2, pa2 = _two_distributions(256, rng)  # held-out samples
    with torch.no_grad():
        acc_e = float((disc.logits(eo2, ea2) > 0).float().mean())
        acc_p = float((disc.logits(po2, pa2) < 0).float().mean())
    assert acc_e > 0.95 and acc_p > 0.95
    assert float(disc.reward(eo2, ea2).mean()) > float(disc.reward(po2, pa2).mean()) + 0.5


def test_reward_is_minus_log_one_minus_d_clipped():
    disc = Discriminator((4,), np.float32, Box(-1, 1, (2,)), gail_cfg(reward="positive", reward_clip=3.0))
    obs = torch.randn(64, 4) * 3
    act = torch.randn(64, 2)
    with torch.no_grad():
        d = torch.sigmoid(disc.logits(obs, act))
        disc.head[-1].bias.fill_(0.0)
    r = disc.reward(obs, act, chunk=10)
    assert r.shape == (64,)
    assert torch.allclose(r, (-torch.log1p(-d)).clamp(0, 3.0), atol=1e-5)
    with torch.no_grad():
        disc.head[-1].bias.fill_(50.0)  # D -> 1: -log(1 - D) -> inf, clipped
    assert torch.allclose(disc.reward(obs, act), torch.full((64,), 3.0))


def test_the_default_reward_is_log_d_minus_log_one_minus_d_zero_where_d_cannot_tell():
    """log D - log(1 - D) (the paper's code base): no survival bonus where D = 1/2, negative below."""
    disc = Discriminator((4,), np.float32, Box(-1, 1, (2,)), gail_cfg(reward_clip=3.0))
    assert disc.cfg.reward == "logit"
    obs, act = torch.randn(64, 4) * 3, torch.randn(64, 2)
    r = disc.reward(obs, act, chunk=10)
    d = torch.sigmoid(disc.logits(obs, act)).detach()
    assert torch.allclose(r, (torch.log(d) - torch.log1p(-d)).clamp(-3.0, 3.0), atol=1e-4)
    with torch.no_grad():
        for p in disc.head[-1].parameters():
            p.zero_()  # f = 0: D = 1/2 everywhere
    assert torch.equal(disc.reward(obs, act), torch.zeros(64))
    with torch.no_grad():
        disc.head[-1].bias.fill_(-50.0)  # D -> 0: clipped at -reward_clip
    assert torch.allclose(disc.reward(obs, act), torch.full((64,), -3.0))
    with pytest.raises(ConfigError, match="gail.reward"):
        load_config(overrides=["algo=gail", "gail.reward=log"])


def test_discrete_actions_are_one_hot():
    disc = Discriminator((2,), np.float32, Discrete(3), gail_cfg())
    a = disc._act(torch.tensor([[2.0], [0.0]]), 2)
    assert torch.equal(a, F.one_hot(torch.tensor([2, 0]), 3).float())


def test_image_discriminator_update_and_reward():
    shape = (40, 40, 6)
    disc = Discriminator(shape, np.uint8, Discrete(9), gail_cfg())
    rng = np.random.default_rng(0)
    eo = rng.integers(0, 256, (16, *shape), dtype=np.uint8)
    po = rng.integers(0, 256, (16, *shape), dtype=np.uint8)
    a = rng.integers(0, 9, (16, 1)).astype(np.float32)
    loss = disc.update(eo, a, po, a)
    assert np.isfinite(loss)
    r = disc.reward(po, a)
    clip = disc.cfg.reward_clip
    assert r.shape == (16,) and torch.allclose(r, disc.logits(po, a).detach().clamp(-clip, clip), atol=1e-5)


def test_relabel_rewards_replaces_storage_rewards_before_returns():
    rng = np.random.default_rng(1)
    T, N = 8, 3
    st = RolloutStorage(T, N, (4,), np.float32, 1, 0)
    for _ in range(T):
        st.insert(
            np.arange(N),
            rng.normal(size=(N, 4)),
            None,
            np.zeros(N),
            rng.integers(0, 3, (N, 1)),
            np.zeros(N),
            np.zeros(N),
            np.full(N, 100.0),
            np.zeros(N, bool),
            np.zeros(N, bool),
            None,
        )
    disc = Discriminator((4,), np.float32, Discrete(3), gail_cfg())
    expected = disc.reward(st.obs.reshape(-1, 4), st.actions.reshape(-1, 1)).numpy().reshape(T, N)
    st.compute_returns(np.zeros(N), 0.9, 0.95)
    env_returns = st.returns.copy()
    new = relabel_rewards(st, disc)
    assert not st.returns_computed
    np.testing.assert_allclose(st.rewards, expected, rtol=1e-6)
    assert new is st.rewards and (st.rewards < 100).all()
    st.compute_returns(np.zeros(N), 0.9, 0.95)
    assert not np.allclose(st.returns, env_returns)  # the GAIL reward drives the value targets
    # with an env-reward mix
    st.rewards[:] = 1.0
    relabel_rewards(st, disc, env_reward_coef=0.5)
    np.testing.assert_allclose(st.rewards, expected + 0.5, rtol=1e-6)


def test_a_resumed_gail_reward_keeps_the_discriminators_adam_moments():
    rng = np.random.default_rng(2)
    eo, ea, po, pa = _two_distributions(64, rng)
    cfg = gail_cfg(epochs=2, batch_size=32)
    first = GailReward(Discriminator((4,), np.float32, Discrete(3), cfg), eo, ea, cfg)
    first.disc.fit(eo, ea, po, pa, epochs=2, batch_size=32)
    buf = io.BytesIO()  # through the file, as a checkpoint goes (the live state dict shares tensors)
    torch.save(first.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    again = GailReward(Discriminator((4,), np.float32, Discrete(3), cfg), eo, ea, cfg)
    again.load_state_dict(state)
    moments = [first.disc.optimizer.state[p]["exp_avg_sq"] for p in first.disc.parameters()]
    restored = [again.disc.optimizer.state[p]["exp_avg_sq"] for p in again.disc.parameters()]
    assert len(restored) == len(moments) > 0
    assert all(torch.equal(a, b) for a, b in zip(moments, restored, strict=True))
    # the same next fit from both
    torch.manual_seed(3)
    first.disc.fit(eo, ea, po, pa, epochs=1, batch_size=32)
    torch.manual_seed(3)
    again.disc.fit(eo, ea, po, pa, epochs=1, batch_size=32)
    for a, b in zip(first.disc.parameters(), again.disc.parameters(), strict=True):
        assert torch.equal(a, b)
    # a checkpoint from before the optimizer was kept still loads (weights only)
    old = GailReward(Discriminator((4,), np.float32, Discrete(3), cfg), eo, ea, cfg)
    old.load_state_dict(first.disc.state_dict())
    assert all(torch.equal(a, b) for a, b in zip(old.disc.parameters(), first.disc.parameters(), strict=True))
