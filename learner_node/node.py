"""The learner node: pairs each slot's observation and step record by ``(episode, t)``, answers
them in batches with :meth:`ppod_ros.algo.learner.Learner.act`, publishes the actions, trains.

It subscribes the same per-slot topics whatever the source (live sim or replay): nothing here
knows, or could know, where a step came from.

* Duplicates (a source re-publishes an unanswered step after ``ros.resend_timeout``) are answered
  again with the same action; stale steps are dropped.
* Malformed input (wrong image size or encoding, NaN, an action outside the action space, a step
  that does not follow the slot's pending one) is logged once per kind and dropped.
* ``/diagnostics``: ``ppod/learner_node`` (frames, updates, fps, losses, drops). The replay node's
  status (rho, phi, |D_R|, |D_V|, success rate) is read back from ``/diagnostics`` for TensorBoard.
* Checkpoints ``run_dir/checkpoint.pt`` (same format as ``ppod train``) every
  ``log.checkpoint_every`` updates and at the end; TensorBoard in ``run_dir/tb``; a
  ``run_dir/summary.json`` when the frame budget is reached, then the node exits with code 0.
"""

from __future__ import annotations

import json
import os
import random
import time
from pathlib import Path

import numpy as np
from rclpy.node import Node

from ppod_ros.ros import codecs as rc
from ppod_ros.ros.environment import LogOnce, declare_config, diagnostic_status, env_spaces, shutdown_logger
from ppod_ros.ros.topics import qos, quiet_events, slot_topic


class LearnerNode(Node):
    def __init__(self, node_name: str = "learner_node", **kwargs):
        super().__init__(node_name, automatically_declare_parameters_from_overrides=True, **kwargs)
        import torch
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import Float64MultiArray

        from ppod_ros.algo.learner import Learner

        self.cfg = cfg = declare_config(self)
        ros = cfg["ros"]
        if cfg["algo"] == "bc":
            raise ValueError("algo 'bc' trains offline on the demonstrations: use `ppod train`")
        if cfg["algo"] == "gail":
            # the discriminator and its expert batch are wired in the in-process trainer only
            raise ValueError("algo 'gail' is not available through ROS yet: use `ppod train`")
        threads = int(cfg.get("torch_threads") or 0)
        if threads == 0 and (os.cpu_count() or 1) <= 4:
            # The learner shares a small machine with the sim and replay processes: torch's
            # intra-op threads then spin against them (measured: a 64x64 MLP forward 30x slower).
            threads = 1
        if threads > 0:
            torch.set_num_threads(threads)
        seed = int(cfg["seed"])
        random.seed(seed)
        np.random.seed(seed)
        torch.manual_seed(seed)
        self.n = int(cfg["num_envs"])
        self.prefix = ros["slot_prefix"]
        self.batch_wait = float(ros["batch_wait"])
        self.run_dir = Path(cfg["run_dir"])
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.reject = LogOnce(self.get_logger())
        self.exit_code = 0

        obs_space, action_space = env_spaces(cfg)
        self.codec = rc.ObsCodec.from_space(obs_space)
        self.action_spec = rc.ActionSpec.from_space(action_space)
        self.learner = Learner(cfg, obs_space, action_space, self.n,
                               logger=lambda text: self.get_logger().warning(text))
        self.learner.on_update = self._on_update
        self.history: list[dict] = []
        self.replay_status: dict[str, float] = {}
        if ros["resume"]:
            self._resume()

        self.writer = None
        if cfg["log"]["tensorboard"]:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(self.run_dir / "tb"))

        self.pairer = rc.StepPairer()
        self.ready: dict = {}  # slot -> StepMsg waiting for the next act()
        self.last_in: list = [None] * self.n  # key last handed to the learner, per slot
        self.last_out: list = [None] * self.n  # (key, msg) last published, per slot
        self.outstanding: set[int] = set()  # slots answered with a step still running
        self._done_keys: dict[int, bool] = {}  # slots whose last step ended its episode
        self._t_first: float | None = None  # first step received (throughput clock)
        self.steps_in = 0
        self.duplicates = 0

        train_qos = qos("training")
        self.action_pub = {}
        self._subs = []
        for k in range(self.n):
            self.action_pub[k] = self.create_publisher(
                Float64MultiArray, slot_topic(self.prefix, k, "action"), train_qos,
                event_callbacks=quiet_events("pub"))
            self._subs.append(self.create_subscription(
                self.codec.msg_type, slot_topic(self.prefix, k, self.codec.kind),
                lambda msg, k=k: self._on_obs(k, msg), train_qos, event_callbacks=quiet_events("sub"), raw=True))
            self._subs.append(self.create_subscription(
                Float64MultiArray, slot_topic(self.prefix, k, "step"),
                lambda msg, k=k: self._on_step(k, msg), train_qos, event_callbacks=quiet_events("sub"), raw=True))
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", qos("diagnostics"))
        self._subs.append(self.create_subscription(
            DiagnosticArray, "/diagnostics", self._on_diagnostics, qos("diagnostics")))
        if float(ros["diagnostics_period"]) > 0:
            self.create_timer(float(ros["diagnostics_period"]), self._publish_diagnostics)
        self._flush = self.create_timer(max(self.batch_wait, 1e-4), self._on_flush)
        self._flush.cancel()
        self._t0 = time.monotonic()
        self.get_logger().info(
            f"{cfg['algo']} on {cfg['env_id']}: {self.n} slots, {self.learner.total_frames} frames "
            f"(at {self.learner.frames}), model {type(self.learner.model).__name__}, run_dir {self.run_dir}")

    # -- input ------------------------------------------------------------------------------
    def _on_obs(self, k: int, msg) -> None:
        try:
            uid, t, obs = self.codec.decode(msg)
        except rc.MessageError as exc:
            self.reject(exc.kind, f"slot {k} {self.codec.topic}: {exc.detail}")
            return
        step = self.pairer.add_obs(k, uid, t, obs)
        if step is not None:
            self._offer(k, step)

    def _on_step(self, k: int, msg) -> None:
        try:
            rec = rc.decode_step(msg, self.action_spec)
        except rc.MessageError as exc:
            self.reject(exc.kind, f"slot {k} step: {exc.detail}")
            return
        step = self.pairer.add_record(k, rec)
        if step is not None:
            self._offer(k, step)

    def _offer(self, k: int, step) -> None:
        last = self.last_in[k]
        if last == step.key:  # a re-published step: answer it again (if answered yet)
            self.duplicates += 1
            out = self.last_out[k]
            if out is not None and out[0] == step.key:
                self.action_pub[k].publish(out[1])
            return
        if last is not None and step.episode == last[0] and step.t < last[1]:
            return  # stale
        if k in self.ready:
            if self.ready[k].key == step.key:
                return
            self._act()  # keep the slot's order: answer the earlier step first
        self.ready[k] = step
        self._maybe_act()

    def _on_diagnostics(self, msg) -> None:
        for st in msg.status:
            if st.name.startswith("ppod/") and "replay" in st.name:
                for kv in st.values:
                    try:
                        self.replay_status[kv.key] = float(kv.value)
                    except ValueError:
                        pass

    # -- acting -----------------------------------------------------------------------------
    def _act(self) -> None:
        msgs, self.ready = self.ready, {}
        if self._t_first is None:
            self._t_first = time.monotonic()
        previous = {k: self.last_in[k] for k in msgs}
        for k, m in msgs.items():
            self.last_in[k] = m.key
            self.outstanding.discard(k)
            if m.done:
                self._done_keys[k] = True
        self.steps_in += len(msgs)
        out = self.learner.act(msgs)
        for k in msgs:
            if k not in out and k not in self.learner.held:
                # rejected by the learner (e.g. does not follow the slot's pending step): it does
                # not count as received, so the step it expects is still welcome
                self.last_in[k] = previous[k]
                self._done_keys.pop(k, None)
        for k, a in out.items():
            msg = rc.encode_action(a, raw=True)
            self.action_pub[k].publish(msg)
            self.last_out[k] = (a.key, msg)
            if not self._done_keys.pop(k, False):
                self.outstanding.add(k)  # its next step comes right away (not after a reset)

    def _maybe_act(self) -> None:
        """Answer now if every slot we wait for has reported, else within ``ros.batch_wait``."""
        if not self.ready:
            return
        if self.batch_wait <= 0 or len(self.ready) >= len(self.outstanding | self.ready.keys()):
            self._flush.cancel()
            self._act()
        elif self._flush.is_canceled():
            self._flush.reset()

    def _on_flush(self) -> None:
        self._flush.cancel()
        if self.ready:
            self._act()

    def run(self, executor) -> None:
        import rclpy

        # spin_once() without a timeout: the executor then keeps its generator of ready callbacks
        # between calls (a changing timeout argument rebuilds the wait set on every call).
        while rclpy.ok(context=self.context) and not self.learner.done:
            executor.spin_once()
        if self.learner.done:
            self.get_logger().info(f"frame budget reached: {self.learner.frames} frames, "
                                   f"{self.learner.updates} updates")
            self._finish()

    # -- updates, checkpoints ---------------------------------------------------------------
    def _on_update(self, learner) -> None:
        row = {"update": learner.updates, "frames": learner.frames, "fps": learner.fps,
               "time": time.monotonic() - (self._t_first or self._t0)}
        for k in ("success_rate", "mean_return", "rho", "phi", "dr_size", "dv_size", "live_frames"):
            if k in self.replay_status:
                row[k] = self.replay_status[k]
        row.update({k: float(v) for k, v in learner.last_update_stats.items()})
        self.history.append(row)
        if self.writer is not None:
            for k, v in row.items():
                if k not in ("update", "frames") and v == v:
                    self.writer.add_scalar(f"train/{k}", v, learner.frames)
        every = int(self.cfg["log"]["checkpoint_every"])
        if every > 0 and learner.updates % every == 0:
            self.save_checkpoint()
        self.get_logger().info(
            f"update {learner.updates}: {learner.frames} frames, {learner.fps:.0f} fps"
            + (f", success {row['success_rate']:.2f}" if "success_rate" in row else ""))

    def save_checkpoint(self) -> Path:
        from ppod_ros.algo.checkpoint import save_checkpoint

        return save_checkpoint(self.run_dir / "checkpoint.pt", self.learner, self.history)

    def _resume(self) -> None:
        from ppod_ros.algo.checkpoint import load_checkpoint, set_rng_state

        path = self.run_dir / "checkpoint.pt"
        if not path.exists():
            self.get_logger().info(f"ros.resume: no checkpoint at {path}, starting fresh")
            return
        state = load_checkpoint(path, self.learner)
        set_rng_state(state["rng"])
        self.history = list(state.get("history", []))
        self.learner.drop_in_flight()  # episodes restart: steps of the previous process are dropped
        self.get_logger().info(f"resumed from {path} at {self.learner.frames} frames")

    def _finish(self) -> None:
        self.save_checkpoint()
        summary = dict(self.learner.stats())
        summary.update({f"replay/{k}": v for k, v in self.replay_status.items()})
        summary["steps_in"] = self.steps_in
        summary["wall_s"] = time.monotonic() - (self._t_first or self._t0)  # from the first step
        summary["history"] = self.history
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
        self._publish_diagnostics(final=True)

    # -- reporting --------------------------------------------------------------------------
    def stats(self) -> dict:
        d = {k: v for k, v in self.learner.stats().items()}
        d["steps_in"] = self.steps_in
        d["duplicates"] = self.duplicates
        d["steps_per_s"] = self.steps_in / max(time.monotonic() - self._t0, 1e-9)
        d["held_slots"] = len(self.learner.held)
        d.update({f"dropped/{k}": v for k, v in self.reject.counts.items()})
        d.update({f"dropped/learner_{k}": v for k, v in self.learner.rejected.items()})
        d["done"] = self.learner.done
        return d

    def _publish_diagnostics(self, final: bool = False) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray

        if not rclpy.ok(context=self.context):
            return
        s = self.stats()
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        text = f"{s['frames']}/{self.learner.total_frames} frames, {s['fps']:.0f} fps" + (", done" if final else "")
        arr.status = [diagnostic_status(f"ppod/{self.get_name()}", text, s)]
        self.diag_pub.publish(arr)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        if not self.learner.done and self.learner.frames > 0:
            try:
                self.save_checkpoint()
            except Exception as exc:  # noqa: BLE001
                shutdown_logger(self).error(f"final checkpoint failed: {exc!r}")
