"""``ppod view`` in headless Chromium (selenium) against real stacks on a private ROS domain id:

* a training run (``ppod launch``): the camera tiles update, a slot's source badge changes when a
  replay starts (and its tile then shows the replayed episode), the curves get points, the node
  panel lists the stack; a screenshot of the page is saved (``PPOD_VIEW_SCREENSHOT=path`` keeps it,
  that is how docs/img/view_training.png was made);
* a realtime ``sim_node``: a key press on the page arrives as a ``geometry_msgs/Twist`` on
  ``env0/cmd_vel``; a capture from the page writes a valid bag (keep) or nothing (discard); the
  simulator stops and comes back under the open page;
* the view process itself restarts under an open page: it shows "disconnected" and reconnects;
* a vector-state task (Corridor) gets a state plot instead of a camera tile.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros

CHROMIUM, CHROMEDRIVER = shutil.which("chromium"), shutil.which("chromedriver")
if not (CHROMIUM and CHROMEDRIVER):
    pytest.skip(
        "ppod view browser tests need headless Chromium: apt-get install chromium chromium-driver",
        allow_module_level=True,
    )
webdriver = pytest.importorskip("selenium.webdriver", reason="the view extra: pip install -e '.[view]'")
pytest.importorskip("aiohttp", reason="the view extra: pip install -e '.[view]'")

from conftest import poll_until  # noqa: E402  (tests/ is on the path, as for virtual_stack)
from selenium.webdriver.chrome.options import Options  # noqa: E402
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.action_chains import ActionChains  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
MINI = REPO / "config" / "one_box_easy_mini.yaml"
DEMOS = REPO / "ppod_ros" / "data" / "demos" / "one_box_easy_mini"


@pytest.fixture
def browser(tmp_path):
    opts = Options()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1400,1300"):
        opts.add_argument(a)
    drv = webdriver.Chrome(service=Service(CHROMEDRIVER, log_output=str(tmp_path / "chromedriver.log")), options=opts)
    drv.set_page_load_timeout(30)
    try:
        yield drv
    finally:
        drv.quit()


def _view(node_procs, ros_domain, *args, port: int = 0):
    p = node_procs(
        [sys.executable, "-m", "ppod_ros.tools.cli", "view", "--port", str(port), "--domain-id", str(ros_domain)]
        + list(args),
        name="view",
        ros_args=False,
    )
    out = p.wait_for_output("serving http://", 90)
    return p, re.search(r"serving (http://\S+/)", out).group(1)


def _conn(drv) -> str:
    return drv.find_element(By.ID, "conn").get_attribute("data-state")


def _tile(drv, slot: int):
    found = drv.find_elements(By.CSS_SELECTOR, f'.tile[data-slot="{slot}"]')
    return found[0] if found else None


def _frames(drv, slot: int) -> int:
    t = _tile(drv, slot)
    return int(t.get_attribute("data-frames") or 0) if t is not None else 0


def _badge(drv, slot: int) -> tuple[str, str, str]:
    t = _tile(drv, slot)
    if t is None:
        return "", "", ""
    b = t.find_element(By.CSS_SELECTOR, ".badge")
    return b.text, b.get_attribute("data-episode") or "", t.get_attribute("data-frame-episode") or ""


def _points(drv, chart: str) -> int:
    return int(drv.find_element(By.ID, chart).get_attribute("data-points") or 0)


def test_page_watches_a_training_run(node_procs, ros_domain, tmp_path, browser):
    slots = 3
    launch = node_procs(
        [
            sys.executable,
            "-m",
            "ppod_ros.tools.cli",
            "launch",
            str(MINI),
            "--domain-id",
            str(ros_domain),
            "--run-dir",
            str(tmp_path / "run"),
            "--no-color",
            "--frames",
            "100000000",
            *("--set", f"demo_dir={DEMOS}", "--set", f"num_envs={slots}", "--set", "ros.preview_hz=10"),
            *("--set", "replay.rho=0.5", "--set", "replay.phi=0.2", "--set", "env_kwargs.time_limit=40"),
            *("--set", "ppo.num_steps=32", "--set", "ppo.epochs=1", "--set", "ppo.num_minibatches=1"),
            *("--set", "log.tensorboard=false"),
        ],
        name="launch",
        ros_args=False,
    )
    view, url = _view(node_procs, ros_domain, "--config", str(MINI), "--set", f"num_envs={slots}")
    procs = (launch, view)
    browser.get(url)
    poll_until(lambda: _conn(browser) == "connected", 30, "the page to connect", procs)

    # every slot's tile updates
    poll_until(lambda: all(_frames(browser, k) >= 3 for k in range(slots)), 120, "frames in every tile", procs)
    before = [_frames(browser, k) for k in range(slots)]
    poll_until(
        lambda: all(_frames(browser, k) >= before[k] + 5 for k in range(slots)),
        30,
        lambda: f"the tiles to keep updating ({before} -> {[_frames(browser, k) for k in range(slots)]})",
        procs,
    )

    # a badge turns from live to a replay (from replay_node's /diagnostics), and the tile shows that episode
    seen: dict[int, list[str]] = {k: [] for k in range(slots)}

    def replay_started() -> bool:
        hit = False
        for k in range(slots):
            label, episode, frame_episode = _badge(browser, k)
            if label and (not seen[k] or seen[k][-1] != label):
                seen[k].append(label)
            if "live" in seen[k] and seen[k][-1] in ("D_R", "D_V") and episode and episode == frame_episode:
                hit = True
        return hit

    poll_until(replay_started, 120, lambda: f"a replay to start after a live episode, badges seen {seen}", procs)

    # the curves get points, the node panel shows the stack
    for chart in ("chart-success", "chart-fps", "chart-schedule", "chart-loss"):
        poll_until(lambda c=chart: _points(browser, c) > 0, 120, f"points in {chart}", procs)
    stack = {"/sim_node", "/replay_node", "/learner_node"}
    poll_until(lambda: stack <= set(browser.find_element(By.ID, "nodes").text.split()), 30, "the node list", procs)
    assert "/env0/step" in browser.find_element(By.ID, "topics").text
    assert browser.find_element(By.ID, "schedule").text.startswith("rho / phi")

    shot = Path(os.environ.get("PPOD_VIEW_SCREENSHOT") or tmp_path / "view.png")
    shot.parent.mkdir(parents=True, exist_ok=True)
    assert browser.save_screenshot(str(shot))
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert view.alive() and launch.alive()


def _realtime_params(tmp_path) -> Path:
    from ppod_ros.core.config import load_config, write_params_file

    cfg = load_config(
        MINI,
        [
            "num_envs=1",
            "ros.mode=realtime",
            "ros.rate_hz=20",
            "ros.preview_hz=10",
            "env_kwargs.time_limit=60",  # frames: 30 steps, 1.5 s at 20 Hz
            f"run_dir={tmp_path / 'run'}",
            f"demo_dir={DEMOS}",
        ],
    )
    return write_params_file(cfg, tmp_path / "realtime.yaml")


def test_teleop_and_capture_from_the_page(node_procs, ros_node, ros_domain, tmp_path, browser):
    from geometry_msgs.msg import Twist

    from ppod_ros.envs.teleop import twist_to_action
    from ppod_ros.io.bags import read_episode
    from ppod_ros.ros.topics import qos

    params = _realtime_params(tmp_path)
    sim = node_procs("sim_node.node", "--params-file", params)
    out = tmp_path / "demos"
    view, url = _view(node_procs, ros_domain, "--config", str(params), "--out", str(out))
    procs = [sim, view]
    twists: list[tuple[float, float]] = []
    ros_node.node.create_subscription(
        Twist, "/env0/cmd_vel", lambda m: twists.append((m.linear.x, m.angular.z)), qos("teleop")
    )

    def spinpoll_until(fn, timeout, what):
        return poll_until(lambda: (ros_node.spin(0.05), fn())[1], timeout, what, procs)

    browser.get(url)
    poll_until(lambda: _conn(browser) == "connected", 30, "the page to connect", procs)
    tile = poll_until(
        lambda: (t := _tile(browser, 0)) is not None and "realtime" in (t.get_attribute("title") or "") and t,
        60,
        "env0 to show as a realtime slot",
        procs,
    )
    tile.click()

    def press(key: str) -> None:
        ActionChains(browser).send_keys(key).perform()  # to the page, as a user types

    press("i")
    spinpoll_until(lambda: (1.0, 0.0) in twists, 20, lambda: f"a forward Twist on /env0/cmd_vel (got {twists[-5:]})")
    press("j")
    spinpoll_until(lambda: twists[-1] == (0.0, 1.0), 20, lambda: f"a left turn (got {twists[-5:]})")
    browser.find_element(By.CSS_SELECTOR, '#pad button[data-key="k"]').click()  # the on-screen stop
    spinpoll_until(lambda: twists[-1] == (0.0, 0.0), 20, lambda: f"a stop (got {twists[-5:]})")

    def cap_state() -> str:
        return browser.find_element(By.ID, "cap-state").get_attribute("data-state")

    # capture: drive forward, start (the held command carries over), the episode ends at its time
    # limit, keep -> a valid bag
    press("i")
    frames0 = _frames(browser, 0)
    browser.find_element(By.ID, "cap-start").click()
    poll_until(lambda: cap_state() == "running", 30, "the capture to start", procs)
    poll_until(lambda: cap_state() == "review", 90, lambda: browser.find_element(By.ID, "cap-log").text, procs)
    assert _frames(browser, 0) > frames0, "the tile updates while the episode runs"
    assert not list(out.glob("*.mcap"))  # nothing kept before the user says so
    browser.find_element(By.ID, "cap-keep").click()
    poll_until(lambda: (out / "demo_000.mcap").exists() and cap_state() == "idle", 30, "the kept bag", procs)
    ep = read_episode(out / "demo_000.mcap", expect_task="one_box_easy_mini")
    assert 0 < len(ep) <= 30 and (ep.truncated[-1] or ep.terminated[-1]) and ep.meta["source"] == "teleop"
    forward = twist_to_action(1.0, 0.0)
    assert (ep.actions[:, 0] == forward).sum() >= len(ep) // 2, ep.actions[:, 0]

    # a second one, discarded: nothing new in the folder, nothing left in review
    browser.find_element(By.ID, "cap-start").click()
    poll_until(lambda: cap_state() == "review", 90, lambda: browser.find_element(By.ID, "cap-log").text, procs)
    browser.find_element(By.ID, "cap-discard").click()
    poll_until(lambda: cap_state() == "idle", 30, "the discard", procs)
    assert sorted(p.name for p in out.glob("*.mcap")) == ["demo_000.mcap"]
    assert not list((out / ".review").iterdir())

    # the simulator stops and comes back under the open page: the view goes on, drives the new one
    sim.stop()
    poll_until(lambda: "realtime" not in (_tile(browser, 0).get_attribute("title") or ""), 30, "env0 gone", [view])
    sim2 = node_procs("sim_node.node", "--params-file", params)
    procs = [sim2, view]
    poll_until(lambda: "realtime" in (_tile(browser, 0).get_attribute("title") or ""), 60, "env0 back", procs)
    twists.clear()
    press(",")
    spinpoll_until(lambda: (-1.0, 0.0) in twists, 20, lambda: f"a backward Twist after the restart (got {twists[-5:]})")
    assert view.alive() and _conn(browser) == "connected"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_page_shows_disconnected_and_reconnects(node_procs, ros_domain, browser):
    port = _free_port()
    view, url = _view(node_procs, ros_domain, port=port)
    browser.get(url)
    poll_until(lambda: _conn(browser) == "connected", 30, "the page to connect", [view])
    assert view.stop() == 0
    assert "ppod view: stopped" in view.output() and "not stopped" not in view.output()  # a clean stop
    poll_until(lambda: _conn(browser) == "disconnected", 30, "the page to show 'disconnected'")
    assert "disconnected" in browser.find_element(By.ID, "conn").text
    view2, _ = _view(node_procs, ros_domain, port=port)
    poll_until(lambda: _conn(browser) == "connected", 30, "the page to reconnect", [view2])


def test_a_vector_task_gets_a_state_plot(node_procs, ros_node, ros_domain, browser):
    from std_srvs.srv import Trigger

    sim = node_procs(
        "sim_node.node", "-p", "env_id:=ppod_ros/Corridor-v0", "-p", "num_envs:=1", "-p", "ros.resend_timeout:=0.3"
    )
    view, url = _view(node_procs, ros_domain)
    answer = ros_node.call(ros_node.node.create_client(Trigger, "/env0/reset"), Trigger.Request(), timeout=60)
    assert answer.success, answer.message
    browser.get(url)
    poll_until(lambda: _frames(browser, 0) >= 2, 60, "state plots in env0's tile (re-sent s_0)", [sim, view])
    t = _tile(browser, 0)
    assert t.find_element(By.CSS_SELECTOR, "canvas.states").is_displayed()
    assert not t.find_element(By.CSS_SELECTOR, "canvas.cam").is_displayed()
    assert t.find_element(By.CSS_SELECTOR, ".ep").text == f"ep {answer.message} · t 0"


def test_badges_dim_when_the_replay_node_falls_silent(node_procs, ros_node, ros_domain, browser):
    from diagnostic_msgs.msg import DiagnosticArray

    from ppod_ros.ros.runtime import diagnostic_array
    from ppod_ros.ros.topics import qos

    pub = ros_node.node.create_publisher(DiagnosticArray, "/diagnostics", qos("diagnostics"))
    values = {"rho": 0.1, "phi": 0.3, "dr_size": 1, "dv_size": 0}
    values.update({"slot0/state": "replaying", "slot0/source": "dr", "slot0/episode": 7, "slot0/t": 4})
    view, url = _view(node_procs, ros_domain)
    browser.get(url)

    def badge():
        t = _tile(browser, 0)
        b = t.find_element(By.CSS_SELECTOR, ".badge") if t is not None else None
        return ("", "", "") if b is None else (b.text, b.get_attribute("data-stale"), b.get_attribute("title"))

    heard = {"n": 0}

    def publishing() -> bool:  # as the replay node does, once a second (here 5 Hz, to be quick)
        pub.publish(diagnostic_array(ros_node.node, "ppod/replay_node", "serving", values))
        heard["n"] += 1
        ros_node.spin(0.2)
        return badge()[0] == "D_R" and heard["n"] > 10

    poll_until(publishing, 60, lambda: f"env0's badge to read D_R (it reads {badge()})", [view])
    assert badge()[1] == "" and "slot state replaying" in badge()[2]  # heard: not dimmed
    poll_until(
        lambda: badge()[1] == "1", 30, lambda: f"the badge to dim once the replay node is silent: {badge()}", [view]
    )
    label, _, title = badge()
    assert label == "D_R" and "replay_node silent" in title  # its last word, marked as such


def test_names_from_the_graph_are_shown_as_text_not_markup(browser):
    """The node and topic panel: a name is not markup (a DDS participant need not follow ROS naming)."""
    from ppod_ros.tools.view.model import ViewModel
    from ppod_ros.tools.view.web import WebServer

    model = ViewModel(info={"slot_prefix": "env"})
    evil = '/x<img src=nowhere id=evil onerror="document.title=1">'
    model.graph.nodes = [evil]
    model.graph.topics = [{"name": evil, "types": ["<b id=bold>t</b>"], "publishers": 1, "subscribers": 0}]
    server = WebServer(model, "127.0.0.1", 0, state_period=0.05, frame_period=0.02)
    server.start()
    try:
        browser.get(f"http://127.0.0.1:{server.port}/")
        poll_until(lambda: evil in browser.find_element(By.ID, "nodes").text, 30, "the node list")
        topics = browser.find_element(By.ID, "topics").text
        assert evil in topics and "<b id=bold>t</b>" in topics
        assert not browser.find_elements(By.ID, "evil") and not browser.find_elements(By.ID, "bold")
    finally:
        server.stop()
