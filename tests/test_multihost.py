"""The stack over three simulated machines (network namespaces on a private bridge, ppod_ros/tools/netns.py).

Host A runs replay_node and learner_node, hosts B and C each the sims of half the slots, every one
with ``ppod launch --nodes ... --slots ... --discovery subnet --peers ...``. The Corridor trains to
success; host C is lost mid-run (its processes killed, its link dropped): training goes on with
B's slots, C's partial episodes never reach D_R/D_V, and C's slots resume when it returns.

Discovery is widened only inside the namespaces this test makes; their only routes are the
private subnet 10.213.7.0/24 and multicast on it. Needs root and ``ip netns``; skips otherwise.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import NodeProc, poll_until  # noqa: E402  (tests/ is on the path)

pytestmark = [pytest.mark.ros, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config" / "test_corridor.yaml"
DEMOS = REPO / "ppod_ros" / "data" / "demos" / "corridor"


def _updates(out: str) -> int:
    found = re.findall(r"update (\d+):", out)
    return int(found[-1]) if found else 0


def _launch(hosts, host, ros_env, ros_domain, tmp_path, *args: str) -> NodeProc:
    """``ppod launch`` of the test Corridor inside ``host``'s namespace (``hosts=None``: here)."""
    from ppod_ros.tools import netns

    cmd = [
        *(sys.executable, "-m", "ppod_ros.tools.cli", "launch", str(CONFIG)),
        *("--domain-id", str(ros_domain), "--no-color"),
        *("--run-dir", str(tmp_path / f"run_{host}")),
        *("--set", f"demo_dir={DEMOS}", "--set", "log.tensorboard=false"),
        *("--set", "ros.resend_timeout=0.5", "--set", "ros.lost_timeout=2.5"),
        *args,
    ]
    env = dict(ros_env)
    if hosts is not None:
        cmd = ["ip", "netns", "exec", hosts.ns(host), *cmd]
        env.update(netns.UDP_ONLY)
    return NodeProc(cmd, env, tmp_path / f"launch_{host}_{len(list(tmp_path.glob('launch_*')))}.log")


def _netns():
    from ppod_ros.tools import netns

    why = netns.unavailable()
    if why:
        pytest.skip(f"multi-host test: {why}")
    return netns


def test_training_spans_three_hosts_and_survives_losing_one(ros_env, ros_domain, tmp_path):
    netns = _netns()
    from ppod_ros.algo.replay import ReplayStore
    from ppod_ros.core.config import ReplayConfig

    with netns.Hosts(["a", "b", "c"]) as hosts:
        for h in hosts.names:  # no route out: only the private subnet and its multicast, no IPv6 default
            routes = [r for r in hosts.routes(h, 4) if not r.startswith(("local ", "broadcast "))]
            assert sorted(r.split()[0] for r in routes) == ["10.213.7.0/24", "224.0.0.0/4"], routes
            assert not [r for r in hosts.routes(h, 6) if r.startswith("default")]

        def launch(host: str, *args: str) -> NodeProc:
            peers = ",".join(hosts.addr[o] for o in hosts.names if o != host)
            return _launch(hosts, host, ros_env, ros_domain, tmp_path, "--discovery", "subnet", "--peers", peers, *args)

        a = launch("a", "--nodes", "replay,learner", "--frames", "40000")
        b = launch("b", "--nodes", "sim", "--slots", "0-3")
        c = launch("c", "--nodes", "sim", "--slots", "4-7")
        try:
            out = a.wait_for_output("update 3:", 240)
            assert "discovery widened beyond this machine on purpose (--discovery subnet)" in out
            assert "ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET" in out
            assert "sim_node_4_7" in c.output() and "sim_node_0_3" in b.output()

            # host C is lost: a machine that loses power and its cable at once
            mark = len(a.output())
            hosts.kill("c")
            hosts.cut("c")
            out = a.wait_for_output("slots 4-7: served by no sim_node", 30, since=mark)
            at_loss = _updates(out)
            poll_until(lambda: _updates(a.output()) >= at_loss + 3, 180, "3 updates with host C gone", [a, b])
            assert "without slots 4, 5, 6, 7" in a.output()[mark:]

            # C returns: its link, then its sims
            mark = len(a.output())
            hosts.restore("c")
            c = launch("c", "--nodes", "sim", "--slots", "4-7")
            a.wait_for_output("slots 4-7: served again", 60, since=mark)
            assert a.proc.wait(420) == 0, a.output()[-4000:]
        finally:
            for p in (a, b, c):
                p.stop(timeout=5.0)
        out = a.output()
        assert "learner_node finished (frame budget reached)" in out
        assert "served by 2 sim_nodes" not in out
        # the returned C served live episodes again (sim_node's last line: its episodes and steps)
        served = re.search(r"slots 4-7: (\d+) episodes, (\d+) steps served", c.output())
        assert served and int(served.group(1)) >= 1, c.output()[-3000:]

    summary = json.loads((tmp_path / "run_a" / "summary.json").read_text())
    assert summary["frames"] >= 40000
    assert summary["replay/lost_episodes"] >= 1  # C's episodes in flight when it died were dropped
    assert summary["replay/success_rate"] >= 0.8, summary.get("history", [])[-3:]  # learned
    store = ReplayStore.load(tmp_path / "run_a" / "replay", ReplayConfig(rho=0.1, phi=0.0))
    eps = store.dr_episodes() + store.dv_episodes()
    assert len(eps) > 1
    for ep in eps:  # whole episodes only: C's partial ones never entered D_R or D_V
        T = len(ep)
        assert ep.obs.shape[0] == T + 1 and (ep.terminated[-1] or ep.truncated[-1])
        assert not (ep.terminated[:-1].any() or ep.truncated[:-1].any())
        if ep.meta.get("source") == "live":
            assert np.isfinite(ep.values[:-1]).mean() > 0.9


def test_a_discovery_server_connects_hosts_without_multicast(ros_env, ros_domain, tmp_path):
    """Host A runs the Fast DDS Discovery Server beside the replay node and the learner, host B
    every sim; nothing else tells them about each other. A short run reaches its frame budget."""
    netns = _netns()
    with netns.Hosts(["a", "b"]) as hosts:
        server = f"{hosts.addr['a']}:11811"
        wide = ("--discovery", "server", "--discovery-server", server)
        a = _launch(
            hosts, "a", ros_env, ros_domain, tmp_path, *wide, "--nodes", "discovery,replay,learner", "--frames", "6000"
        )
        b = _launch(hosts, "b", ros_env, ros_domain, tmp_path, *wide, "--nodes", "sim", "--slots", "0-7")
        try:
            a.wait_for_output("started discovery_server", 30)
            assert a.proc.wait(240) == 0, a.output()[-4000:]
        finally:
            for p in (a, b):
                p.stop(timeout=5.0)
    out = a.output()
    assert f"discovery server {server}" in out and "learner_node finished (frame budget reached)" in out
    assert "sim_node_0_7" in b.output() and "without slots" not in out


def test_a_slot_served_by_two_sims_is_reported(ros_env, ros_domain, tmp_path):
    """Two machines given overlapping slot ranges (here both on this one, LOCALHOST): the replay
    node names the slot and both sims within a few seconds."""
    replay = _launch(None, "a", ros_env, ros_domain, tmp_path, "--nodes", "replay")
    sims = [
        _launch(None, "b", ros_env, ros_domain, tmp_path, "--nodes", "sim", "--slots", "0-4"),
        _launch(None, "c", ros_env, ros_domain, tmp_path, "--nodes", "sim", "--slots", "4-7"),
    ]
    try:
        out = replay.wait_for_output("served by 2 sim_nodes at once", 60)
        line = next(x for x in out.splitlines() if "served by 2 sim_nodes" in x)
        assert "slots 4:" in line and "sim_node_0_4@" in line and "sim_node_4_7@" in line, line
    finally:
        for p in (replay, *sims):
            p.stop(timeout=5.0)
