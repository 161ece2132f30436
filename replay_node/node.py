"""The replay node: the central D_R / D_V and the episode schedule (one copy, persisted).

For every slot and every new episode it asks the :class:`~ppod_ros.algo.sources.Coordinator` for the
source. A live episode is started through the simulator's ``<slot>/reset`` service and recorded
from the slot's step, observation and action topics; a replayed one is served by this node itself
on the **same topics with the same types** as the simulator, one recorded step per learner action
(lockstep), with the recorded action and behaviour log-prob 0.

Robustness:

* a source that disappears mid-episode (no step, not even a re-published one, for
  ``ros.lost_timeout`` s, or no progress for ``ros.slot_timeout`` s) is declared lost:
  :meth:`Coordinator.source_lost` drops the partial episode (it never enters D_R or D_V) and the
  slot starts a new episode as soon as the simulator's reset service is back;
* a reset request that gets no answer within 5 s is cancelled and retried;
* malformed input is logged once per kind and dropped; bags in ``demo_dir`` for another task
  are rejected with a message naming the file.

The store is saved to ``run_dir/replay`` every ``replay.save_every_episodes`` live episodes, every
``ros.save_every_s`` seconds and at shutdown; with ``ros.resume`` it is loaded from there.
"""

from __future__ import annotations

import time
from pathlib import Path

from rclpy.node import Node

from ppod_ros.ros import codecs as rc
from ppod_ros.ros.environment import LogOnce, declare_config, diagnostic_status, env_spaces, shutdown_logger
from ppod_ros.ros.topics import qos, quiet_events, slot_topic

RESET_TIMEOUT = 5.0


def snapshot_store(store):
    """A copy of ``store`` that :meth:`ReplayStore.save` can write while the original keeps
    changing: entry lists, schedule, counters and RNG copied; episodes shared (they are not
    modified after they enter the store) except the values of D_V entries, which a refresh
    updates in place. Uses ``store.snapshot()`` if the store provides one."""
    import copy
    import dataclasses

    if hasattr(store, "snapshot"):
        return store.snapshot()
    snap = copy.copy(store)

    def entry(e):
        e2 = dataclasses.replace(e)
        if e.kind == "dv":
            e2.ep = dataclasses.replace(e.ep, values=e.ep.values.copy(), meta=dict(e.ep.meta))
        return e2

    snap._dr = [entry(e) for e in store._dr]  # noqa: SLF001
    snap._dv = [entry(e) for e in store._dv]  # noqa: SLF001
    snap._by_id = {e.id: e for e in snap._dr + snap._dv}  # noqa: SLF001
    snap.schedule = copy.deepcopy(store.schedule)
    snap.counters = dict(store.counters)
    snap.extra = copy.deepcopy(store.extra)
    snap.rng = copy.deepcopy(store.rng)
    snap.cfg = dict(store.cfg)
    return snap


class _Slot:
    def __init__(self, index: int):
        self.index = index
        self.state = "idle"  # idle | waiting_sim | resetting | live | replay
        self.uid: int | None = None
        self.replay = None  # ReplaySlot while state == 'replay'
        self.last_step: tuple[int, int] | None = None  # last new step key observed / served
        self.last_step_done = False
        self.last_action: tuple[int, int] | None = None  # last answer consumed
        self.stash_steps: list = []  # steps seen while the reset answer is on its way
        self.stash_actions: dict = {}  # answers that overtook their step
        self.future = None
        self.since = 0.0  # time of entering the current state
        self.last_heard = 0.0
        self.last_progress = 0.0
        self.last_pub = None
        self.last_pub_time = 0.0


class ReplayNode(Node):
    def __init__(self, node_name: str = "replay_node", **kwargs):
        super().__init__(node_name, automatically_declare_parameters_from_overrides=True, **kwargs)
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import Float64MultiArray
        from std_srvs.srv import Trigger

        from ppod_ros.core.config import effective_replay
        from ppod_ros.algo.replay import ReplayStore
        from ppod_ros.algo.sources import Coordinator

        self.cfg = cfg = declare_config(self)
        ros = cfg["ros"]
        self.n = int(cfg["num_envs"])
        self.prefix = ros["slot_prefix"]
        self.resend_timeout = float(ros["resend_timeout"])
        # Sources re-send an unanswered step every resend_timeout, so silence means a dead source;
        # lost_timeout leaves room for PPO updates and a busy machine.
        self.heartbeat_timeout = float(ros["lost_timeout"]) if self.resend_timeout > 0 else float("inf")
        self.slot_timeout = float(ros["slot_timeout"]) if float(ros["slot_timeout"]) > 0 else float("inf")
        self.save_every_s = float(ros["save_every_s"])
        self.save_every_episodes = int(cfg["replay"].get("save_every_episodes", 0))
        self.run_dir = Path(cfg["run_dir"])
        self.store_dir = self.run_dir / "replay"
        self.reject = LogOnce(self.get_logger())
        self.exit_code = 0

        obs_space, action_space = env_spaces(cfg)
        self.codec = rc.ObsCodec.from_space(obs_space)
        self.action_spec = rc.ActionSpec.from_space(action_space)

        replay_cfg = effective_replay(cfg)
        replay_cfg["seed"] = int(cfg["seed"])
        if ros["resume"] and self.store_dir.exists():
            self.store = ReplayStore.load(self.store_dir, replay_cfg)
            self.get_logger().info(f"resumed the replay store from {self.store_dir}")
            self.n_demos = 0
        else:
            if ros["resume"]:
                self.get_logger().info(f"ros.resume: nothing saved in {self.store_dir} yet, starting fresh")
            self.store = ReplayStore(replay_cfg)
            self.n_demos = self._load_demos() if cfg["algo"] in ("ppod", "ppo_bc", "gail") else 0
        self.coord = Coordinator(self.store, self.n, seed=int(cfg["seed"]), task=cfg["task"],
                                 window=int(cfg["log"]["window"]))
        self._saved_at_episodes = 0
        self._saved_at = time.monotonic()
        self._saver = None

        self.slots = [_Slot(k) for k in range(self.n)]
        train_qos = qos("training")
        self.obs_pub, self.step_pub, self.reset_cli, self.action_sub = {}, {}, {}, {}
        self._subs = []
        for k in range(self.n):
            pub_events, sub_events = quiet_events("pub"), quiet_events("sub")
            self.obs_pub[k] = self.create_publisher(
                self.codec.msg_type, slot_topic(self.prefix, k, self.codec.kind), train_qos,
                event_callbacks=pub_events)
            self.step_pub[k] = self.create_publisher(
                Float64MultiArray, slot_topic(self.prefix, k, "step"), train_qos, event_callbacks=pub_events)
            self._subs.append(self.create_subscription(
                self.codec.msg_type, slot_topic(self.prefix, k, self.codec.kind),
                lambda msg, k=k: self._on_obs(k, msg), train_qos, event_callbacks=sub_events, raw=True))
            self._subs.append(self.create_subscription(
                Float64MultiArray, slot_topic(self.prefix, k, "step"),
                lambda msg, k=k: self._on_step(k, msg), train_qos, event_callbacks=sub_events, raw=True))
            self.action_sub[k] = self.create_subscription(
                Float64MultiArray, slot_topic(self.prefix, k, "action"),
                lambda msg, k=k: self._on_action(k, msg), train_qos, event_callbacks=sub_events, raw=True)
            self.reset_cli[k] = self.create_client(Trigger, slot_topic(self.prefix, k, "reset"))
        self._trigger = Trigger
        self.pairer = rc.StepPairer()
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", qos("diagnostics"))
        if float(ros["diagnostics_period"]) > 0:
            self.create_timer(float(ros["diagnostics_period"]), self._publish_diagnostics)
        self.create_timer(0.1, self._tick)
        self._learner_seen = False
        self._t0 = time.monotonic()
        s = self.store.stats()
        self.get_logger().info(
            f"{self.n} slots, {self.n_demos} demonstrations loaded, rho {s.get('rho', 0):.3f} "
            f"phi {s.get('phi', 0):.3f}, |D_R| {s.get('dr_size', 0)} |D_V| {s.get('dv_size', 0)}; "
            f"store in {self.store_dir}")

    # -- demonstrations -----------------------------------------------------------------------
    def _load_demos(self) -> int:
        from ppod_ros.core.episode import EpisodeFileError, read_episode

        demo_dir = self.cfg.get("demo_dir") or ""
        if not demo_dir:
            return 0
        path = Path(demo_dir)
        if not path.is_dir():
            raise ValueError(f"demo_dir '{demo_dir}' is not a folder (make demos with `ppod demos make`)")
        bags = sorted(path.glob("*.mcap")) + sorted(
            p for p in path.iterdir() if p.is_dir() and (p / "metadata.yaml").exists())
        n = 0
        for f in bags:
            try:
                ep = read_episode(f, expect_task=self.cfg["task"])
            except EpisodeFileError as exc:
                self.get_logger().warning(f"rejected demonstration: {exc}")
                continue
            if ep.obs.shape[1:] != self.codec.shape:
                self.get_logger().warning(f"rejected demonstration {f}: observations {ep.obs.shape[1:]}, "
                                          f"the env has {self.codec.shape}")
                continue
            self.store.add_demo(ep)
            n += 1
        if bags and not n:
            self.get_logger().error(f"none of the {len(bags)} bags in {demo_dir} is usable for task "
                                    f"'{self.cfg['task']}'")
        return n

    # -- episode starts -----------------------------------------------------------------------
    def _begin(self, k: int) -> None:
        from ppod_ros.algo.sources import ReplaySlot

        s = self.slots[k]
        d = self.coord.next_source(k)
        s.last_step = s.last_action = None
        s.last_step_done = False
        s.stash_steps, s.stash_actions = [], {}
        s.since = s.last_progress = s.last_heard = time.monotonic()
        if d.kind == "live":
            s.state, s.uid, s.replay = "waiting_sim", None, None
            self._try_reset(k)
            return
        s.replay = ReplaySlot(d.episode)
        s.uid = s.replay.uid
        s.state = "replay"
        step = s.replay.start()
        self.coord.observe_step(k, step)
        self._serve(s, step)

    def _try_reset(self, k: int) -> None:
        s = self.slots[k]
        cli = self.reset_cli[k]
        if not cli.service_is_ready():
            return  # retried by the tick once the simulator is there
        s.state = "resetting"
        s.since = time.monotonic()
        s.future = cli.call_async(self._trigger.Request())
        s.future.add_done_callback(lambda fut, k=k: self._on_reset_done(k, fut))

    def _on_reset_done(self, k: int, fut) -> None:
        s = self.slots[k]
        if s.state != "resetting" or fut is not s.future:
            return  # cancelled (timed out) meanwhile
        s.future = None
        try:
            resp = fut.result()
        except Exception as exc:  # noqa: BLE001
            resp = None
            self.get_logger().warning(f"slot {k}: reset failed: {exc!r}")
        if resp is None or not resp.success:
            if resp is not None:
                self.get_logger().warning(f"slot {k}: the simulator could not start an episode: {resp.message}")
            s.state = "waiting_sim"
            s.since = time.monotonic()
            return
        try:
            s.uid = int(resp.message)
        except ValueError:
            self.get_logger().error(f"slot {k}: reset answered '{resp.message}', not an episode uid")
            s.state = "waiting_sim"
            return
        s.state = "live"
        s.since = s.last_heard = s.last_progress = time.monotonic()
        stashed, s.stash_steps = s.stash_steps, []
        for step in sorted((m for m in stashed if m.episode == s.uid), key=lambda m: m.t):
            self._live_step(s, step)

    def _serve(self, s: _Slot, step) -> None:
        obs_msg = self.codec.encode(step.episode, step.t, step.obs, raw=True)
        step_msg = rc.encode_step(step, raw=True)
        self.obs_pub[s.index].publish(obs_msg)
        self.step_pub[s.index].publish(step_msg)
        s.last_pub = (obs_msg, step_msg)
        s.last_pub_time = time.monotonic()
        s.last_step = step.key
        s.last_step_done = step.done

    # -- stream -------------------------------------------------------------------------------
    def _own(self, s: _Slot, msg, image: bool = False) -> bool:
        """A message this node published itself (a replayed step coming back)."""
        if s.state != "replay":
            return False
        key = rc.peek_key(msg, image=image)
        return key is not None and key[0] == s.uid

    def _on_obs(self, k: int, msg) -> None:
        s = self.slots[k]
        if self._own(s, msg, image=self.codec.kind == "image"):
            return
        try:
            uid, t, obs = self.codec.decode(msg)
        except rc.MessageError as exc:
            self.reject(exc.kind, f"slot {k} {self.codec.topic}: {exc.detail}")
            return
        step = self.pairer.add_obs(k, uid, t, obs)
        if step is not None:
            self._on_stepmsg(s, step)

    def _on_step(self, k: int, msg) -> None:
        s = self.slots[k]
        if self._own(s, msg):
            return
        try:
            rec = rc.decode_step(msg, self.action_spec)
        except rc.MessageError as exc:
            self.reject(exc.kind, f"slot {k} step: {exc.detail}")
            return
        step = self.pairer.add_record(k, rec)
        if step is not None:
            self._on_stepmsg(s, step)

    def _on_stepmsg(self, s: _Slot, step) -> None:
        if s.state == "resetting":
            s.stash_steps.append(step)
            del s.stash_steps[:-16]
            return
        if s.state == "live" and step.episode == s.uid:
            self._live_step(s, step)
        # else: an old episode's re-published step, or a source not scheduled here: ignore

    def _live_step(self, s: _Slot, step) -> None:
        now = time.monotonic()
        s.last_heard = now
        if s.last_step is not None and step.t <= s.last_step[1]:
            return  # re-published (the source's heartbeat)
        if s.last_step is None and step.t != 0:
            self.reject("not_pending", f"slot {s.index}: live episode {s.uid} began with t = {step.t}")
            return
        self.coord.observe_step(s.index, step)
        s.last_step = step.key
        s.last_step_done = step.done
        s.last_progress = now
        a = s.stash_actions.pop(step.key, None)
        if a is not None:
            self._live_action(s, a)

    def _on_action(self, k: int, msg) -> None:
        s = self.slots[k]
        self._learner_seen = True
        try:
            a = rc.decode_action(msg, self.action_spec)
        except rc.MessageError as exc:
            self.reject(exc.kind, f"slot {k} action: {exc.detail}")
            return
        if a.episode != s.uid and s.state != "resetting":
            return  # for an episode that is over (a re-sent answer): ignore
        if s.state == "resetting" or (s.state == "live" and (s.last_step is None or a.t > s.last_step[1])):
            if len(s.stash_actions) < 16:
                s.stash_actions[a.key] = a  # overtook its step (or the reset answer)
            return
        if s.state == "live":
            self._live_action(s, a)
        elif s.state == "replay":
            self._replay_action(s, a)

    def _live_action(self, s: _Slot, a) -> None:
        if a.key == s.last_action:
            return  # a duplicate
        if a.key != s.last_step:
            # Overtaken by the next step (the sim and the learner are different writers): the
            # value of the earlier step still goes into the record.
            self.coord.observe_action(s.index, a)
            return
        s.last_action = a.key
        s.last_progress = time.monotonic()
        self.coord.observe_action(s.index, a)
        if s.last_step_done:
            self._episode_over(s)

    def _replay_action(self, s: _Slot, a) -> None:
        r = s.replay
        if a.key != s.last_step or a.key == s.last_action:
            return
        s.last_action = a.key
        s.last_progress = s.last_heard = time.monotonic()
        self.coord.observe_action(s.index, a)
        if r.done:
            self._episode_over(s)
            return
        step = r.step(a)
        self.coord.observe_step(s.index, step)
        self._serve(s, step)

    def _episode_over(self, s: _Slot) -> None:
        self.coord.episode_finished(s.index)
        self._maybe_save()
        self._begin(s.index)

    # -- timers -------------------------------------------------------------------------------
    def _tick(self) -> None:
        now = time.monotonic()
        if not self._learner_seen:
            # Start no episode before the learner's action publishers are there.
            if all(self.action_sub[k].get_publisher_count() > 0 for k in range(self.n)):
                self._learner_seen = True
            elif now - self._t0 > 10.0 and not getattr(self, "_waiting_logged", False):
                self._waiting_logged = True
                self.get_logger().info("waiting for the learner (no publisher on the action topics yet)")
            if not self._learner_seen:
                return
        for s in self.slots:
            if s.state == "idle":
                self._begin(s.index)
            elif s.state == "waiting_sim":
                self._try_reset(s.index)
            elif s.state == "resetting":
                if now - s.since > RESET_TIMEOUT:
                    self.reset_cli[s.index].remove_pending_request(s.future)
                    s.future = None
                    s.state = "waiting_sim"
                    self.get_logger().warning(f"slot {s.index}: no answer from the reset service in "
                                              f"{RESET_TIMEOUT:.0f} s, retrying")
            elif s.state == "live":
                silent, stuck = now - s.last_heard, now - s.last_progress
                if silent > self.heartbeat_timeout or stuck > self.slot_timeout:
                    why = (f"nothing heard for {silent:.1f} s" if silent > self.heartbeat_timeout
                           else f"no progress for {stuck:.1f} s")
                    self.get_logger().warning(
                        f"slot {s.index}: source lost mid-episode {s.uid} at {s.last_step} ({why}); "
                        f"the partial episode is dropped")
                    self._lost(s)
            elif s.state == "replay":
                if now - s.last_progress > self.slot_timeout:
                    self.get_logger().warning(f"slot {s.index}: replayed episode {s.uid} got no answer for "
                                              f"{now - s.last_progress:.1f} s; abandoned")
                    self._lost(s)
                elif self.resend_timeout > 0 and s.last_pub is not None and now - s.last_pub_time > self.resend_timeout:
                    self.obs_pub[s.index].publish(s.last_pub[0])
                    self.step_pub[s.index].publish(s.last_pub[1])
                    s.last_pub_time = now
        if self.save_every_s > 0 and now - self._saved_at > self.save_every_s:
            self.save(background=True)

    def _lost(self, s: _Slot) -> None:
        self.coord.source_lost(s.index)
        self.pairer.clear(s.index)
        s.state = "idle"
        self._begin(s.index)

    # -- persistence --------------------------------------------------------------------------
    # Saving writes one MCAP bag per new entry (0.8 s for 20 short Corridor episodes here, seconds
    # for camera episodes): done in this thread it stalls every slot. So the store is saved from
    # a snapshot in a background thread (one save at a time, at most every MIN_SAVE_INTERVAL s);
    # the final save at shutdown is synchronous.
    MIN_SAVE_INTERVAL = 10.0

    def _maybe_save(self) -> None:
        n = self.coord.live_episodes
        if (self.save_every_episodes > 0 and n - self._saved_at_episodes >= self.save_every_episodes
                and time.monotonic() - self._saved_at >= self.MIN_SAVE_INTERVAL):
            self.save(background=True)

    def save(self, background: bool = False) -> None:
        import threading

        self._saved_at_episodes = self.coord.live_episodes
        self._saved_at = time.monotonic()
        if not background:
            self._join_saver()
            self.store.save(self.store_dir)
            return
        if self._saver is not None and self._saver.is_alive():
            return  # the previous save is still writing; the next trigger saves again
        snap = snapshot_store(self.store)
        self._saver = threading.Thread(target=self._save_snapshot, args=(snap,), daemon=True,
                                       name="replay-store-save")
        self._saver.start()

    def _save_snapshot(self, snap) -> None:
        try:
            snap.save(self.store_dir)
        except Exception as exc:  # noqa: BLE001 - report, keep running; the next save retries
            self.get_logger().error(f"saving the replay store to {self.store_dir} failed: {exc!r}")

    def _join_saver(self) -> None:
        if self._saver is not None:
            self._saver.join()
            self._saver = None

    # -- reporting ----------------------------------------------------------------------------
    def stats(self) -> dict:
        d = dict(self.coord.stats())
        for k, c in enumerate(self.coord.source_counts):
            for kind in ("live", "dr", "dv"):
                d[f"slot{k}/{kind}"] = c.get(kind, 0)
            d[f"slot{k}/state"] = self.slots[k].state
        d.update({f"dropped/{k}": v for k, v in self.reject.counts.items()})
        return d

    def _publish_diagnostics(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        s = self.stats()
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        text = (f"rho {s.get('rho', 0):.3f} phi {s.get('phi', 0):.3f} |D_R| {s.get('dr_size', 0)} "
                f"|D_V| {s.get('dv_size', 0)} success {s.get('success_rate', float('nan')):.2f}")
        arr.status = [diagnostic_status(f"ppod/{self.get_name()}", text, s)]
        self.diag_pub.publish(arr)

    # -- life cycle ---------------------------------------------------------------------------
    def run(self, executor) -> None:
        import rclpy

        # spin_once() without a timeout: the executor then keeps its generator of ready callbacks
        # between calls (a changing timeout argument rebuilds the wait set on every call).
        while rclpy.ok(context=self.context):
            executor.spin_once()

    def close(self) -> None:
        self.save()
        s = self.store.stats()
        shutdown_logger(self).info(f"replay store saved to {self.store_dir} (|D_R| {s.get('dr_size', 0)}, "
                               f"|D_V| {s.get('dv_size', 0)}, {self.coord.live_episodes} live episodes)")
