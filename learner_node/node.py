"""The learner node: pairs each slot's observation and step record by ``(episode, t)``, hands the
steps to :class:`ppod_ros.core.sessions.learner_batch.BatchSession` (batching, duplicates) which
answers them with :meth:`ppod_ros.algo.learner.Learner.act`, publishes the actions, trains.

It subscribes the same per-slot topics whatever the source (live sim or replay): nothing here knows,
or could know, where a step came from. Checkpoints, TensorBoard and the summary go through the
experiment's run logger, as in ``ppod train``; at the frame budget the node exits with code 0.
"""

from __future__ import annotations

import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from ppod_ros.algo.checkpoint import set_rng_state
from ppod_ros.core.config import ConfigError
from ppod_ros.core.protocol import ActionMsg
from ppod_ros.core.sessions.learner_batch import BatchSession
from ppod_ros.experiment import build
from ppod_ros.ros import codecs as rc
from ppod_ros.ros.params import declare_config
from ppod_ros.ros.runtime import LogOnce, diagnostic_array, shutdown_logger, spin_node
from ppod_ros.ros.topics import qos, training_publisher, training_subscription


class LearnerNode(Node):
    def __init__(self, args: list[str] | None = None):
        super().__init__("learner_node")
        self.cfg = cfg = declare_config(self, args)
        self.exp = exp = build(cfg, shares_machine=True, log=self.get_logger().info)
        self.n = cfg.num_envs
        self.codec = rc.ObsCodec.from_space(exp.obs_space)
        self.action_spec = rc.ActionSpec.from_space(exp.action_space)
        self.replay_status: dict[str, float] = {}
        self.offline: dict | None = None  # BC: fitted on the demonstrations here, then served for evaluation
        self.logger = None if not cfg.ros.train else exp.run_logger(self.save_checkpoint, log_updates=True)
        self.learner = self._policy()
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
        self.action_pub = {k: training_publisher(self, Float64MultiArray, p, k, "action") for k in range(self.n)}
        for k in range(self.n):
            training_subscription(
                self, self.codec.msg_type, p, k, self.codec.kind, lambda m, k=k: self._offer(k, self.inputs.obs(k, m))
            )
            training_subscription(
                self, Float64MultiArray, p, k, "step", lambda m, k=k: self._offer(k, self.inputs.record(k, m))
            )
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", qos("diagnostics"))
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, qos("diagnostics"))
        if cfg.ros.diagnostics_period > 0:
            self.create_timer(cfg.ros.diagnostics_period, self._publish_diagnostics)
        if cfg.ros.update_timeout > 0:  # a lost source must not hold the update (BatchSession.tick)
            self.create_timer(min(1.0, cfg.ros.update_timeout / 4), self._tick)
        self._flush = self.create_timer(max(cfg.ros.batch_wait, 1e-4), lambda: self.session.flush(time.monotonic()))
        self._flush.cancel()
        self.exit_code = 0
        self.get_logger().info(
            f"{cfg.algo} on {cfg.env_id}: {self.n} slots, {cfg.total_frames} frames (at {self.learner.frames}), "
            f"model {type(self.learner.model).__name__}, run_dir {cfg.run_dir}"
        )

    def _policy(self):
        """Training (online algorithms), BC (fit on the demos, then evaluated through the stack) or,
        with ``ros.train`` false, inference only: the checkpoint's policy serves until stopped."""
        cfg, exp = self.cfg, self.exp
        if not cfg.ros.train:
            trained = exp.learner(1)
            try:
                weights = exp.load_policy(trained)["path"]  # checkpoint.pt, or bc_model.pt of a BC run
            except ConfigError as exc:
                raise ConfigError(f"ros.train false (inference only) cannot serve run_dir's policy: {exc}") from None
            self.get_logger().info(f"inference only: the policy of {weights}, nothing is written")
            return exp.policy_server(self.n, trained, episodes=0)
        if not exp.algo.online:
            cloned, losses, n_demos = exp.cloned_policy()
            self.offline = {"demos": n_demos, "final_bc_loss": losses[-1] if losses else float("nan")}
            self.get_logger().info(
                f"{cfg.algo}: fitted on {n_demos} demonstrations; evaluating "
                f"{cfg.bc.eval_episodes} episodes through the stack"
            )
            return exp.policy_server(self.n, cloned)
        learner = exp.learner(self.n, logger=self.get_logger().warning)
        learner.on_update = lambda learner: self.logger.record(learner, self.replay_status)
        if cfg.ros.resume:
            self._resume(learner)
        return learner

    @property
    def finished(self) -> bool:
        return self.learner.done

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

    def _on_diagnostics(self, msg) -> None:
        """The replay node's status (rho, phi, |D_R|, |D_V|, success rate), for the run logger."""
        for st in msg.status:
            if st.name.startswith("ppod/") and "replay" in st.name:
                for kv in st.values:
                    try:
                        self.replay_status[kv.key] = float(kv.value)
                    except ValueError:
                        pass

    # -- checkpoints ----------------------------------------------------------------------------
    def save_checkpoint(self):
        if self.offline is not None:
            return self.exp.save_bc_model(self.learner)
        return self.exp.save_checkpoint(self.learner, self.logger.history)

    def _resume(self, learner) -> None:
        state = self.exp.load_checkpoint(learner, self.logger.history)
        if state is None:
            self.get_logger().info(f"ros.resume: no checkpoint at {self.exp.checkpoint_path}, starting fresh")
            return
        set_rng_state(state["rng"])
        learner.drop_in_flight()  # episodes restart: steps of the previous process are dropped
        self.get_logger().info(f"resumed from {self.exp.checkpoint_path} at {learner.frames} frames")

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
        return d

    def _publish_diagnostics(self, final: bool = False) -> None:
        if rclpy.ok(context=self.context):
            s = self.stats()
            text = f"{s['frames']} frames, {s['fps']:.0f} fps" + (", done" if final else "")
            self.diag_pub.publish(diagnostic_array(self, f"ppod/{self.get_name()}", text, s))

    def close(self) -> None:
        if self.logger is None:
            return  # inference only: nothing to write
        try:
            if self.learner.done:
                what = "frame budget reached" if self.offline is None else "evaluation done"
                self.get_logger().info(
                    f"{what}: {self.learner.frames} frames, {self.learner.stats()['updates']} updates"
                )
                self.save_checkpoint()
                summary = dict(self.learner.stats())
                if self.offline is not None:
                    summary.update(self.offline, **self.learner.results())
                summary.update({f"replay/{k}": v for k, v in self.replay_status.items()})
                summary["steps_in"] = self.session.steps_in
                summary["wall_s"] = self.session.elapsed(time.monotonic())  # from the first step
                self.logger.write_summary(summary)
                self._publish_diagnostics(final=True)
            elif self.learner.frames > 0:
                self.save_checkpoint()
        except Exception as exc:  # noqa: BLE001 - shutting down: report, keep going
            shutdown_logger(self).error(f"final checkpoint failed: {exc!r}")
        self.logger.close()


def main(args: list[str] | None = None) -> int:
    return spin_node(LearnerNode, args, "learner_node")


if __name__ == "__main__":
    sys.exit(main())
