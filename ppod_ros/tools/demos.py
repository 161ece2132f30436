"""``ppod demos``: make, inspect and check demonstration bags.

    ppod demos make sparse_lunar_lander            # 10 scripted demos -> ppod_ros/data/demos/sparse_lunar_lander
    ppod demos make sparse_reacher --n 10 --out DIR
    ppod demos make sparse_lunar_lander --demonstrator human   # -> .../sparse_lunar_lander_human
    ppod demos make one_box_easy_mini              # arena demos come from the scripted tele-operator
    ppod demos make corridor --force               # replace the bags the folder holds (else: refused)
    ppod demos info DIR_OR_BAG                     # one line per episode: length, return, success, task
    ppod demos check DIR_OR_BAG [--task NAME]      # exit 1 if any bag is invalid (names file and problem) or none
    ppod demos record --config CFG --out DIR [--teleop keyboard|scripted|none] [--n N]
                                                   # tele-operate a realtime sim_node over ROS, one bag per episode

Demos of the vector tasks come from scripted controllers (gymnasium's LunarLander heuristic, an
inverse-kinematics controller for Reacher); only successful episodes are kept. ``record`` is the
capture path a human uses (:mod:`ppod_ros.tools.capture`).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

DATA_DIR = Path(__file__).resolve().parents[1] / "data" / "demos"  # ppod_ros/data/demos

# task -> (env id, controller name in ppod_ros.envs.scripted, default count, reset options)
SCRIPTED = {
    "sparse_lunar_lander": ("ppod_ros/SparseLunarLander-v0", "lunar_lander_heuristic", 10, None),
    "sparse_reacher": ("ppod_ros/SparseReacher-v0", "reacher_ik", 10, None),
    # the corridor demo starts in cell 0 so that it covers every random start cell
    "corridor": ("ppod_ros/Corridor-v0", "corridor_solver", 1, {"start": 0}),
}

ARENA_TASKS = ("one_box_easy", "one_box_hard", "two_boxes_easy", "two_boxes_hard")


def default_dir(task: str) -> Path:
    return DATA_DIR / task


# task -> the human-like demonstrator's factory in ppod_ros.envs.scripted (``--demonstrator human``)
HUMAN_LIKE = {"sparse_lunar_lander": "lunar_lander_human"}


def make_scripted_demos(
    task: str,
    n: int | None = None,
    out: Path | None = None,
    seed: int = 0,
    log=print,
    demonstrator: str = "scripted",
    force: bool = False,
) -> list[Path]:
    """``n`` successful demos of ``task`` into ``out`` as ``demo_000.mcap``, ...; ``FileExistsError``
    (before any episode is run) if ``out`` holds episode bags already, unless ``force``."""
    import ppod_ros.envs  # noqa: F401
    from ppod_ros.envs import scripted
    from ppod_ros.io.bags import write_episode

    env_id, ctrl_name, n_default, reset_options = SCRIPTED[task]
    n = n_default if n is None else n
    if n < 1:
        raise ValueError(f"--n must be >= 1, got {n}")
    controller = getattr(scripted, ctrl_name)
    if demonstrator == "human":
        if task not in HUMAN_LIKE:
            raise ValueError(f"no human-like demonstrator for {task} (there is one for {', '.join(HUMAN_LIKE)})")
        controller = getattr(scripted, HUMAN_LIKE[task])(seed=seed)
    out = (default_dir(task + ("_human" if demonstrator == "human" else ""))) if out is None else Path(out)
    # a human-like demonstrator fails often: try enough seeds for n successes
    tries = None if demonstrator != "human" else 20 * n + 20

    def record(stage: Path) -> list[Path]:
        episodes = scripted.make_demos(env_id, controller, n, seed, max_tries=tries, reset_options=reset_options)
        paths = []
        for i, ep in enumerate(episodes):
            ep.meta["task"] = task
            ep.meta["source"] = "human_like" if demonstrator == "human" else "scripted"
            p = stage / f"demo_{i:03d}.mcap"
            write_episode(p, ep)
            paths.append(p)
            log(f"{out / p.name}: {len(ep)} steps, return {ep.ret:.3f}")
        return paths

    return replace_bags(out, force, record)


def check_out(out: Path, force: bool) -> list[Path]:
    """The episode bags ``out`` holds (training loads every bag of a demo folder). Refuses
    (``FileExistsError``) an output that is not a folder, or one that holds bags, unless ``force``."""
    from ppod_ros.io.bags import episode_bags

    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} is not a folder")
    old = episode_bags(out) if out.is_dir() else []
    if old and not force:
        names = ", ".join(p.name for p in old[:3]) + (f" and {len(old) - 3} more" if len(old) > 3 else "")
        raise FileExistsError(
            f"{out} holds {len(old)} episode bag(s) already ({names}); --force replaces them, or choose another --out"
        )
    return old


def replace_bags(out: Path, force: bool, record) -> list[Path]:
    """Run ``record(stage)`` (it writes the new bags into the folder ``stage`` and returns them), then
    put them in ``out`` in place of the bags it held (:func:`check_out` first: nothing runs if it is
    refused). The new set is recorded beside ``out`` and swapped in only once complete, so a failed
    or interrupted run leaves the old bags as they were."""
    import tempfile

    old = check_out(out, force)
    out.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.new-", dir=out.parent))
    try:
        made = record(stage)
        for p in old:  # bags the new set does not rewrite would be trained on beside it
            if p.is_dir():
                shutil.rmtree(p)
            else:
                p.unlink()
        placed = []
        for p in made:
            os.replace(p, out / p.name)
            placed.append(out / p.name)
        return placed
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _bags(target: Path) -> list[Path]:
    from ppod_ros.io.bags import episode_bags

    if target.is_file() or (target.is_dir() and (target / "metadata.yaml").exists()):
        return [target]
    if target.is_dir():
        return episode_bags(target)
    raise FileNotFoundError(f"{target}: no such file or folder")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ppod demos", description="Make, inspect and check demonstration bags.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    mk = sub.add_parser("make", help="record demonstrations with the task's scripted controller")
    mk.add_argument(
        "task",
        help=f"one of {', '.join(SCRIPTED)} or an arena task ({', '.join(ARENA_TASKS)}, "
        "with _mini for the reduced variant)",
    )
    mk.add_argument("--n", type=int, help="number of successful demos (default: the task's)")
    mk.add_argument("--out", type=Path, help="output folder (default: ppod_ros/data/demos/TASK)")
    mk.add_argument("--force", action="store_true", help="replace the episode bags the output folder holds")
    mk.add_argument("--seed", type=int, default=0)
    mk.add_argument(
        "--demonstrator",
        choices=("scripted", "human"),
        default="scripted",
        help="human: a deliberately imperfect one (reaction delay, lapses), into TASK_human",
    )
    for name, helptext in (
        ("info", "list the episodes in a folder or bag"),
        ("check", "validate bags; exit 1 on any invalid one"),
    ):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("target", type=Path)
        p.add_argument("--task", help="also require this task name in the metadata")
    from ppod_ros.tools.capture import add_record_parser

    add_record_parser(sub)
    args = ap.parse_args(argv)

    if args.cmd == "record":
        from ppod_ros.tools.capture import main as record_main

        return record_main(args)
    if args.cmd == "make":
        base = args.task[:-5] if args.task.endswith("_mini") else args.task
        try:
            if args.task in SCRIPTED:
                make_scripted_demos(
                    args.task, args.n, args.out, args.seed, demonstrator=args.demonstrator, force=args.force
                )
            elif base in ARENA_TASKS:
                from ppod_ros.envs.arena_tools import make_arena_demo

                if args.n not in (None, 1) or args.demonstrator != "scripted":
                    raise ValueError(
                        "an arena task has one demonstration, by the scripted tele-operator: "
                        "--n and --demonstrator do not apply"
                    )
                out = default_dir(args.task) if args.out is None else args.out
                replace_bags(
                    out, args.force, lambda stage: [make_arena_demo(args.task, stage / "demo_000.mcap", args.seed)]
                )
            else:
                raise ValueError(f"unknown task '{args.task}'")
        except (ValueError, FileExistsError) as exc:
            print(f"ppod demos: {exc}", file=sys.stderr)
            return 2
        except RuntimeError as exc:  # the demonstrator did not succeed: the folder is as it was
            print(f"ppod demos: {exc}; {args.out or 'the folder'} is left as it was", file=sys.stderr)
            return 1
        return 0

    from ppod_ros.io.bags import EpisodeFileError, read_episode

    try:
        bags = _bags(args.target)
    except FileNotFoundError as exc:
        print(f"ppod demos: {exc}", file=sys.stderr)
        return 2
    if not bags:
        print(f"ppod demos: no episode bags in {args.target}", file=sys.stderr)
        return 1
    bad = 0
    for bag in bags:
        try:
            ep = read_episode(bag, expect_task=args.task)
        except EpisodeFileError as exc:
            bad += 1
            print(f"INVALID {exc}")
            continue
        if args.cmd == "info":
            m = ep.meta
            print(
                f"{bag}: task={m.get('task')} length={len(ep)} return={ep.ret:.3f} success={m.get('success')} "
                f"source={m.get('source')} obs={tuple(ep.obs.shape[1:])}"
            )
    if args.cmd == "check":
        print(f"{len(bags) - bad} valid, {bad} invalid")
    return 1 if bad else 0
