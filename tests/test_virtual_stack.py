"""The three nodes' sessions over an in-process bus with virtual time (tests/virtual_stack.py): many
episodes and updates of the real protocol, quickly, with no slot ever waiting for a time-out."""

from __future__ import annotations

from pathlib import Path

import pytest

from ppod_ros.core.config import load_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    "config, sets",
    [
        ("test_corridor.yaml", ["ppo.num_steps=32"]),
        # episodes (100-300 steps) longer than the rollout: slots fill and are held mid-episode
        ("sparse_lunar_lander.yaml", ["ppo.num_steps=64"]),
    ],
)
def test_updates_come_without_time_outs(tmp_path, config, sets):
    from virtual_stack import VirtualStack

    cfg = load_config(
        ROOT / "config" / config,
        [f"run_dir={tmp_path}", "log.tensorboard=false", "log.checkpoint_every=0", "torch_threads=1", *sets],
    )
    vs = VirtualStack(cfg, update_s=1.0)  # a PPO update keeps the learner busy for 1 s
    per_update = cfg.num_envs * cfg.ppo.num_steps
    vs.run(until_updates=4, max_time=60.0)
    assert vs.learner.updates == 4 and vs.learner.frames == 4 * per_update, (vs.now, vs.learner.stats())
    # 4 rollouts at lockstep speed and 4 one-second updates: far below any slot time-out
    assert vs.now < 4 * 1.0 + 5.0, vs.now
    st = vs.replay.stats()
    assert "session/lost" not in st and "session/reset_timeouts" not in st, st
    assert not vs.rejected and not vs.learner.rejected, (vs.rejected, vs.learner.rejected)
    assert vs.coord.live_episodes > 0 and sum(c.get("dr", 0) for c in vs.coord.source_counts) > 0
