"""The replay node: the central D_R / D_V and the episode schedule (one copy, persisted).

For every slot and every new episode the coordinator picks the source. A live episode is started
through the simulator's ``<slot>/reset`` service and recorded from the slot's topics; a replayed one
is served by this node itself on the **same topics with the same types** as the simulator, one
recorded step per learner action, with the recorded action and behaviour log-prob 0. The slot state
machine (resets, stashes, liveness, re-sends, save triggers) is
:class:`ppod_ros.core.sessions.replay_slots.ReplaySession`; this node decodes, calls it, publishes.
The store is saved to ``run_dir/replay`` in the background from a snapshot, and at shutdown.
"""

from __future__ import annotations

import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from ppod_ros.algo.replay import BackgroundSaver
from ppod_ros.core.protocol import StepMsg
from ppod_ros.core.sessions.peers import PeerWatch, SlotCoverage, learner_updating, slots_scope
from ppod_ros.core.sessions.replay_slots import ReplaySession
from ppod_ros.experiment import build
from ppod_ros.ros import codecs as rc
from ppod_ros.ros.params import declare_config
from ppod_ros.ros.runtime import LogOnce, ResetClients, diagnostic_array, shutdown_logger, spin_node
from ppod_ros.ros.topics import StepPublishers, qos, slot_topic, training_subscription

PEER_POLL_PERIOD = 0.5  # s between two looks at who publishes each slot's steps (a restarted sim)
COVERAGE_GRACE = 10.0  # s after the start before a slot no sim_node announces is reported
RECORDER_MAX_PENDING = 64  # unpaired halves kept per slot: the recorder may lag behind the lockstep loop


class ReplayNode(Node):
    def __init__(self, args: list[str] | None = None):
        super().__init__("replay_node")
        self.cfg = cfg = declare_config(self, args)
        self.exp = exp = build(cfg, shares_machine=True, log=self.get_logger().info)
        self.n, ros = cfg.num_envs, cfg.ros
        self.codec = rc.ObsCodec.from_space(exp.obs_space)
        self.action_spec = rc.ActionSpec.from_space(exp.action_space)
        self.store = exp.store(resume=ros.resume)
        self.coord = exp.coordinator(self.store, self.n)
        self.coord.on_success = lambda ep: self.save()  # a success is on disk (fsync'd) before the next decision
        self.reject = LogOnce(self.get_logger())
        self.inputs = rc.StepDecoder(
            self.codec,
            self.action_spec,
            self.reject,
            skip=lambda k, uid: self.session.is_own(k, uid),
            max_pending=RECORDER_MAX_PENDING,
        )
        self.session = ReplaySession(
            self.n,
            self.coord,
            self,
            lost_timeout=ros.lost_timeout,
            slot_timeout=ros.slot_timeout,
            resend_timeout=ros.resend_timeout,
            save_every_episodes=cfg.replay.save_every_episodes,
            save_every_s=ros.save_every_s,
            now=time.monotonic(),
        )
        self.saver = BackgroundSaver(self.store, exp.store_dir, on_error=self.get_logger().error)
        p, slots = ros.slot_prefix, range(self.n)
        self.out = StepPublishers(self, self.codec, p, slots)
        self.resets = ResetClients(
            self, p, slots, lambda k, ok, text: self.session.on_reset_answer(k, ok, text, time.monotonic())
        )
        self.action_sub = {}
        for k in slots:
            training_subscription(
                self, self.codec.msg_type, p, k, self.codec.kind, lambda m, k=k: self._on_step(k, self.inputs.obs(k, m))
            )
            training_subscription(
                self, Float64MultiArray, p, k, "step", lambda m, k=k: self._on_step(k, self.inputs.record(k, m))
            )
            self.action_sub[k] = training_subscription(
                self, Float64MultiArray, p, k, "action", lambda m, k=k: self._on_action(k, m)
            )
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", qos("diagnostics"))
        self.coverage: SlotCoverage | None = None
        self._slots_in = slots_scope(self.get_namespace(), ros.slot_prefix)
        if ros.diagnostics_period > 0:
            self.create_timer(ros.diagnostics_period, self._publish_diagnostics)
            # every sim_node announces its slots on /diagnostics with each message
            stale = 3.0 * ros.diagnostics_period + 0.5
            self.coverage = SlotCoverage(self.n, stale, max(COVERAGE_GRACE, stale), time.monotonic())
            self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, qos("diagnostics"))
        self.peers, self._step_topics, self._peers_at = PeerWatch(), [slot_topic(p, k, "step") for k in slots], 0.0
        self.create_timer(0.1, self._tick)
        s = self.store.stats()
        self.get_logger().info(
            f"{self.n} slots, {len(self.store.demos())} demonstrations, rho {s['rho']:.3f} "
            f"phi {s['phi']:.3f}, |D_R| {s['dr_size']} |D_V| {s['dv_size']}; "
            f"store in {exp.store_dir}"
        )

    # -- the session's port ---------------------------------------------------------------------
    def publish_step(self, slot: int, step: StepMsg) -> None:
        self.out.publish(slot, step)

    def request_reset(self, slot: int) -> bool:
        return self.resets.request(slot)

    def cancel_reset(self, slot: int) -> None:
        self.resets.cancel(slot)

    def clear_pending(self, slot: int) -> None:
        self.inputs.pairer.clear(slot)

    def log(self, level: str, text: str) -> None:
        # one call site per severity: rclpy keys a logger's calls by caller and refuses a second
        # severity from the same line ("Logger severity cannot be changed between calls")
        logger = self.get_logger()
        if level == "error":
            logger.error(text)
        elif level == "warning":
            logger.warning(text)
        else:
            logger.info(text)

    # -- callbacks ------------------------------------------------------------------------------
    def _on_step(self, k: int, step) -> None:
        if step is not None:
            self.session.on_step(k, step, time.monotonic())

    def _on_action(self, k: int, msg) -> None:
        a = self.inputs.action(k, msg)
        if a is None:
            self.session.learner_present()  # malformed, but the learner is there
            return
        self.session.on_action(k, a, time.monotonic())

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        now = time.monotonic()
        for st in msg.status:
            values = {kv.key: kv.value for kv in st.values}
            self.coverage.announce_status(st.name, values, self._slots_in, now)
            updating = learner_updating(values, self._slots_in)  # our learner, in a PPO update or not
            if updating is not None:
                self.session.learner_updating(updating, now)

    def _tick(self) -> None:
        now = time.monotonic()
        if not self.session.learner_seen:  # start no episode before the learner's publishers are there
            self.session.learner_present(all(s.get_publisher_count() > 0 for s in self.action_sub.values()))
        if now - self._peers_at >= PEER_POLL_PERIOD:
            self._peers_at = now
            self._watch_sources(now)
            if self.coverage is not None:
                for level, text in self.coverage.changes(now):
                    self.log(level, text)
        self.session.tick(now)
        if self.session.save_due(now):
            self.save(background=True)

    def _watch_sources(self, now: float) -> None:
        """A new publisher on a slot's step topic is a restarted (or new) simulator: see PeerWatch."""
        me = (self.get_name(), self.get_namespace())
        for k, topic in enumerate(self._step_topics):
            infos = self.get_publishers_info_by_topic(topic)
            peers = [(tuple(i.endpoint_gid), i.node_name) for i in infos if (i.node_name, i.node_namespace) != me]
            if self.peers.update(k, peers):
                self.session.on_source_restarted(k, now)

    def save(self, background: bool = False, strict: bool = False) -> None:
        """A failed save is logged and the node goes on (``strict``: it raises, at shutdown)."""
        self.session.mark_saved(time.monotonic())
        self.coord.persist()  # the schedule's RNG and the success window go on after a restart
        self.saver.save(background, strict=strict)

    # -- reporting ------------------------------------------------------------------------------
    def stats(self) -> dict:
        d = self.coord.diagnostics()
        d.update(self.session.stats())
        if self.coverage is not None:
            d.update(self.coverage.stats(time.monotonic()))
        d.update({f"dropped/{k}": v for k, v in self.reject.counts.items()})
        d["dropped/unpaired"] = self.inputs.pairer.dropped
        d["slots_in"] = self._slots_in  # which learner these numbers are for (LearnerRun.on_status)
        return d

    def _publish_diagnostics(self) -> None:
        s = self.stats()
        text = (
            f"rho {s['rho']:.3f} phi {s['phi']:.3f} |D_R| {s['dr_size']} |D_V| {s['dv_size']} "
            f"success {s['success_rate']:.2f}"
        )
        self.diag_pub.publish(diagnostic_array(self, f"ppod/{self.get_name()}", text, s))

    def close(self) -> None:
        self.save(strict=True)
        s = self.store.stats()
        shutdown_logger(self).info(
            f"replay store saved to {self.exp.store_dir} (|D_R| {s['dr_size']}, "
            f"|D_V| {s['dv_size']}, {self.coord.live_episodes} live episodes)"
        )


def main(args: list[str] | None = None) -> int:
    return spin_node(ReplayNode, args, "replay_node")


if __name__ == "__main__":
    sys.exit(main())
