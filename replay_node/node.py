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
from std_srvs.srv import Trigger

from ppod_ros.algo.replay import BackgroundSaver
from ppod_ros.core.protocol import StepMsg
from ppod_ros.core.sessions.pairing import StepPairer
from ppod_ros.core.sessions.replay_slots import ReplaySession
from ppod_ros.experiment import build
from ppod_ros.ros import codecs as rc
from ppod_ros.ros.params import declare_config
from ppod_ros.ros.runtime import LogOnce, diagnostic_array, shutdown_logger, spin_node
from ppod_ros.ros.topics import qos, slot_topic, training_publisher, training_subscription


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
        self.reject = LogOnce(self.get_logger())
        self.pairer = StepPairer()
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
        self.futures: dict[int, object] = {}
        self.encoded: dict[int, tuple] = {}  # slot -> (key, obs bytes, step bytes) last served
        self.saver = BackgroundSaver(self.store, exp.store_dir, on_error=self.get_logger().error)
        p, kind = ros.slot_prefix, self.codec.kind
        self.obs_pub = {k: training_publisher(self, self.codec.msg_type, p, k, kind) for k in range(self.n)}
        self.step_pub = {k: training_publisher(self, Float64MultiArray, p, k, "step") for k in range(self.n)}
        self.reset_cli = {k: self.create_client(Trigger, slot_topic(p, k, "reset")) for k in range(self.n)}
        self.action_sub = {}
        for k in range(self.n):
            training_subscription(self, self.codec.msg_type, p, k, kind, lambda m, k=k: self._on_obs(k, m))
            training_subscription(self, Float64MultiArray, p, k, "step", lambda m, k=k: self._on_step(k, m))
            self.action_sub[k] = training_subscription(
                self, Float64MultiArray, p, k, "action", lambda m, k=k: self._on_action(k, m)
            )
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", qos("diagnostics"))
        if ros.diagnostics_period > 0:
            self.create_timer(ros.diagnostics_period, self._publish_diagnostics)
        self.create_timer(0.1, self._tick)
        s = self.store.stats()
        self.get_logger().info(
            f"{self.n} slots, {len(self.store.demos())} demonstrations, rho {s['rho']:.3f} "
            f"phi {s['phi']:.3f}, |D_R| {s['dr_size']} |D_V| {s['dv_size']}; "
            f"store in {exp.store_dir}"
        )

    # -- the session's port ---------------------------------------------------------------------
    def publish_step(self, slot: int, step: StepMsg) -> None:
        enc = self.encoded.get(slot)
        if enc is None or enc[0] != step.key:  # a re-send publishes the bytes it kept
            enc = (
                step.key,
                self.codec.encode(step.episode, step.t, step.obs, raw=True),
                rc.encode_step(step, raw=True),
            )
            self.encoded[slot] = enc
        self.obs_pub[slot].publish(enc[1])
        self.step_pub[slot].publish(enc[2])

    def request_reset(self, slot: int) -> bool:
        cli = self.reset_cli[slot]
        if not cli.service_is_ready():
            return False
        fut = self.futures[slot] = cli.call_async(Trigger.Request())
        fut.add_done_callback(lambda f, k=slot: self._on_reset_done(k, f))
        return True

    def cancel_reset(self, slot: int) -> None:
        fut = self.futures.pop(slot, None)
        if fut is not None:
            self.reset_cli[slot].remove_pending_request(fut)

    def clear_pending(self, slot: int) -> None:
        self.pairer.clear(slot)

    def log(self, level: str, text: str) -> None:
        getattr(self.get_logger(), level)(text)

    # -- callbacks ------------------------------------------------------------------------------
    def _on_reset_done(self, k: int, fut) -> None:
        if self.futures.get(k) is not fut:
            return  # the answer of a request cancelled meanwhile
        del self.futures[k]
        try:
            r = fut.result()
            self.session.on_reset_answer(k, r.success, r.message, time.monotonic())
        except Exception as exc:  # noqa: BLE001 - a failed call is retried like a refused one
            self.session.on_reset_answer(k, False, f"reset failed: {exc!r}", time.monotonic())

    def _decoded(self, k: int, msg, decode, what: str):
        key = rc.peek_key(msg, image=what == "image")
        if key is not None and self.session.is_own(k, int(key[0])):
            return None  # a replayed step of ours coming back
        try:
            return decode(msg)
        except rc.MessageError as exc:
            self.reject(exc.kind, f"slot {k} {what}: {exc.detail}")
            return None

    def _on_obs(self, k: int, msg) -> None:
        d = self._decoded(k, msg, self.codec.decode, self.codec.kind)
        step = None if d is None else self.pairer.add_obs(k, *d)
        if step is not None:
            self.session.on_step(k, step, time.monotonic())

    def _on_step(self, k: int, msg) -> None:
        rec = self._decoded(k, msg, lambda m: rc.decode_step(m, self.action_spec), "step")
        step = None if rec is None else self.pairer.add_record(k, rec)
        if step is not None:
            self.session.on_step(k, step, time.monotonic())

    def _on_action(self, k: int, msg) -> None:
        try:
            a = rc.decode_action(msg, self.action_spec)
        except rc.MessageError as exc:
            self.session.learner_present()
            self.reject(exc.kind, f"slot {k} action: {exc.detail}")
            return
        self.session.on_action(k, a, time.monotonic())

    def _tick(self) -> None:
        now = time.monotonic()
        if not self.session.learner_seen:  # start no episode before the learner's publishers are there
            self.session.learner_present(all(s.get_publisher_count() > 0 for s in self.action_sub.values()))
        self.session.tick(now)
        if self.session.save_due(now):
            self.save(background=True)

    def save(self, background: bool = False) -> None:
        self.session.mark_saved(time.monotonic())
        self.saver.save(background)

    # -- reporting ------------------------------------------------------------------------------
    def stats(self) -> dict:
        d = dict(self.coord.stats())
        for k, c in enumerate(self.coord.source_counts):
            d.update({f"slot{k}/{kind}": c.get(kind, 0) for kind in ("live", "dr", "dv")})
        d.update(self.session.stats())
        d.update({f"dropped/{k}": v for k, v in self.reject.counts.items()})
        return d

    def _publish_diagnostics(self) -> None:
        s = self.stats()
        text = (
            f"rho {s['rho']:.3f} phi {s['phi']:.3f} |D_R| {s['dr_size']} |D_V| {s['dv_size']} "
            f"success {s['success_rate']:.2f}"
        )
        self.diag_pub.publish(diagnostic_array(self, f"ppod/{self.get_name()}", text, s))

    def close(self) -> None:
        self.save()
        s = self.store.stats()
        shutdown_logger(self).info(
            f"replay store saved to {self.exp.store_dir} (|D_R| {s['dr_size']}, "
            f"|D_V| {s['dv_size']}, {self.coord.live_episodes} live episodes)"
        )


def main(args: list[str] | None = None) -> int:
    return spin_node(ReplayNode, args, "replay_node")


if __name__ == "__main__":
    sys.exit(main())
