"""RolloutStorage: per-env pointers, uint8 frames, GAE with termination/truncation, minibatches."""

import numpy as np
import pytest
import torch
from gymnasium.spaces import Discrete

from ppod_ros.algo.models import build_model
from ppod_ros.algo.storage import RolloutStorage
from ppod_ros.core.config import ModelConfig

SMALL_IMG = (40, 40, 6)


def _fill(st, **over):
    """Insert one row per step for all envs from (T, N) arrays."""
    T, N = st.num_steps, st.num_envs
    d = dict(
        obs=np.zeros((T, N, *st.obs_shape), st.obs_dtype),
        starts=np.zeros((T, N)),
        actions=np.zeros((T, N, st.action_dim)),
        logps=np.zeros((T, N)),
        values=np.zeros((T, N)),
        rewards=np.zeros((T, N)),
        terminated=np.zeros((T, N), bool),
        truncated=np.zeros((T, N), bool),
        final_values=np.zeros((T, N)),
    )
    d.update(over)
    ids = np.arange(N)
    for t in range(T):
        st.insert(
            ids,
            d["obs"][t],
            None,
            d["starts"][t],
            d["actions"][t],
            d["logps"][t],
            d["values"][t],
            d["rewards"][t],
            d["terminated"][t],
            d["truncated"][t],
            d["final_values"][t],
        )


def test_gae_termination_truncation_and_cut():
    """Env 0: terminates after t=1, is truncated after t=3 (bootstrap 0.7), cut at the end (0.6)."""
    st = RolloutStorage(5, 2, (1,), np.float32, 1, 0)
    rewards = np.array([[1, 0, 2, 0, 1], [1, 1, 1, 1, 1]], np.float32).T
    values = np.array([[0.5, 0.4, 0.3, 0.2, 0.1], [0.0, 0.0, 0.0, 0.0, 0.0]], np.float32).T
    term = np.zeros((5, 2), bool)
    trunc = np.zeros((5, 2), bool)
    final = np.zeros((5, 2), np.float32)
    term[1, 0] = True
    trunc[3, 0] = True
    final[3, 0] = 0.7
    final[2, 1] = 99.0  # ignored: not truncated
    _fill(st, rewards=rewards, values=values, terminated=term, truncated=trunc, final_values=final)
    gamma, lam = 0.9, 0.8
    st.compute_returns(np.array([0.6, 2.0]), gamma, lam)
    # hand computation, env 0 (gamma * lam = 0.72)
    d4 = 1 + 0.9 * 0.6 - 0.1  # 1.44, bootstrap from last_values
    d3 = 0 + 0.9 * 0.7 - 0.2  # 0.43, truncated: final value, no carry
    d2 = 2 + 0.9 * 0.2 - 0.3  # 1.88
    d1 = 0 - 0.4  # terminated: no bootstrap
    d0 = 1 + 0.9 * 0.4 - 0.5  # 0.86
    expected0 = [d0 + 0.72 * d1, d1, d2 + 0.72 * d3, d3, d4]
    assert np.allclose(expected0, [0.572, -0.4, 2.1896, 0.43, 1.44])
    np.testing.assert_allclose(st.advantages[:, 0], expected0, rtol=1e-6)
    # env 1: no episode end, rewards 1, values 0, bootstrap 2.0
    exp1, a = [], 0.0
    deltas = [1, 1, 1, 1, 1 + 0.9 * 2.0]
    for d in reversed(deltas):
        a = d + 0.72 * a
        exp1.insert(0, a)
    np.testing.assert_allclose(st.advantages[:, 1], exp1, rtol=1e-6)
    np.testing.assert_allclose(st.returns, st.advantages + values, rtol=1e-6)


def test_gae_terminated_wins_over_truncated():
    st = RolloutStorage(2, 1, (1,), np.float32, 1, 0)
    _fill(
        st,
        rewards=np.ones((2, 1)),
        values=np.zeros((2, 1)),
        terminated=np.array([[True], [False]]),
        truncated=np.array([[True], [False]]),
        final_values=np.full((2, 1), 5.0),
    )
    st.compute_returns(np.zeros(1), 0.99, 0.95)
    assert st.advantages[0, 0] == pytest.approx(1.0)


def test_per_env_pointers_and_full():
    st = RolloutStorage(3, 3, (2,), np.float32, 1, 4)
    assert not st.full
    st.insert(
        [0, 2],
        np.ones((2, 2)),
        np.full((2, 4), 7.0),
        [1, 1],
        [[1], [2]],
        [0, 0],
        [0, 0],
        [1.0, 2.0],
        [False, False],
        [False, False],
        None,
    )
    st.insert([2], np.full((1, 2), 3.0), np.zeros((1, 4)), [0], [[5]], [-1.0], [0.5], [9.0], [False], [True], [0.25])
    assert st.ptr.tolist() == [1, 0, 2]
    assert st.rewards[:, 2].tolist() == [2.0, 9.0, 0.0]
    assert st.rewards[0, 0] == 1.0 and st.actions[1, 2, 0] == 5.0 and st.truncated[1, 2]
    assert st.final_values[1, 2] == 0.25 and st.hidden[0, 0].tolist() == [7.0] * 4
    assert (st.obs[1, 2] == 3.0).all() and (st.obs[:, 1] == 0).all()
    st.insert([2], np.zeros((1, 2)), np.zeros((1, 4)), [0], [[0]], [0], [0], [0], [False], [False], None)
    assert st.env_full(2) and not st.full
    with pytest.raises(RuntimeError, match="full"):
        st.insert([2], np.zeros((1, 2)), np.zeros((1, 4)), [0], [[0]], [0], [0], [0], [False], [False], None)
    with pytest.raises(ValueError, match="duplicate"):
        st.insert(
            [0, 0],
            np.zeros((2, 2)),
            np.zeros((2, 4)),
            [0, 0],
            [[0], [0]],
            [0, 0],
            [0, 0],
            [0, 0],
            [False] * 2,
            [False] * 2,
            None,
        )
    with pytest.raises(RuntimeError, match="full rollout"):
        st.compute_returns(np.zeros(3), 0.99, 0.95)
    for _ in range(2):
        st.insert(
            [0, 1],
            np.zeros((2, 2)),
            np.zeros((2, 4)),
            [0, 0],
            [[0], [0]],
            [0, 0],
            [0, 0],
            [0, 0],
            [False] * 2,
            [False] * 2,
            None,
        )
    assert st.env_full(0) and not st.full
    with pytest.raises(RuntimeError):
        st.insert(
            [0, 1],
            np.zeros((2, 2)),
            np.zeros((2, 4)),
            [0, 0],
            [[0], [0]],
            [0, 0],
            [0, 0],
            [0, 0],
            [False] * 2,
            [False] * 2,
            None,
        )
    st.insert([1], np.zeros((1, 2)), np.zeros((1, 4)), [0], [[0]], [0], [0], [0], [False], [False], None)
    assert st.full
    st.reset()
    assert st.ptr.tolist() == [0, 0, 0] and not st.full


def test_uint8_storage_and_torch_inputs():
    st = RolloutStorage(2, 2, (8, 8, 6), np.uint8, 1, 3)
    assert st.obs.dtype == np.uint8 and st.obs.nbytes == 2 * 2 * 8 * 8 * 6
    frames = torch.randint(0, 256, (2, 2, 8, 8, 6), dtype=torch.uint8)
    for t in range(2):
        st.insert(
            torch.arange(2),
            frames[t],
            torch.randn(2, 3),
            torch.ones(2),
            torch.zeros(2, 1),
            torch.zeros(2),
            torch.zeros(2),
            torch.zeros(2),
            torch.zeros(2, dtype=torch.bool),
            torch.zeros(2, dtype=torch.bool),
            torch.zeros(2),
        )
    assert np.array_equal(st.obs, frames.numpy())
    st.compute_returns(torch.zeros(2), 0.99, 0.95)
    for recurrent in (False, True):
        for mb in st.minibatches(2, recurrent=recurrent, generator=0):
            assert mb["obs"].dtype == torch.uint8


def _random_storage(T=6, N=4, H=3, seed=0):
    rng = np.random.default_rng(seed)
    st = RolloutStorage(T, N, (2,), np.float32, 1, H)
    obs = np.stack(np.meshgrid(np.arange(T), np.arange(N), indexing="ij"), -1).astype(np.float32)  # (t, env)
    for t in range(T):
        st.insert(
            np.arange(N),
            obs[t],
            rng.normal(size=(N, H)),
            rng.random(N) < 0.2,
            rng.integers(0, 3, (N, 1)),
            rng.normal(size=N),
            rng.normal(size=N),
            rng.normal(size=N),
            rng.random(N) < 0.1,
            np.zeros(N, bool),
            None,
        )
    st.compute_returns(rng.normal(size=N), 0.99, 0.95)
    return st


def test_feedforward_minibatches_cover_everything_once():
    st = _random_storage()
    mbs = list(
        st.minibatches(4, recurrent=False, normalize_advantages=False, generator=torch.Generator().manual_seed(1))
    )
    assert len(mbs) == 4
    seen = torch.cat([mb["obs"].reshape(-1, 2) for mb in mbs])
    assert seen.shape == (24, 2)
    assert sorted(map(tuple, seen.long().tolist())) == [(t, e) for t in range(6) for e in range(4)]
    for mb in mbs:
        B = mb["obs"].shape[1]
        assert mb["obs"].shape[0] == 1 and mb["actions"].shape == (1, B, 1) and mb["hidden0"].shape == (B, 3)
        t, e = mb["obs"][0, :, 0].long(), mb["obs"][0, :, 1].long()
        assert torch.equal(mb["advantages"][0], torch.from_numpy(st.advantages[t, e]))
        assert torch.equal(mb["hidden0"], torch.from_numpy(st.hidden[t, e]))
        assert torch.equal(mb["returns"][0], torch.from_numpy(st.returns[t, e]))


def test_recurrent_minibatches_are_whole_env_sequences():
    st = _random_storage(N=5)
    mbs = list(st.minibatches(2, recurrent=True, normalize_advantages=False, generator=np.random.default_rng(3)))
    assert len(mbs) == 2
    envs = []
    for mb in mbs:
        assert mb["obs"].shape[0] == 6
        e = mb["obs"][0, :, 1].long()
        assert (mb["obs"][:, :, 0] == torch.arange(6.0)[:, None]).all()  # time order preserved
        assert torch.equal(mb["hidden0"], torch.from_numpy(st.hidden[0, e.numpy()]))
        assert torch.equal(mb["starts"], torch.from_numpy(st.starts[:, e.numpy()]))
        envs += e.tolist()
    assert sorted(envs) == list(range(5))
    # more minibatches than envs: one env per minibatch
    assert len(list(st.minibatches(9, recurrent=True, generator=0))) == 5


def test_advantage_normalisation_over_whole_rollout():
    st = _random_storage(T=10, N=4)
    for recurrent in (False, True):
        adv = torch.cat([mb["advantages"].reshape(-1) for mb in st.minibatches(4, recurrent, True, generator=0)])
        assert abs(float(adv.mean())) < 1e-5 and abs(float(adv.std()) - 1.0) < 1e-3
    raw = torch.cat([mb["advantages"].reshape(-1) for mb in st.minibatches(4, False, False, generator=0)])
    assert sorted(raw.tolist()) == pytest.approx(sorted(st.advantages.ravel().tolist()))


def test_recurrent_minibatches_reproduce_rollout_logps_and_values():
    """Fill a storage by act() with slots at different rates and resets mid-rollout; re-evaluate."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    T, N = 30, 5
    model = build_model(SMALL_IMG, np.uint8, Discrete(9), ModelConfig(gru_hidden=32))
    st = RolloutStorage(T, N, SMALL_IMG, np.uint8, 1, model.hidden_size)
    hidden = model.initial_state(N) + 0.3  # stale state, masked by the first start
    start = np.ones(N, np.float32)
    ep_len = rng.integers(4, 12, N)
    t_in_ep = np.zeros(N, int)
    while not st.full:
        ids = np.array([i for i in range(N) if not st.env_full(i) and rng.random() < 0.7])  # uneven rates
        if ids.size == 0:
            continue
        obs = rng.integers(0, 256, (ids.size, *SMALL_IMG), dtype=np.uint8)
        h_in = hidden[ids]
        a, lp, v, h_new = model.act(obs, h_in, start[ids])
        hidden[ids] = h_new
        t_in_ep[ids] += 1
        done = t_in_ep[ids] >= ep_len[ids]
        trunc = done & (rng.random(ids.size) < 0.5)
        term = done & ~trunc
        st.insert(ids, obs, h_in, start[ids], a, lp, v, rng.random(ids.size), term, trunc, rng.normal(size=ids.size))
        start[ids] = done.astype(np.float32)
        t_in_ep[ids[done]] = 0
    assert st.starts[1:].sum() >= 5  # resets in the middle of the rollout
    st.compute_returns(np.zeros(N), 0.99, 0.95)
    n_checked = 0
    with torch.no_grad():
        for mb in st.minibatches(2, recurrent=True, generator=0):
            out = model.evaluate(mb["obs"], mb["hidden0"], mb["starts"], mb["actions"])
            assert (out["logp"] - mb["logps"]).abs().max() < 1e-6
            assert (out["value"] - mb["values"]).abs().max() < 1e-6
            n_checked += mb["logps"].numel()
        assert n_checked == T * N
        # feed-forward minibatches of a recurrent model are length-1 sequences from the stored state
        for mb in st.minibatches(3, recurrent=False, generator=0):
            out = model.evaluate(mb["obs"], mb["hidden0"], mb["starts"], mb["actions"])
            assert (out["logp"] - mb["logps"]).abs().max() < 1e-6


def test_a_subset_of_envs_gives_the_same_returns_as_those_envs_in_the_whole_rollout():
    """An update that leaves a lost slot out computes GAE over the others exactly as before."""
    rng = np.random.default_rng(3)
    st = RolloutStorage(6, 4, (2,), np.float32, 1, 0)
    term = rng.random((6, 4)) < 0.2
    trunc = (rng.random((6, 4)) < 0.2) & ~term
    _fill(
        st,
        obs=rng.normal(size=(6, 4, 2)).astype(np.float32),
        rewards=rng.normal(size=(6, 4)),
        values=rng.normal(size=(6, 4)),
        terminated=term,
        truncated=trunc,
        final_values=rng.normal(size=(6, 4)),
    )
    last = rng.normal(size=4)
    st.compute_returns(last, 0.99, 0.95)
    sub = st.subset([3, 1])
    assert sub.num_envs == 2 and sub.ptr.tolist() == [6, 6] and sub.full
    np.testing.assert_array_equal(sub.obs, st.obs[:, [3, 1]])
    sub.compute_returns(last[[3, 1]], 0.99, 0.95)
    np.testing.assert_allclose(sub.advantages, st.advantages[:, [3, 1]], rtol=1e-6)
    np.testing.assert_allclose(sub.returns, st.returns[:, [3, 1]], rtol=1e-6)
    sub.obs[0, 0] = 42.0  # a copy: the whole rollout is untouched
    assert not (st.obs[0, 3] == 42.0).any()
