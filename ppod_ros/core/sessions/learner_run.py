"""What the learner node runs besides the batching, without DDS: the policy it serves, what it
records of the replay side, its checkpoints and its end-of-run summary.

Three modes, from the config (docs/ros.md):

- **training** (an online algorithm): the experiment's learner, resumed from the run's checkpoint
  with ``ros.resume``; every update is recorded by the run logger (history, TensorBoard,
  checkpoints) with the replay node's last status from ``/diagnostics``;
- **BC** (an offline algorithm): fitted on the demonstrations here, then served for
  ``bc.eval_episodes`` episodes through the stack; the model is saved as ``bc_model.pt``;
- **inference only** (``ros.train`` false): the run's trained policy (``checkpoint.pt``, or a BC
  run's ``bc_model.pt``: :meth:`ppod_ros.experiment.Experiment.load_policy`) serves until
  stopped; nothing is written.

:class:`ppod_ros.core.sessions.learner_batch.BatchSession` answers the slots' steps with
``LearnerRun.learner``; the node only decodes, offers and publishes.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ppod_ros.core.config import ConfigError

if TYPE_CHECKING:
    from ppod_ros.algo.bc import PolicyServer
    from ppod_ros.algo.learner import Learner
    from ppod_ros.experiment import Experiment, Log

# a training learner stopped before its end: 128 + SIGINT, the shell's code for a command stopped
# by Ctrl-C (the learner exits 0 only when its run is over)
STOPPED_EARLY = 130


def replay_numbers(
    statuses: Iterable[tuple[str, Iterable[tuple[str, str]]]], scope: str | None = None
) -> dict[str, float]:
    """The numbers of the replay node's status among ``/diagnostics`` statuses, given as ``(name,
    [(key, value), ...])``: rho, phi, |D_R|, |D_V|, the success rate. Values that are not numbers
    (D_V's priority list as JSON) and other nodes' statuses are left out. ``scope`` (the learner's
    namespace and slot prefix): only the replay node that serves these slots (its ``slots_in``),
    not another stack's in the same domain."""
    out: dict[str, float] = {}
    for name, values in statuses:
        if not (name.startswith("ppod/") and "replay" in name):
            continue
        values = list(values)
        if scope is not None and dict(values).get("slots_in") != scope:
            continue
        for key, value in values:
            try:
                out[key] = float(value)
            except ValueError:
                pass
    return out


class LearnerRun:
    """Unlike the sessions beside it this is no state machine over a port: it builds the policy
    through the experiment and writes the run's files; the node calls it."""

    def __init__(self, exp: Experiment, num_slots: int, log: Log = print, warn: Log = print):
        self.exp, self.cfg, self.log = exp, exp.cfg, log
        self.replay_status: dict[str, float] = {}  # the replay node's last numbers, for the history
        self.offline: dict[str, Any] | None = None  # BC: what the fit on the demonstrations gave
        self.cloned: Learner | None = None  # BC: the fitted policy, which the served one plays
        self.logger = exp.run_logger(self.save_checkpoint, log_updates=True) if self.cfg.ros.train else None
        self.learner = self._policy(num_slots, warn)

    @property
    def inference_only(self) -> bool:
        return self.logger is None

    @property
    def done(self) -> bool:
        return self.learner.done

    @property
    def exit_code(self) -> int:
        """The node's exit code: 0 at the end of the run (frame budget reached, BC's evaluation
        done) and for inference only, whose end is being stopped; :data:`STOPPED_EARLY` for a run
        stopped before its end (SIGINT, SIGTERM), so that ``ppod launch`` does not take a learner
        that was stopped for one that finished."""
        return 0 if self.inference_only or self.done else STOPPED_EARLY

    def _policy(self, n: int, warn: Log) -> Learner | PolicyServer:
        cfg, exp = self.cfg, self.exp
        if not cfg.ros.train:
            trained = exp.learner(1, policy_only=True)
            try:
                weights = exp.load_policy(trained)["path"]
            except ConfigError as exc:
                raise ConfigError(f"ros.train false (inference only) cannot serve run_dir's policy: {exc}") from None
            self.log(f"inference only: the policy of {weights}, nothing is written")
            return exp.policy_server(n, trained, episodes=0)
        if not exp.algo.online:
            cloned, losses, n_demos = exp.cloned_policy()
            self.cloned = cloned
            exp.save_bc_model(cloned)  # the fit (minutes on an arena) is kept even if the evaluation is cut short
            self.offline = {"demos": n_demos, "final_bc_loss": losses[-1] if losses else float("nan")}
            self.log(
                f"{cfg.algo}: fitted on {n_demos} demonstrations; evaluating "
                f"{cfg.bc.eval_episodes} episodes through the stack"
            )
            return exp.policy_server(n, cloned)
        learner = exp.learner(n, logger=warn)
        learner.on_update = self._record
        if cfg.ros.resume:
            self._resume(learner)
        return learner

    def _record(self, learner: Learner) -> None:
        assert self.logger is not None
        self.logger.record(learner, self.replay_status)

    def _resume(self, learner: Learner) -> None:
        from ppod_ros.algo.checkpoint import set_rng_state

        assert self.logger is not None
        state = self.exp.load_checkpoint(learner, self.logger.history)
        if state is None:
            self.log(f"ros.resume: no checkpoint at {self.exp.checkpoint_path}, starting fresh")
            return
        set_rng_state(state["rng"])
        learner.drop_in_flight()  # episodes restart: steps of the previous process are dropped
        self.log(f"resumed from {self.exp.checkpoint_path} at {learner.frames} frames")

    def on_status(self, statuses: Iterable[tuple[str, Iterable[tuple[str, str]]]], scope: str | None = None) -> None:
        """``/diagnostics`` statuses as ``(name, [(key, value), ...])``; the numbers of the replay
        node serving ``scope`` go into the next history rows (see :func:`replay_numbers`)."""
        self.replay_status.update(replay_numbers(statuses, scope))

    def save_checkpoint(self) -> Path:
        """``checkpoint.pt`` of a training run, ``bc_model.pt`` of a BC run."""
        if self.cloned is not None:
            return self.exp.save_bc_model(self.cloned)
        from ppod_ros.algo.learner import Learner

        assert self.logger is not None and isinstance(self.learner, Learner)
        return self.exp.save_checkpoint(self.learner, self.logger.history)

    def finish(self, steps_in: int, wall_s: float) -> dict[str, Any] | None:
        """At shutdown. At the end of the run (frame budget reached, or BC's evaluation done): the
        final checkpoint (or BC model) and ``summary.json``, whose content is returned. Stopped
        before it: the checkpoint (or BC model) once the run has taken a step, and None.
        Inference only writes nothing. ``steps_in`` and ``wall_s`` (from the first step to the
        end of the run, before the final save) come from the batch session."""
        if self.logger is None:
            return None
        try:
            if not self.learner.done:
                if self.learner.frames > 0:
                    self.save_checkpoint()
                return None
            what = "frame budget reached" if self.offline is None else "evaluation done"
            self.log(f"{what}: {self.learner.frames} frames, {self.learner.stats()['updates']} updates")
            self.save_checkpoint()
            summary = dict(self.learner.stats())
            if self.offline is not None:
                from ppod_ros.algo.bc import PolicyServer

                assert isinstance(self.learner, PolicyServer)
                summary.update(self.offline, **self.learner.results())
            summary.update({f"replay/{k}": v for k, v in self.replay_status.items()})
            summary["steps_in"] = steps_in
            summary["wall_s"] = wall_s
            self.logger.write_summary(summary)
            return summary
        finally:
            try:
                self.logger.close()
            except Exception as exc:  # noqa: BLE001 - the files are written; a save error above wins
                self.log(f"closing the run logger (TensorBoard) failed: {exc!r}")
