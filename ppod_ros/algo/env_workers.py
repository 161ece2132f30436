"""Live env slots stepped in worker processes, for ``ppod train`` (``env_processes > 0``).

The in-process trainer steps its live slots one after the other in its own process, so on a
two-core machine one core renders while the other waits, and the learner's inference waits for
both. :class:`EnvWorkers` moves the slots' :class:`~ppod_ros.algo.sources.LiveSlot` objects into
``env_processes`` worker processes (the slots split into contiguous groups, one per process): the
trainer submits every live slot's start or action of a turn, the workers step their groups at the
same time, and the trainer collects the steps.

It is SB3's ``SubprocVecEnv`` (or gymnasium's ``AsyncVectorEnv``) in the shape of the step
protocol: per slot, not per vector, because only the slots that are live this turn step (a slot
playing a D_R or D_V episode has nothing to step), and with no auto-reset, because a new episode
starts when the coordinator picks a live source for it. Each slot keeps its seed (``seed * 1000 +
k``) and its env runs the same calls in the same order as in one process, so the episodes are the
same ones. A resumed sitting gives the slots new seeds in the running workers (:meth:`EnvWorkers.reseed`).

Errors raised by a slot in its worker (:class:`~ppod_ros.algo.sources.StepError`,
:class:`~ppod_ros.algo.sources.InvalidAction`, an env's own) are raised again in the trainer. A
worker that dies raises :class:`EnvWorkerError`. Workers are started with ``spawn``, so none
inherits the trainer's torch threads.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from typing import Any

import numpy as np

from ppod_ros.core.protocol import ActionMsg, StepMsg

__all__ = ["EnvWorkers", "EnvWorkerError", "RemoteSlot"]


class EnvWorkerError(RuntimeError):
    """A worker process died or could not build its envs."""


def _worker(conn, cfg, seeds: dict[int, int]) -> None:
    """Worker loop: build the group's live slots, then answer lists of ``(op, slot, arg)``."""
    try:
        from ppod_ros.algo.sources import LiveSlot
        from ppod_ros.experiment import make_env

        slots = {k: LiveSlot(make_env(cfg), seed=s) for k, s in seeds.items()}
    except BaseException as exc:  # noqa: BLE001 - reported to the trainer, which raises it
        conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
        return
    conn.send(("ready", None))
    try:
        while True:
            cmds = conn.recv()
            if cmds is None:
                break
            out: list[tuple[int, Any]] = []
            for op, slot, arg in cmds:
                try:
                    if op == "reseed":  # the same env, its next reset seeded with ``arg``
                        slots[slot] = LiveSlot(slots[slot].env, seed=arg)
                        out.append((slot, None))
                    else:
                        out.append((slot, slots[slot].start(arg) if op == "start" else slots[slot].step(arg)))
                except Exception as exc:  # noqa: BLE001 - raised again in the trainer
                    out.append((slot, exc))
            conn.send(out)
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        for s in slots.values():
            s.env.close()


class RemoteSlot:
    """The trainer's handle of a live slot that lives in a worker: ``done`` follows its last step."""

    remote = True

    def __init__(self, pool: EnvWorkers, slot: int):
        self.pool = pool
        self.slot = slot
        self.done = True

    def submit_start(self, uid: int | None = None) -> None:
        self.done = False
        self.pool.submit(self.slot, "start", uid)

    def submit_step(self, msg: ActionMsg) -> None:
        self.pool.submit(self.slot, "step", msg)


class EnvWorkers:
    """``len(seeds)`` live slots over ``processes`` worker processes (see the module docstring)."""

    def __init__(self, cfg, seeds: dict[int, int], processes: int):
        if processes < 1:
            raise ValueError(f"env worker processes must be >= 1, got {processes}")
        ctx = mp.get_context("spawn")
        slots = sorted(seeds)
        groups = [g for g in np.array_split(np.array(slots, dtype=np.int64), min(processes, len(slots))) if len(g)]
        self._conns = []
        self._procs = []
        self._owner: dict[int, int] = {}
        for w, group in enumerate(groups):
            parent, child = ctx.Pipe()
            mine = {int(k): seeds[int(k)] for k in group}
            p = ctx.Process(target=_worker, args=(child, cfg, mine), name=f"ppod-env-{w}", daemon=True)
            p.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(p)
            self._owner.update({k: w for k in mine})
        self._queued: list[list[tuple[str, int, Any]]] = [[] for _ in self._conns]
        self._outstanding = [0] * len(self._conns)  # commands sent and not answered, per worker
        for w in range(len(self._conns)):
            kind, detail = self._recv(w)
            if kind != "ready":
                self.close()
                raise EnvWorkerError(f"env worker {w} could not build its envs: {detail}")
        self.slots = {k: RemoteSlot(self, k) for k in slots}

    @property
    def processes(self) -> int:
        return len(self._conns)

    def submit(self, slot: int, op: str, arg) -> None:
        self._queued[self._owner[slot]].append((op, slot, arg))

    @property
    def busy(self) -> bool:
        """Some worker has commands it has not answered yet."""
        return any(self._outstanding)

    def flush(self) -> None:
        """Send every worker its queued starts and steps (it answers them in one reply)."""
        for w, q in enumerate(self._queued):
            if q:
                try:
                    self._conns[w].send(q)
                except (BrokenPipeError, ConnectionError, OSError):
                    code = self._procs[w].exitcode
                    raise EnvWorkerError(f"env worker {w} (pid {self._procs[w].pid}) died (exit code {code})") from None
                self._queued[w] = []
                self._outstanding[w] += 1

    def _recv(self, w: int):
        try:
            return self._conns[w].recv()
        except (EOFError, ConnectionError, OSError):
            code = self._procs[w].exitcode
            raise EnvWorkerError(f"env worker {w} (pid {self._procs[w].pid}) died (exit code {code})") from None

    def _take(self, w: int, out: dict[int, StepMsg]) -> BaseException | None:
        error = None
        for slot, res in self._recv(w):
            if isinstance(res, BaseException):
                error = error or res
                continue
            if res is None:  # a reseed: the slot waits for its next start
                self.slots[slot].done = True
                continue
            out[slot] = res
            self.slots[slot].done = res.done
        self._outstanding[w] -= 1
        return error

    def collect(self) -> dict[int, StepMsg]:
        """Send what is queued, wait for every answer, and return the steps by slot."""
        self.flush()
        out: dict[int, StepMsg] = {}
        errors = [self._take(w, out) for w in range(len(self._conns)) for _ in range(self._outstanding[w])]
        error = next((e for e in errors if e is not None), None)
        if error is not None:
            raise error
        return out

    def reseed(self, seeds: dict[int, int]) -> None:
        """Give the slots ``seeds`` (slot -> env seed) for their next reset, in the running workers
        (a resumed sitting's new start positions, without starting the processes again). Any
        episode a slot was playing is dropped; each slot waits for its next start."""
        if self.busy or any(self._queued):
            raise RuntimeError("reseed with steps in flight: collect them first")
        unknown = sorted(set(seeds) - set(self._owner))
        if unknown:
            raise KeyError(f"no live slot {unknown} in these workers")
        for slot, seed in seeds.items():
            self.submit(slot, "reseed", int(seed))
        self.collect()

    def close(self) -> None:
        for conn in self._conns:
            try:
                conn.send(None)
            except (OSError, BrokenPipeError):
                pass
        for p in self._procs:
            p.join(timeout=5.0)
            if p.is_alive():
                p.kill()
                p.join()
        for conn in self._conns:
            conn.close()
        self._conns, self._procs = [], []

    def __enter__(self) -> EnvWorkers:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
