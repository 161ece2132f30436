"""PPO / PPO+D / PPO+BC loss terms and the update."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from gymnasium.spaces import Box, Discrete

from ppod_ros.algo.models import build_model
from ppod_ros.algo.ppo import PPO, bc_losses, ppo_losses
from ppod_ros.algo.storage import RolloutStorage
from ppod_ros.core.config import ConfigError, ModelConfig, PPOConfig, from_dict


def ppo_cfg(**kw) -> PPOConfig:
    """The settings these tests were written for: PPO's former internal defaults (epochs 4,
    num_minibatches 4, entropy_coef 0.01) unless a test sets them."""
    return PPOConfig(**{"epochs": 4, "num_minibatches": 4, "entropy_coef": 0.01, **kw})


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def _known_case():
    ratio = torch.tensor([1.5, 0.5, 1.1, 0.7])
    new_logp = torch.log(ratio).requires_grad_(True)
    old_logp = torch.zeros(4)
    adv = torch.tensor([1.0, -1.0, -2.0, 2.0])
    values = torch.tensor([1.0, 2.0, 3.0, 4.0], requires_grad=True)
    returns = torch.tensor([1.5, 2.0, 2.0, 4.0])
    entropy = torch.tensor([1.0, 2.0, 3.0, 2.0], requires_grad=True)
    return new_logp, old_logp, adv, values, returns, entropy


def test_ppo_loss_terms_against_hand_computed_values():
    new_logp, old_logp, adv, values, returns, entropy = _known_case()
    t = ppo_losses(new_logp, old_logp, adv, values, returns, entropy, clip=0.2, value_coef=0.5, entropy_coef=0.01)
    loss = t["loss"]
    t = {k: v.detach() for k, v in t.items()}
    assert torch.allclose(t["ratio"], torch.tensor([1.5, 0.5, 1.1, 0.7]))
    # per step -min(r A, clip(r) A):
    #   r=1.5, A=+1 -> clipped above at 1.2     -> -1.2
    #   r=0.5, A=-1 -> clipped below at 0.8     -> +0.8
    #   r=1.1, A=-2 -> inside the range         -> +2.2
    #   r=0.7, A=+2 -> unclipped is the minimum -> -1.4
    assert float(t["policy_loss"]) == pytest.approx((-1.2 + 0.8 + 2.2 - 1.4) / 4)
    assert float(t["value_loss"]) == pytest.approx((0.25 + 0 + 1 + 0) / 4)
    assert float(t["entropy"]) == pytest.approx(2.0)
    assert float(t["loss"]) == pytest.approx(0.1 + 0.5 * 0.3125 - 0.01 * 2.0)
    assert float(t["clip_fraction"]) == pytest.approx(0.75)
    r = np.array([1.5, 0.5, 1.1, 0.7])
    assert float(t["approx_kl"]) == pytest.approx(np.mean((r - 1) - np.log(r)), rel=1e-5)
    assert float(t["bc_loss"]) == 0.0
    loss.backward()
    g = new_logp.grad  # d loss / d logp = -r A / 4 where unclipped, 0 where clipped
    assert g[0] == 0.0 and g[1] == 0.0
    assert float(g[2]) == pytest.approx(1.1 * 2 / 4) and float(g[3]) == pytest.approx(-0.7 * 2 / 4)
    assert torch.allclose(values.grad, 0.5 * 2 * (values - returns).detach() / 4)
    assert torch.allclose(entropy.grad, torch.full((4,), -0.01 / 4))


def _discrete_storage(model, T=16, N=4, replay_envs=(), seed=0):
    """A rollout from the model; envs in ``replay_envs`` execute arbitrary actions with logp 0."""
    rng = np.random.default_rng(seed)
    obs_dim = model.obs_shape[0]
    st = RolloutStorage(T, N, model.obs_shape, np.float32, model.action_dim, model.hidden_size)
    for t in range(T):
        obs = rng.normal(size=(N, obs_dim)).astype(np.float32)
        a, lp, v, _ = model.act(obs)
        for e in replay_envs:
            a[e] = (
                torch.from_numpy(rng.integers(0, model.n_outputs, 1).astype(np.float32))
                if model.discrete
                else torch.from_numpy(rng.normal(size=model.action_dim).astype(np.float32))
            )
            lp[e] = 0.0
        st.insert(
            np.arange(N),
            obs,
            None,
            np.zeros(N) if t else np.ones(N),
            a,
            lp,
            v,
            rng.normal(size=N),
            rng.random(N) < 0.05,
            np.zeros(N, bool),
            None,
        )
    st.compute_returns(np.zeros(N), 0.99, 0.95)
    return st


def test_ratio_is_pi_theta_when_behaviour_logp_is_zero():
    model = build_model((5,), np.float32, Discrete(4), ModelConfig())
    st = _discrete_storage(model, replay_envs=(0, 1, 2, 3))
    assert (st.logps == 0).all()
    ppo = PPO(model, ppo_cfg(num_minibatches=1))
    mb = next(st.minibatches(1, recurrent=False, generator=0))
    with torch.no_grad():
        terms = ppo.minibatch_loss(mb)
        probs = F.softmax(model.policy_head(model.policy_net(mb["obs"][0])), -1)
        pi_a = probs.gather(-1, mb["actions"][0].long()).squeeze(-1)
    assert torch.allclose(terms["ratio"][0], pi_a, atol=1e-6)
    assert (terms["ratio"] < 1).all()


def test_live_and_replayed_statistics_are_split():
    """approx_kl / clip_fraction over all steps count a replayed step's ratio pi(a|s) < 1 as drift;
    the _live ones do not, and replay_prob is the mean pi(a|s) of the replayed actions."""
    model = build_model((5,), np.float32, Discrete(4), ModelConfig())
    st = _discrete_storage(model, replay_envs=(0,))
    with torch.no_grad():
        probs = F.softmax(model.policy_head(model.policy_net(torch.from_numpy(st.obs[:, 0]))), -1)
        pi_a = probs.gather(-1, torch.from_numpy(st.actions[:, 0]).long()).squeeze(-1)
    # one epoch, one minibatch: the statistics are taken before the only step
    stats = PPO(model, ppo_cfg(epochs=1, num_minibatches=1), seed=0).update(st)
    assert stats["approx_kl_live"] == pytest.approx(0.0, abs=1e-6)
    assert stats["clip_fraction_live"] == 0.0
    assert stats["approx_kl"] > 0.05 and stats["clip_fraction"] > 0.2  # env 0's quarter of the steps
    assert stats["replay_prob"] == pytest.approx(float(pi_a.mean()), rel=1e-5)
    plain = PPO(model, ppo_cfg(epochs=1, num_minibatches=1), seed=0).update(_discrete_storage(model))
    assert math.isnan(plain["replay_prob"]) and math.isfinite(plain["approx_kl_live"])


def test_bc_loss_is_cross_entropy_on_logits():
    logits = torch.tensor([[2.0, -1.0, 0.5], [0.0, 3.0, -2.0]])
    actions = torch.tensor([[2.0], [1.0]])
    bc = bc_losses(actions, logits=logits)
    manual = -torch.log_softmax(logits, -1)[torch.arange(2), actions[:, 0].long()]
    assert torch.allclose(bc, manual)
    # the authors' defect (cross-entropy applied to probabilities) gives something else
    wrong = F.cross_entropy(F.softmax(logits, -1), actions[:, 0].long(), reduction="none")
    assert not torch.allclose(bc, wrong, atol=1e-2)
    # continuous: squared error of the Gaussian mean, averaged over action dims
    mean = torch.tensor([[0.0, 1.0], [2.0, 2.0]])
    act = torch.tensor([[1.0, 1.0], [0.0, 2.0]])
    assert torch.allclose(bc_losses(act, mean=mean), torch.tensor([0.5, 2.0]))


@pytest.mark.parametrize("space", [Discrete(4), Box(-1, 1, (2,))])
def test_ppo_bc_replaces_surrogate_on_replayed_steps_only(space):
    model = build_model((5,), np.float32, space, ModelConfig())
    st = _discrete_storage(model, T=8, N=4, replay_envs=(1, 3))
    cfg = ppo_cfg(bc_coef=2.0, clip=0.2, value_coef=0.5, entropy_coef=0.01)
    ppo = PPO(model, cfg, bc_on_replays=True)  # ppo_bc
    mb = next(st.minibatches(1, recurrent=True, generator=0))  # (T, N) with all envs
    with torch.no_grad():
        terms = ppo.minibatch_loss(mb)
        out = model.evaluate(mb["obs"], mb["hidden0"], mb["starts"], mb["actions"])
    m = mb["logps"] == 0
    assert m[:, [1, 3]].all() and not m[:, [0, 2]].any()
    if model.discrete:
        bc = -torch.log_softmax(out["logits"], -1).gather(-1, mb["actions"].long()).squeeze(-1)
    else:
        bc = (out["mean"] - mb["actions"]).pow(2).mean(-1)
    ratio = torch.exp(out["logp"] - mb["logps"])
    adv = mb["advantages"]
    pg = -torch.min(ratio * adv, ratio.clamp(0.8, 1.2) * adv)
    per_step = torch.where(m, 2.0 * bc, pg)
    expected = per_step.mean() + 0.5 * (out["value"] - mb["returns"]).pow(2).mean() - 0.01 * out["entropy"].mean()
    assert float(terms["loss"]) == pytest.approx(float(expected), rel=1e-5, abs=1e-6)
    assert float(terms["bc_loss"]) == pytest.approx(float(bc[m].mean()), rel=1e-5)
    assert float(terms["policy_loss"]) == pytest.approx(float(pg[~m].mean()), rel=1e-5, abs=1e-7)
    # value loss and entropy do not depend on the algo
    with torch.no_grad():
        plain = PPO(model, cfg, bc_on_replays=False).minibatch_loss(mb)
    assert float(plain["value_loss"]) == pytest.approx(float(terms["value_loss"]))
    assert float(plain["entropy"]) == pytest.approx(float(terms["entropy"]))


def _full_batch_loss(ppo, st):
    with torch.no_grad():
        mb = next(st.minibatches(1, recurrent=ppo.model.is_recurrent, normalize_advantages=True, generator=0))
        return float(ppo.minibatch_loss(mb)["loss"])


@pytest.mark.parametrize("algo,space", [("ppo", Discrete(4)), ("ppo", Box(-1, 1, (2,))), ("ppo_bc", Discrete(4))])
def test_update_reduces_loss_on_fixed_batch(algo, space):
    model = build_model((5,), np.float32, space, ModelConfig())
    st = _discrete_storage(model, T=32, N=4, replay_envs=(0,))
    ppo = PPO(
        model,
        ppo_cfg(lr=1e-3, epochs=4, num_minibatches=2, clip=0.2, value_coef=0.5, entropy_coef=0.0, max_grad_norm=0.5),
        bc_on_replays=algo == "ppo_bc",
        seed=0,
    )
    before = _full_batch_loss(ppo, st)
    stats = ppo.update(st)
    after = _full_batch_loss(ppo, st)
    assert after < before - 1e-3
    for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "bc_loss", "grad_norm"):
        assert k in stats and math.isfinite(stats[k])
    assert stats["updates"] == 8
    assert (stats["bc_loss"] > 0) == (algo == "ppo_bc")


def test_recurrent_update_runs_and_first_minibatch_ratio_is_one():
    model = build_model((40, 40, 6), np.uint8, Discrete(9), ModelConfig(gru_hidden=32))
    T, N = 12, 3
    st = RolloutStorage(T, N, model.obs_shape, np.uint8, 1, model.hidden_size)
    rng = np.random.default_rng(0)
    h = model.initial_state(N)
    for t in range(T):
        obs = rng.integers(0, 256, (N, 40, 40, 6), dtype=np.uint8)
        s = np.ones(N) if t in (0, 5) else np.zeros(N)
        a, lp, v, h_new = model.act(obs, h, s)
        st.insert(np.arange(N), obs, h, s, a, lp, v, rng.normal(size=N), np.full(N, t == 4), np.zeros(N, bool), None)
        h = h_new
    st.compute_returns(model.value(obs, h, np.zeros(N)), 0.99, 0.95)
    ppo = PPO(model, ppo_cfg(epochs=2, num_minibatches=2, clip=0.1), seed=0)
    mb = next(st.minibatches(2, recurrent=True, generator=0))
    with torch.no_grad():
        r = ppo.minibatch_loss(mb)["ratio"]
    assert torch.allclose(r, torch.ones_like(r), atol=1e-5)  # unchanged weights: on-policy ratio 1
    stats = ppo.update(st)
    assert stats["updates"] == 4 and math.isfinite(stats["loss"])


def test_grad_norm_is_clipped():
    model = build_model((5,), np.float32, Discrete(4), ModelConfig())
    st = _discrete_storage(model, T=16, N=2)
    before = [p.detach().clone() for p in model.parameters()]
    ppo = PPO(model, ppo_cfg(lr=1.0, epochs=1, num_minibatches=1, max_grad_norm=1e-3, adam_eps=1e-5))
    # Adam normalises the step; use SGD to check the clipped step size directly
    ppo.optimizer = torch.optim.SGD(model.parameters(), lr=1.0)
    stats = ppo.update(st)
    step = torch.sqrt(sum(((p.detach() - b) ** 2).sum() for p, b in zip(model.parameters(), before)))
    assert stats["grad_norm"] > 1e-3 and float(step) == pytest.approx(1e-3, rel=1e-3)


def test_config_validation():
    model = build_model((5,), np.float32, Discrete(4), ModelConfig())
    with pytest.raises(ConfigError, match="trpo"):  # the algorithm is validated with the config
        from_dict({"algo": "trpo"})
    ppo = PPO(model)  # no config: PPOConfig's defaults
    assert ppo.optimizer.param_groups[0]["lr"] == 3e-4 and ppo.optimizer.param_groups[0]["eps"] == 1e-5
    ppo = PPO(model, PPOConfig(gamma=0.99))  # other ppo.* fields are carried along, the rest default
    assert ppo.optimizer.param_groups[0]["lr"] == 3e-4 and ppo.optimizer.param_groups[0]["eps"] == 1e-5
