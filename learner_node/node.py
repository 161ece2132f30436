"""The learner node: pairs each slot's observation and step record by ``(episode, t)``, hands the
steps to :class:`ppod_ros.core.sessions.learner_batch.BatchSession` (batching, duplicates) which
answers them with :meth:`ppod_ros.algo.learner.Learner.act`, publishes the actions, trains.

It subscribes the same per-slot topics whatever the source (live sim or replay): nothing here knows,
or could know, where a step came from. Which policy serves (training, BC's evaluation, inference
only), the checkpoints and the summary are :class:`ppod_ros.core.sessions.learner_run.LearnerRun`'s,
through the experiment's run logger as in ``ppod train``; at the frame budget the node exits with
code 0, stopped before it with 130 (``LearnerRun.exit_code``).
"""

from __future__ import annotations

import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from ppod_ros.core.protocol import ActionMsg
from ppod_ros.core.sessions.learner_batch import BatchSession, silence_diagnosis
from ppod_ros.core.sessions.learner_run import LearnerRun
from ppod_ros.core.sessions.peers import slots_scope
from ppod_ros.core.sessions.replay_slots import UPDATING_HEARTBEAT
from ppod_ros.experiment import build
from ppod_ros.ros import codecs as rc
from ppod_ros.ros.params import declare_config
from ppod_ros.ros.runtime import Heartbeat, LogOnce, diagnostic_array, shutdown_logger, spin_node
from ppod_ros.ros.topics import qos, training_publisher, training_subscription


class LearnerNode(Node):
    def __init__(self, args: list[str] | None = None):
        super().__init__("learner_node")
        self.cfg = cfg = declare_config(self, args)
        self.exp = exp = build(cfg, shares_machine=True, log=self.get_logger().info)
        self.n = cfg.num_envs
        self.codec = rc.ObsCodec.from_space(exp.obs_space)
        self.action_spec = rc.ActionSpec.from_space(exp.action_space)
        # training, BC's evaluation or inference only; checkpoints and the summary (rclpy-free)
        self.run = LearnerRun(exp, self.n, log=self.get_logger().info, warn=self.get_logger().warning)
        self.learner = self.run.learner
        self.reject = LogOnce(self.get_logger())
        self.inputs = rc.StepDecoder(self.codec, self.action_spec, self.reject)
        self.encoded: dict[int, object] = {}  # slot -> the serialized action last published
        self.session = BatchSession(
            self.learner,
            self.n,
            cfg.ros.batch_wait,
            self,
            now=time.monotonic(),
            update_timeout=cfg.ros.update_timeout,
            unheard_timeout=cfg.ros.unheard_timeout,
        )
        p = cfg.ros.slot_prefix
        self._slots_in = slots_scope(self.get_namespace(), p)  # the replay node serving these slots says so
        self.action_pub = {k: training_publisher(self, Float64MultiArray, p, k, "action") for k in range(self.n)}
        self.step_subs = []  # per slot: its observation and step-record subscriptions
        for k in range(self.n):
            obs = training_subscription(
                self, self.codec.msg_type, p, k, self.codec.kind, lambda m, k=k: self._offer(k, self.inputs.obs(k, m))
            )
            rec = training_subscription(
                self, Float64MultiArray, p, k, "step", lambda m, k=k: self._offer(k, self.inputs.record(k, m))
            )
            self.step_subs.append((obs, rec))
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", qos("diagnostics"))
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, qos("diagnostics"))
        self._updating = False
        self._beat = Heartbeat(UPDATING_HEARTBEAT, self._publish_updating)  # through each update
        if cfg.ros.diagnostics_period > 0:
            self.create_timer(cfg.ros.diagnostics_period, self._publish_diagnostics)
            if hasattr(self.learner, "on_updating"):  # the replay node waits out an update it is told of
                self.learner.on_updating = self._say_updating
        if cfg.ros.update_timeout > 0 or cfg.ros.unheard_timeout > 0:  # lost sources, silence (BatchSession.tick)
            self.create_timer(min(1.0, (cfg.ros.update_timeout or 4.0) / 4), self._tick)
        self._flush = self.create_timer(max(cfg.ros.batch_wait, 1e-4), lambda: self.session.flush(time.monotonic()))
        self._flush.cancel()
        self.get_logger().info(
            f"{cfg.algo} on {cfg.env_id}: {self.n} slots, {cfg.total_frames} frames (at {self.learner.frames}), "
            f"model {type(self.learner.model).__name__}, run_dir {cfg.run_dir}"
        )

    @property
    def finished(self) -> bool:
        return self.learner.done

    @property
    def exit_code(self) -> int:
        return self.run.exit_code  # 0 only when the run is over (or serves only): LearnerRun.exit_code

    # -- the session's port ---------------------------------------------------------------------
    def publish_action(self, slot: int, action: ActionMsg, resend: bool = False) -> None:
        if not resend:
            self.encoded[slot] = rc.encode_action(action, raw=True)
        self.action_pub[slot].publish(self.encoded[slot])

    def arm_flush(self) -> None:
        self._flush.reset()

    def cancel_flush(self) -> None:
        self._flush.cancel()

    # -- callbacks ------------------------------------------------------------------------------
    def _offer(self, k: int, step) -> None:
        if step is not None:
            self.session.offer(k, step, time.monotonic())

    def _tick(self) -> None:
        now = time.monotonic()
        self.session.tick(now)
        unheard = self.session.unheard_news(now)
        if unheard:
            self.get_logger().warning(
                f"the update waits for slots {unheard}: nothing heard from them since the start "
                f"(is their sim_node running, with the same slot_prefix and ROS_DOMAIN_ID?); they are "
                f"left out {self.cfg.ros.unheard_timeout:g} s after the start (ros.unheard_timeout)"
            )
        silent = self.session.silent_news(now, self.cfg.ros.unheard_timeout)
        if silent is not None:
            self.get_logger().warning(f"no step from any slot for {silent:.0f} s; {self._matched()}")

    def _matched(self) -> str:
        """Which of the slots' endpoints DDS has matched (:func:`silence_diagnosis` words it)."""
        heard = sum(obs.get_publisher_count() > 0 and rec.get_publisher_count() > 0 for obs, rec in self.step_subs)
        answered = sum(pub.get_subscription_count() > 0 for pub in self.action_pub.values())
        replay = "replay_node" in {name for name, _ in self.get_node_names_and_namespaces()}
        return silence_diagnosis(heard, answered, self.n, replay)

    def _on_diagnostics(self, msg) -> None:
        """The replay node's status (rho, phi, |D_R|, |D_V|, success rate), for the run logger."""
        self.run.on_status(((st.name, [(kv.key, kv.value) for kv in st.values]) for st in msg.status), self._slots_in)

    # -- reporting ------------------------------------------------------------------------------
    def stats(self) -> dict:
        d = dict(self.learner.stats())
        d.update(self.session.stats(time.monotonic()))
        d.update({f"dropped/{k}": v for k, v in self.reject.counts.items()})
        d.update({f"dropped/learner_{k}": v for k, v in self.learner.rejected.items()})
        d["dropped/unpaired"] = self.inputs.pairer.dropped
        waits = getattr(self.learner, "update_waits_for", dict)()
        d["update_waits_for"] = " ".join(f"{k}:{n}" for k, n in waits.items())  # slot:rows, while others are held
        d["done"] = self.learner.done
        d["updating"] = int(self._updating)  # 1 as an update starts (then the heartbeat's statuses say it)
        d["slots_in"] = self._slots_in
        return d

    def _say_updating(self, busy: bool) -> None:
        """Before and after each update, and every second through it from the heartbeat's thread:
        this thread answers no slot meanwhile, for maybe longer than ``ros.slot_timeout``
        (ReplaySession.learner_updating)."""
        self._updating = busy
        if not busy:
            self._beat.stop()
        self._publish_diagnostics()
        if busy:
            self._beat.start()

    def _publish_updating(self) -> None:
        """The heartbeat's status, from its thread: only what the update does not change."""
        if rclpy.ok(context=self.context):
            values = {"updating": 1, "slots_in": self._slots_in}
            self.diag_pub.publish(diagnostic_array(self, f"ppod/{self.get_name()}", "updating", values))

    def _publish_diagnostics(self, final: bool = False) -> None:
        if rclpy.ok(context=self.context):
            s = self.stats()
            text = f"{s['frames']} frames, {s['fps']:.0f} fps" + (", done" if final else "")
            self.diag_pub.publish(diagnostic_array(self, f"ppod/{self.get_name()}", text, s))

    def close(self) -> None:
        self._beat.stop()  # stopped in an update: its heartbeat must not outlive it
        try:
            if self.run.finish(self.session.steps_in, self.session.elapsed(time.monotonic())) is not None:
                self._publish_diagnostics(final=True)
        except Exception as exc:  # noqa: BLE001 - shutting down: report, keep going
            shutdown_logger(self).error(f"final checkpoint failed: {exc!r}")


def main(args: list[str] | None = None) -> int:
    return spin_node(LearnerNode, args, "learner_node")


if __name__ == "__main__":
    sys.exit(main())
