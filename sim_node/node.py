"""The simulator node: K env slots, each in its own namespace ``<slot_prefix><k>``.

Lockstep (default): a slot steps only on the ``action`` for the step it last published; episodes
start only through the slot's ``reset`` service (std_srvs/Trigger, ``message`` = the episode uid).
Realtime (tele-op): every slot steps at ``ros.rate_hz`` on the latest ``geometry_msgs/Twist`` on
``cmd_vel``. The decisions live in :class:`ppod_ros.core.sessions.sim_slots.SimSession`; this node
only decodes, calls the session and publishes. See docs/ros.md.
"""

from __future__ import annotations

import os
import socket
import sys
import time
import uuid

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Twist
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from ppod_ros.algo.sources import LiveSlot, live_seeds
from ppod_ros.core.config import ConfigError
from ppod_ros.core.protocol import StepMsg
from ppod_ros.core.sessions.peers import format_slots, slots_scope
from ppod_ros.core.sessions.sim_slots import SimSession
from ppod_ros.envs.teleop import twist_to_action
from ppod_ros.experiment import build
from ppod_ros.ros import codecs as rc
from ppod_ros.ros.params import declare_config
from ppod_ros.ros.runtime import LogOnce, diagnostic_array, shutdown_logger, spin_node
from ppod_ros.ros.topics import StepPublishers, qos, slot_topic, training_subscription


class SimNode(Node):
    def __init__(self, args: list[str] | None = None):
        super().__init__("sim_node")
        self.cfg = cfg = declare_config(self, args)
        ros = cfg.ros
        first, num = ros.first_slot, ros.num_slots if ros.num_slots >= 0 else cfg.num_envs - ros.first_slot
        if first < 0 or num < 1:
            raise ConfigError(f"no slots to host: ros.first_slot={first}, ros.num_slots={num}, num_envs={cfg.num_envs}")
        exp = build(cfg, shares_machine=True, log=self.get_logger().info)
        self.codec = rc.ObsCodec.from_space(exp.obs_space)
        self.action_spec = rc.ActionSpec.from_space(exp.action_space)
        realtime = ros.mode == "realtime"
        if realtime and not (self.action_spec.discrete and self.action_spec.n == 9):
            raise ConfigError(
                f"ros.mode realtime maps cmd_vel to the 9 discrete arena actions; {cfg.env_id} has {exp.action_space}"
            )
        seeds = live_seeds(cfg, range(first, first + num), ros.sitting, ros.restarts)
        lives = {k: LiveSlot(exp.env(), seed=s) for k, s in seeds.items()}
        self.session = SimSession(
            lives,
            self,
            resend_timeout=ros.resend_timeout,
            cmd_vel_timeout=ros.cmd_vel_timeout,
            twist_to_action=twist_to_action,
        )
        self.reject = LogOnce(self.get_logger())
        p, kind = ros.slot_prefix, self.codec.kind
        self.out = StepPublishers(self, self.codec, p, lives)
        self.preview_pub = {}
        for k in lives:
            self.create_service(Trigger, slot_topic(p, k, "reset"), lambda req, resp, k=k: self._on_reset(k, resp))
            if realtime:
                self.create_subscription(
                    Twist, slot_topic(p, k, "cmd_vel"), lambda m, k=k: self._on_twist(k, m), qos("teleop")
                )
            else:
                training_subscription(self, Float64MultiArray, p, k, "action", lambda m, k=k: self._on_action(k, m))
            if ros.preview_hz > 0 and kind == "image":
                self.preview_pub[k] = self.create_publisher(Image, slot_topic(p, k, "preview"), qos("preview"))
        if realtime:
            if ros.rate_hz <= 0:
                raise ConfigError(f"ros.rate_hz must be > 0 in realtime mode, got {ros.rate_hz}")
            self.create_timer(1.0 / ros.rate_hz, lambda: self.session.realtime_tick(time.monotonic()))
        if ros.resend_timeout > 0:
            self.create_timer(max(ros.resend_timeout / 4.0, 0.05), self._resend_tick)
        if self.preview_pub:
            self.create_timer(1.0 / ros.preview_hz, self._preview_tick)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", qos("diagnostics"))
        if ros.diagnostics_period > 0:
            self.create_timer(ros.diagnostics_period, self._publish_diagnostics)
        self._t0 = time.monotonic()
        # who serves which slots, unique across the machines of a run (replay_node's SlotCoverage)
        self._announce = {
            "slots": format_slots(lives),
            "slots_in": slots_scope(self.get_namespace(), p),  # stacks in other namespaces are not ours
            "instance": f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}",  # a pid may repeat
        }
        self.get_logger().info(
            f"{cfg.env_id}: slots {first}..{first + num - 1} in namespaces {slots_scope(self.get_namespace(), p)}<k>, "
            f"mode {ros.mode}, {self.codec.kind} observations {self.codec.shape}"
        )

    # -- the session's port -------------------------------------------------------------------
    def publish(self, slot: int, step: StepMsg) -> None:
        self.out.publish(slot, step)

    # -- callbacks ----------------------------------------------------------------------------
    def _on_action(self, k: int, msg) -> None:
        try:
            a = rc.decode_action(msg, self.action_spec)
        except rc.MessageError as exc:
            self.reject(exc.kind, f"slot {k}: {exc.detail}")
            return
        self.session.on_action(k, a, time.monotonic())

    def _on_twist(self, k: int, msg: Twist) -> None:
        self.session.on_twist(k, msg.linear.x, msg.angular.z, time.monotonic())

    def _on_reset(self, k: int, response):
        live = self.session.slots[k].live
        if not live.done and live.pending_key is not None:
            self.get_logger().info(
                f"slot {k}: reset during episode {live.pending_key[0]} "
                f"(t = {live.pending_key[1]}): that episode is dropped"
            )
        response.success, response.message = self.session.on_reset(k, time.monotonic())
        if not response.success:
            self.get_logger().error(f"slot {k}: {response.message}")
        return response

    def _resend_tick(self) -> None:
        for k in self.session.resend_due(time.monotonic()):
            self.out.republish(k)

    def _preview_tick(self) -> None:
        for k, pub in self.preview_pub.items():
            obs_msg = self.out.last_obs(k)
            if obs_msg is not None and pub.get_subscription_count() > 0:
                pub.publish(obs_msg)

    def _publish_diagnostics(self) -> None:
        s = self.session.stats(time.monotonic() - self._t0)
        s.update({f"dropped/{k}": v for k, v in self.reject.counts.items()})
        s.update(self._announce)
        self.diag_pub.publish(
            diagnostic_array(self, f"ppod/{self.get_name()}", f"{s['steps']} steps, mode {self.cfg.ros.mode}", s)
        )

    def close(self) -> None:
        s = self.session.stats(time.monotonic() - self._t0)
        shutdown_logger(self).info(
            f"slots {self._announce['slots']}: {s['episodes']} episodes, {s['steps']} steps served"
        )
        self.session.close()


def main(args: list[str] | None = None) -> int:
    return spin_node(SimNode, args, "sim_node")


if __name__ == "__main__":
    sys.exit(main())
