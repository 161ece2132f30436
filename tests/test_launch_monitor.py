"""The launcher's monitor loop with plain child programs (no ROS): what each exit means, respawns,
and a terminal that goes away."""

from __future__ import annotations

import io
import sys

from ppod_ros.tools import launch


def spec(name: str, code: str) -> launch.NodeSpec:
    return launch.NodeSpec(name, "unused", argv=[sys.executable, "-c", code])


SLEEPER = "import time\nprint('up', flush=True)\ntime.sleep(60)"


def run(tmp_path, specs, **kw) -> tuple[int, str]:
    out = io.StringIO()
    code = launch.Launcher(specs, tmp_path / "params.yaml", {}, tmp_path / "logs", out=out, grace=5.0, **kw).run(
        install_signals=False
    )
    return code, out.getvalue()


def test_the_learner_exiting_0_stops_the_stack_with_0(tmp_path):
    code, out = run(tmp_path, [spec("sim_node", SLEEPER), spec("learner_node", "print('done')")])
    assert code == 0 and "learner_node finished (frame budget reached): stopping the stack" in out
    assert "sim_node stopped" in out  # stopped by the launcher, not left running


def test_an_inference_only_learner_that_exits_0_was_stopped_not_at_a_budget(tmp_path):
    code, out = run(tmp_path, [spec("sim_node", SLEEPER), spec("learner_node", "print('bye')")], serves_only=True)
    assert code == 0 and "learner_node finished (stopped; it only served its policy)" in out
    assert "frame budget" not in out


def test_a_learner_stopped_before_its_budget_is_not_taken_for_a_finished_one(tmp_path):
    stopped = "raise SystemExit(130)"  # LearnerRun.exit_code of a run stopped by a signal not the launcher's
    code, out = run(tmp_path, [spec("sim_node", SLEEPER), spec("learner_node", stopped)])
    assert code == 1 and "frame budget reached" not in out
    assert "learner_node stopped (stopped by a signal before its end, exit code 130)" in out
    code, out = run(tmp_path, [spec("sim_node", SLEEPER), spec("learner_node", stopped)], respawn=True, respawn_delay=0)
    assert "respawning learner_node" in out and "frame budget reached" not in out


def test_a_configuration_error_stops_the_stack_even_with_respawn(tmp_path):
    code, out = run(tmp_path, [spec("sim_node", SLEEPER), spec("replay_node", "raise SystemExit(2)")], respawn=True)
    assert code == 1 and "replay_node could not start (configuration error" in out and "respawning" not in out


def test_a_dead_node_stops_the_stack_without_respawn_and_is_respawned_up_to_the_limit_with(tmp_path, monkeypatch):
    code, out = run(tmp_path, [spec("sim_node", SLEEPER), spec("replay_node", "raise SystemExit(1)")])
    assert code == 1 and "replay_node died (exit code 1)" in out and "replay_node is not respawned" in out
    monkeypatch.setattr(launch, "MAX_RESPAWNS", 2)
    code, out = run(
        tmp_path, [spec("sim_node", SLEEPER), spec("replay_node", "raise SystemExit(1)")], respawn=True, respawn_delay=0
    )
    assert code == 1 and out.count("respawning replay_node") == 2 and "(respawn 2/2)" in out
    assert out.count("started replay_node") == 3


def test_a_terminal_that_goes_away_does_not_stop_the_stack_from_stopping_in_order(tmp_path):
    class Gone(io.StringIO):
        def write(self, s):
            raise BrokenPipeError(32, "Broken pipe")

    lines = "import time\ntime.sleep(1.0)\n"  # the sleeper says 'up' before the stack stops
    lines += "".join(f"print('line {i}', flush=True)\n" for i in range(50))
    code = launch.Launcher(
        [spec("sim_node", SLEEPER), spec("learner_node", lines)],
        tmp_path / "params.yaml",
        {},
        tmp_path / "logs",
        out=Gone(),
        grace=5.0,
    ).run(install_signals=False)
    assert code == 0
    log = (tmp_path / "logs" / "learner_node.log").read_text()
    assert log.splitlines() == [f"line {i}" for i in range(50)]  # every line reached its log
    assert (tmp_path / "logs" / "sim_node.log").read_text().startswith("up\n")  # then its SIGINT traceback


def test_children_die_with_a_killed_launcher(tmp_path):
    """PR_SET_PDEATHSIG: a launcher killed with SIGKILL (no chance to stop its nodes) takes them along."""
    import os
    import signal
    import subprocess
    import time

    pidfile = tmp_path / "child.pid"
    child = f"import os, time\nopen({str(pidfile)!r}, 'w').write(str(os.getpid()))\ntime.sleep(120)"
    script = (
        "import sys\nfrom ppod_ros.tools import launch\n"
        f"specs = [launch.NodeSpec('sim_node', 'unused', argv=[sys.executable, '-c', {child!r}])]\n"
        f"params, logs = {str(tmp_path / 'p.yaml')!r}, {str(tmp_path / 'logs')!r}\n"
        "launch.Launcher(specs, params, {}, logs, out=sys.stdout).run()\n"
    )
    launcher = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while not (pidfile.exists() and pidfile.read_text()) and time.monotonic() < deadline:
        time.sleep(0.05)
    pid = int(pidfile.read_text())
    launcher.send_signal(signal.SIGKILL)
    launcher.wait(10)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:  # gone, or a zombie not yet reaped by whoever adopted it
            if open(f"/proc/{pid}/stat").read().split()[2] == "Z":
                break
        except OSError:
            break
        time.sleep(0.05)
    else:
        os.kill(pid, signal.SIGKILL)
        raise AssertionError("the node outlived its killed launcher")
