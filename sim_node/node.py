"""The simulator node: K env slots, each in its own namespace ``<slot_prefix><k>``.

Lockstep mode (default): a slot steps only on the ``action`` for the step it last published; the
learner's action for a step of another source (a replay served by replay_node on the same topics)
is ignored. Episodes start only through the slot's ``reset`` service (std_srvs/Trigger, response
``message`` = the episode uid); there is no auto-reset. An unanswered step is re-published after
``ros.resend_timeout`` seconds (lost messages, late subscribers; the resends are also the slot's
heartbeat for replay_node); receivers drop duplicates by their key.

Realtime mode (tele-op): every active slot steps at ``ros.rate_hz`` on the latest
``geometry_msgs/Twist`` on ``cmd_vel``, mapped to the discrete action set by
``ppod_ros.envs.teleop.twist_to_action`` (no command, or one older than ``ros.cmd_vel_timeout``:
the "none" action); the executed action is published with behaviour log-prob 0.

Malformed input (an action of the wrong size, NaN, out of range, or for a step that is not
pending) is logged once per kind and dropped; the node keeps running.
"""

from __future__ import annotations

import time

import numpy as np
from rclpy.node import Node

from ppod_ros.ros import codecs as rc
from ppod_ros.core.protocol import ActionMsg
from ppod_ros.ros.environment import LogOnce, declare_config, diagnostic_status, make_env
from ppod_ros.algo.sources import InvalidAction, LiveSlot, StepError
from ppod_ros.ros.topics import qos, quiet_events, slot_topic


class _Slot:
    def __init__(self, index: int, live: LiveSlot):
        self.index = index
        self.live = live
        self.awaiting: tuple[int, int] | None = None  # key published, its answer not yet seen
        self.last_pub: tuple | None = None  # (obs_msg, step_msg)
        self.last_pub_time = 0.0
        self.twist = (0.0, 0.0)
        self.twist_time = -1e9
        self.steps = 0
        self.episodes = 0
        self.resends = 0


class SimNode(Node):
    def __init__(self, node_name: str = "sim_node", **kwargs):
        super().__init__(node_name, automatically_declare_parameters_from_overrides=True, **kwargs)
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import Float64MultiArray
        from std_srvs.srv import Trigger

        self.cfg = cfg = declare_config(self)
        ros = cfg["ros"]
        self.mode = ros["mode"]
        if self.mode not in ("lockstep", "realtime"):
            raise ValueError(f"ros.mode must be 'lockstep' or 'realtime', got '{self.mode}'")
        first = int(ros["first_slot"])
        num = int(ros["num_slots"])
        if num < 0:
            num = int(cfg["num_envs"]) - first
        if first < 0 or num < 1:
            raise ValueError(f"no slots to host: ros.first_slot={first}, ros.num_slots={num}, "
                             f"num_envs={cfg['num_envs']}")
        self.prefix = ros["slot_prefix"]
        self.resend_timeout = float(ros["resend_timeout"])
        self.reject = LogOnce(self.get_logger())
        self.exit_code = 0

        seed = int(cfg["seed"])
        self.slots: dict[int, _Slot] = {}
        envs = []
        for k in range(first, first + num):
            env = make_env(cfg)
            envs.append(env)
            # Same seeding as the in-process trainer: slot k gets seed * 1000 + k.
            self.slots[k] = _Slot(k, LiveSlot(env, seed=seed * 1000 + k))
        self.codec = rc.ObsCodec.from_space(envs[0].observation_space)
        self.action_spec = rc.ActionSpec.from_space(envs[0].action_space)
        if self.mode == "realtime" and not (self.action_spec.discrete and self.action_spec.n == 9):
            raise ValueError(f"ros.mode realtime maps cmd_vel to the 9 discrete arena actions; "
                             f"{cfg['env_id']} has {envs[0].action_space}")

        train_qos = qos("training")
        self.obs_pub, self.step_pub, self.preview_pub = {}, {}, {}
        self._subs, self._srvs = [], []
        for k in self.slots:
            self.obs_pub[k] = self.create_publisher(
                self.codec.msg_type, slot_topic(self.prefix, k, self.codec.kind), train_qos,
                event_callbacks=quiet_events("pub"))
            self.step_pub[k] = self.create_publisher(
                Float64MultiArray, slot_topic(self.prefix, k, "step"), train_qos,
                event_callbacks=quiet_events("pub"))
            self._srvs.append(self.create_service(
                Trigger, slot_topic(self.prefix, k, "reset"),
                lambda req, resp, k=k: self._on_reset(k, req, resp)))
            if self.mode == "lockstep":
                self._subs.append(self.create_subscription(
                    Float64MultiArray, slot_topic(self.prefix, k, "action"),
                    lambda msg, k=k: self._on_action(k, msg), train_qos,
                    event_callbacks=quiet_events("sub"), raw=True))
            else:
                from geometry_msgs.msg import Twist

                self._subs.append(self.create_subscription(
                    Twist, slot_topic(self.prefix, k, "cmd_vel"),
                    lambda msg, k=k: self._on_cmd_vel(k, msg), qos("teleop")))
            if float(ros["preview_hz"]) > 0 and self.codec.kind == "image":
                from sensor_msgs.msg import Image

                self.preview_pub[k] = self.create_publisher(
                    Image, slot_topic(self.prefix, k, "preview"), qos("preview"))

        if self.mode == "realtime":
            from ppod_ros.envs.teleop import twist_to_action

            self._twist_to_action = twist_to_action
            self.cmd_vel_timeout = float(ros["cmd_vel_timeout"])
            rate = float(ros["rate_hz"])
            if rate <= 0:
                raise ValueError(f"ros.rate_hz must be > 0 in realtime mode, got {rate}")
            self.create_timer(1.0 / rate, self._realtime_tick)
        if self.resend_timeout > 0:
            self.create_timer(max(self.resend_timeout / 4.0, 0.05), self._resend_tick)
        if float(ros["preview_hz"]) > 0 and self.preview_pub:
            self.create_timer(1.0 / float(ros["preview_hz"]), self._preview_tick)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", qos("diagnostics"))
        if float(ros["diagnostics_period"]) > 0:
            self.create_timer(float(ros["diagnostics_period"]), self._publish_diagnostics)
        self._t0 = time.monotonic()
        self.get_logger().info(
            f"{cfg['env_id']}: slots {first}..{first + num - 1} in namespaces "
            f"{self.get_namespace().rstrip('/')}/{self.prefix}<k>, mode {self.mode}, "
            f"{self.codec.kind} observations {self.codec.shape}")

    # -- publishing ------------------------------------------------------------------------
    def _publish(self, s: _Slot, step) -> None:
        obs_msg = self.codec.encode(step.episode, step.t, step.obs, raw=True)
        step_msg = rc.encode_step(step, raw=True)
        # observation first: a receiver that pairs by key gets the record as the second half
        self.obs_pub[s.index].publish(obs_msg)
        self.step_pub[s.index].publish(step_msg)
        s.last_pub = (obs_msg, step_msg)
        s.last_pub_time = time.monotonic()
        s.awaiting = step.key

    # -- lockstep ---------------------------------------------------------------------------
    def _on_action(self, k: int, msg) -> None:
        s = self.slots[k]
        try:
            a = rc.decode_action(msg, self.action_spec)
        except rc.MessageError as exc:
            self.reject(exc.kind, f"slot {k}: {exc.detail}")
            return
        key = s.live.pending_key
        if key is None or a.episode != key[0]:
            return  # an answer for another source's episode (a replay): not ours
        if s.awaiting == a.key:
            s.awaiting = None
        if s.live.done:
            if a.t > key[1]:
                self.reject("not_pending", f"slot {k}: action for {a.key}, the episode ended at t = {key[1]}")
            return  # the answer to the final step (its value is for the record), or a duplicate
        if a.t < key[1]:
            return  # a duplicate answer to a step already executed
        if a.t > key[1]:
            self.reject("not_pending", f"slot {k}: action for {a.key} but the pending step is {key}")
            return
        try:
            step = s.live.step(a)
        except (StepError, InvalidAction) as exc:
            self.reject("invalid_action", f"slot {k}: {exc}")
            return
        except Exception as exc:  # noqa: BLE001 - a broken env must not take the node down
            self.reject("env_error", f"slot {k}: env.step raised {exc!r}; the episode is abandoned")
            s.live.done = True
            s.awaiting = None
            return
        s.steps += 1
        self._publish(s, step)

    def _on_reset(self, k: int, request, response):
        s = self.slots[k]
        if not s.live.done and s.live.pending_key is not None:
            self.get_logger().info(f"slot {k}: reset during episode {s.live.pending_key[0]} "
                                   f"(t = {s.live.pending_key[1]}): that episode is dropped")
        try:
            step = s.live.start()
        except Exception as exc:  # noqa: BLE001
            response.success = False
            response.message = f"env.reset failed: {exc!r}"
            self.get_logger().error(f"slot {k}: {response.message}")
            return response
        s.episodes += 1
        s.twist_time = -1e9
        self._publish(s, step)
        response.success = True
        response.message = str(step.episode)
        return response

    def _resend_tick(self) -> None:
        now = time.monotonic()
        for s in self.slots.values():
            if s.awaiting is not None and s.last_pub is not None and now - s.last_pub_time > self.resend_timeout:
                obs_msg, step_msg = s.last_pub
                self.obs_pub[s.index].publish(obs_msg)
                self.step_pub[s.index].publish(step_msg)
                s.last_pub_time = now
                s.resends += 1

    # -- realtime (tele-op) -----------------------------------------------------------------
    def _on_cmd_vel(self, k: int, msg) -> None:
        vals = (msg.linear.x, msg.angular.z)
        if not all(np.isfinite(vals)):
            self.reject("nan", f"slot {k}: cmd_vel {vals} is not finite")
            return
        s = self.slots[k]
        s.twist = (float(vals[0]), float(vals[1]))
        s.twist_time = time.monotonic()

    def _realtime_tick(self) -> None:
        now = time.monotonic()
        for s in self.slots.values():
            key = s.live.pending_key
            if key is None or s.live.done:
                continue
            lin, ang = s.twist if now - s.twist_time <= self.cmd_vel_timeout else (0.0, 0.0)
            action = np.asarray([self._twist_to_action(lin, ang)], dtype=np.float64)
            try:
                step = s.live.step(ActionMsg(key[0], key[1], action, 0.0, float("nan")))
            except Exception as exc:  # noqa: BLE001
                self.reject("env_error", f"slot {s.index}: env.step raised {exc!r}; the episode is abandoned")
                s.live.done = True
                continue
            s.steps += 1
            self._publish(s, step)
            s.awaiting = None  # nobody answers in real time

    def _preview_tick(self) -> None:
        for k, pub in self.preview_pub.items():
            s = self.slots[k]
            if s.last_pub is not None and pub.get_subscription_count() > 0:
                pub.publish(s.last_pub[0])

    # -- reporting --------------------------------------------------------------------------
    def stats(self) -> dict:
        steps = sum(s.steps for s in self.slots.values())
        d = {
            "slots": ",".join(str(k) for k in self.slots),
            "steps": steps,
            "episodes": sum(s.episodes for s in self.slots.values()),
            "resends": sum(s.resends for s in self.slots.values()),
            "steps_per_s": steps / max(time.monotonic() - self._t0, 1e-9),
        }
        d.update({f"dropped/{k}": v for k, v in self.reject.counts.items()})
        return d

    def _publish_diagnostics(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        s = self.stats()
        arr.status = [diagnostic_status(f"ppod/{self.get_name()}", f"{s['steps']} steps, mode {self.mode}", s)]
        self.diag_pub.publish(arr)

    # -- life cycle -------------------------------------------------------------------------
    def run(self, executor) -> None:
        import rclpy

        # spin_once() without a timeout: the executor then keeps its generator of ready callbacks
        # between calls (a changing timeout argument rebuilds the wait set on every call).
        while rclpy.ok(context=self.context):
            executor.spin_once()

    def close(self) -> None:
        for s in self.slots.values():
            try:
                s.live.env.close()
            except Exception:  # noqa: BLE001
                pass
