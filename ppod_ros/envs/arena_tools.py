"""``ppod arena``: demonstrations, pictures and tele-operator checks for the arena tasks.

    ppod arena demos [--tasks one_box_easy,one_box_easy_mini,...] [--out DIR] [--seed 0]
    ppod arena teleop [--tasks ...] [--seeds 50]             # tele-operator success table
    ppod arena overview [--tasks ...] [--out docs/img]       # third-person picture of each task
    ppod arena layout [--out docs/img]                        # top-down diagrams with dimensions
    ppod arena strip TASK [--demo BAG] [--frames 10]          # first-person frames of its demo
    ppod arena trajectory TASK [--demo BAG] [--seed S]        # X-Y / X-Z plot (paper's Fig. S1)

Task names are the arena tasks, ``_mini`` for the reduced variant (``one_box_easy_mini``).
Demonstrations go to ``<out>/<task>/demo_000.mcap`` (default ``ppod_ros/data/demos``): one
episode per task, recorded from :class:`~ppod_ros.envs.teleop.ArenaTeleop` through the ``cmd_vel``
path (``op.twist(info)`` -> :func:`~ppod_ros.envs.teleop.twist_to_action` -> ``env.step``), with
``actions (T, 1)`` the index, ``logps`` 0, ``values`` NaN and ``meta`` task, seed, success, return,
length, ``source="teleop"``, env id, frame skip and resolution. :func:`demo_path` finds a task's
demonstration and records it on first use if it is missing.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from .arena import TASKS, ArenaEnv, arena_spec, make_arena, parse_task, task_name
from .teleop import ArenaTeleop, twist_to_action

__all__ = [
    "ALL_TASK_NAMES",
    "DATA_DIR",
    "record_teleop_episode",
    "make_arena_demos",
    "demo_path",
    "teleop_success",
    "replay_states",
    "main",
]

ALL_TASK_NAMES = tuple(task_name(t, r) for r in (False, True) for t in TASKS)
DATA_DIR = Path(__file__).resolve().parents[1] / "data" / "demos"
IMG_DIR = Path(__file__).resolve().parents[2] / "docs" / "img"


def _env_id(task: str, reduced: bool) -> str:
    name = "".join(part.capitalize() for part in task.split("_")) + ("Mini" if reduced else "")
    return f"ppod_ros/{name}-v0"


def _names(tasks) -> list[str]:
    if tasks is None:
        return list(ALL_TASK_NAMES)
    if isinstance(tasks, str):
        tasks = [t for t in tasks.split(",") if t]
    out = []
    for t in tasks:
        base, red = parse_task(t)
        out.append(task_name(base, red))
    return out


# ----------------------------------------------------------------------------------------------
def record_teleop_episode(env: ArenaEnv, seed: int, via_twist: bool = True, keep_obs: bool = True):
    """One tele-operated episode from ``env.reset(seed=seed)``.

    Returns ``(episode, states)``: the :class:`~ppod_ros.core.episode.Episode` (``obs`` only if
    ``keep_obs``) and the list of privileged ``info`` dicts ``[info_0, ..., info_T]``.
    ``via_twist``: drive through ``twist()`` + :func:`twist_to_action`, the ROS tele-op path.
    """
    from ppod_ros.core.episode import Episode

    base = env.unwrapped
    op = ArenaTeleop.for_env(base)
    obs, info = env.reset(seed=int(seed))
    op.reset()
    observations = [obs] if keep_obs else []
    actions, rewards, terms, truncs, states = [], [], [], [], [info]
    while True:
        if via_twist:
            lin, ang = op.twist(info)
            a = twist_to_action(lin, ang)
        else:
            a = op.act(info)
        obs, r, te, tr, info = env.step(a)
        if keep_obs:
            observations.append(obs)
        actions.append(a)
        rewards.append(float(r))
        terms.append(bool(te))
        truncs.append(bool(tr))
        states.append(info)
        if te or tr:
            break
    T = len(actions)
    success = bool(info.get("is_success", False))
    obs_arr = np.stack(observations) if keep_obs else np.zeros((T + 1, 0), dtype=np.uint8)
    ep = Episode(
        obs=obs_arr,
        actions=np.asarray(actions, dtype=np.float64).reshape(T, 1),
        rewards=np.asarray(rewards, dtype=np.float64),
        terminated=np.asarray(terms, dtype=bool),
        truncated=np.asarray(truncs, dtype=bool),
        logps=np.zeros(T, dtype=np.float64),
        values=np.full(T + 1, np.nan, dtype=np.float64),
        meta={
            "task": task_name(base.task, base.reduced),
            "seed": int(seed),
            "success": success,
            "return": float(np.sum(rewards)),
            "length": T,
            "source": "teleop",
            "env_id": _env_id(base.task, base.reduced),
            "frame_skip": base.frame_skip,
            "resolution": [base.height, base.width],
            "time_limit": base.arena.time_limit,
        },
    )
    return ep, states


def make_arena_demos(
    out_dir=None, tasks=None, seed: int = 0, overwrite: bool = True, max_tries: int = 20, log=print
) -> list[Path]:
    """Record one successful tele-operator demonstration per task into
    ``<out_dir>/<task>/demo_000.mcap`` (``out_dir`` default ``ppod_ros/data/demos``).

    ``tasks``: names as in :data:`ALL_TASK_NAMES` (default all eight, full and ``_mini``). The demo
    of a task comes from the first seed ``seed, seed + 1, ...`` whose episode succeeds.
    """
    out_dir = DATA_DIR if out_dir is None else Path(out_dir)
    return [
        make_arena_demo(name, out_dir / name / "demo_000.mcap", seed, overwrite, max_tries, log)
        for name in _names(tasks)
    ]


def make_arena_demo(task: str, path, seed: int = 0, overwrite: bool = True, max_tries: int = 20, log=print) -> Path:
    """Record ``task``'s tele-operator demonstration (the first of the seeds ``seed, seed + 1, ...``
    whose episode succeeds) into the bag ``path``; ``FileExistsError`` before any episode is run if
    ``path`` exists and ``overwrite`` is false."""
    from ppod_ros.io.bags import write_episode

    name, path = _names([task])[0], Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists")
    base, reduced = parse_task(name)
    env = make_arena(base, reduced=reduced)
    try:
        for k in range(max_tries):
            ep, _ = record_teleop_episode(env, seed + k)
            if ep.success:
                break
        else:
            raise RuntimeError(f"{name}: the tele-operator failed on seeds {seed}..{seed + max_tries - 1}")
    finally:
        env.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    write_episode(path, ep, overwrite=overwrite)
    size = path.stat().st_size
    log(f"{path}: seed {ep.meta['seed']}, {len(ep)} steps, return {ep.ret:.3f}, {size / 1e6:.2f} MB")
    return path


def demo_path(task: str, demo_dir=None, create: bool = True) -> Path:
    """The demonstration bag of ``task`` (e.g. ``"one_box_easy_mini"``); recorded on first use."""
    name = _names([task])[0]
    path = (DATA_DIR if demo_dir is None else Path(demo_dir)) / name / "demo_000.mcap"
    if not path.exists():
        if not create:
            raise FileNotFoundError(f"{path}: no demonstration of {name}")
        make_arena_demos(path.parent.parent, tasks=[name], log=lambda *_: None)
    return path


def teleop_success(task: str, seeds=range(50), via_twist: bool = True, resolution: int = 16) -> dict:
    """Tele-operator success rate and episode lengths over ``seeds`` (low resolution for speed:
    the tele-operator never looks at the pixels)."""
    base, reduced = parse_task(task)
    env = make_arena(base, reduced=reduced, resolution=resolution)
    lengths, failed = [], []
    t0 = time.perf_counter()
    try:
        for s in seeds:
            ep, _ = record_teleop_episode(env, s, via_twist=via_twist, keep_obs=False)
            if ep.success:
                lengths.append(len(ep))
            else:
                failed.append(int(s))
    finally:
        env.close()
    n = len(lengths) + len(failed)
    return {
        "task": task_name(base, reduced),
        "episodes": n,
        "successes": len(lengths),
        "success_rate": len(lengths) / max(n, 1),
        "failed_seeds": failed,
        "mean_length": float(np.mean(lengths)) if lengths else None,
        "max_length": int(np.max(lengths)) if lengths else None,
        "limit_steps": math.ceil(env.arena.time_limit / env.frame_skip),
        "seconds": time.perf_counter() - t0,
    }


def replay_states(task: str, actions, seed: int, frame_skip: int = 2) -> list[dict]:
    """Re-run ``actions`` from ``reset(seed)`` and return the privileged states (the env is
    deterministic per seed, so this recovers a recorded episode's trajectory)."""
    base, reduced = parse_task(task)
    env = make_arena(base, reduced=reduced, resolution=16, frame_skip=frame_skip)
    try:
        _, info = env.reset(seed=int(seed))
        states = [info]
        for a in np.asarray(actions).reshape(-1):
            _, _, te, tr, info = env.step(int(a))
            states.append(info)
            if te or tr:
                break
    finally:
        env.close()
    return states


# ----------------------------------------------------------------------------------------------
# pictures
def _save_png(img: np.ndarray, path: Path) -> Path:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img).save(path)
    return path


def overview(tasks=None, out_dir=None, seed: int = 0, width: int = 640, height: int = 400) -> list[Path]:
    """A third-person picture of each task right after ``reset(seed)``: all eight as a 2 x 4 grid
    ``arena_overview.png`` (``tasks=None``), else one ``arena_<task>.png`` per task."""
    out_dir = IMG_DIR if out_dir is None else Path(out_dir)
    individual = tasks is not None
    paths, tiles = [], []
    for name in _names(tasks):
        base, reduced = parse_task(name)
        env = make_arena(base, reduced=reduced)
        try:
            env.reset(seed=seed)
            img = env.render_view("overview", width, height)
        finally:
            env.close()
        tiles.append((name, img))
        if individual:
            paths.append(_save_png(img, out_dir / f"arena_{name}.png"))
    if not individual:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(2, 4, figsize=(16, 5.4))
        for i, (name, img) in enumerate(tiles):
            ax = axes[i // 4, i % 4]
            ax.imshow(img)
            ax.set_title(name, fontsize=11)
            ax.axis("off")
        fig.tight_layout()
        p = out_dir / "arena_overview.png"
        fig.savefig(p, dpi=80)
        plt.close(fig)
        paths.append(p)
    return paths


def _rect(ax, x0, x1, y0, y1, color, label=None, **kw):
    import matplotlib.patches as mp

    ax.add_patch(mp.Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor=color, edgecolor="k", lw=0.8, **kw))
    if label:
        ax.text((x0 + x1) / 2, (y0 + y1) / 2, label, ha="center", va="center", fontsize=7)


def draw_layout(ax, spec, boxes=None, dims: bool = True, spawn: bool = True) -> None:
    """Top-down schematic of ``spec`` on ``ax`` (table x to the right, table z up)."""
    import matplotlib.patches as mp

    S = spec.size
    ax.add_patch(mp.Rectangle((0, 0), S, S, facecolor="#efe9e1", edgecolor="k", lw=1.5))
    if spawn:
        x0, x1, y0, y1 = spec.agent_region
        ax.add_patch(mp.Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor="none", edgecolor="tab:blue", lw=1.0, ls="--"))
        ax.text(x0 + 0.3 * spec.scale, y1 - 1.0 * spec.scale, "agent spawn", color="tab:blue", fontsize=7, va="top")
    for b in spec.blocks:
        _rect(
            ax,
            b.x0,
            b.x1,
            b.y0,
            b.y1,
            "#9cc3df" if b.name != "pillar" else "#6f9fc6",
            {"goal_block": "goal\nblock", "other_block": "block", "pillar": "pillar"}[b.name],
        )
    r = spec.ramp
    _rect(ax, r.x0, r.x1, r.y0, r.y1, "#ff66ff", "ramp\n(up to -x)")
    ax.annotate(
        "",
        xy=(r.x0 + 0.5 * spec.scale, r.y0 + 0.8 * spec.scale),
        xytext=(r.x1 - 0.5 * spec.scale, r.y0 + 0.8 * spec.scale),
        arrowprops=dict(arrowstyle="->", lw=1),
    )
    g = spec.goal_center
    ax.add_patch(mp.Circle((g[0], g[1]), spec.goal_radius, facecolor="#22cc33", edgecolor="k", alpha=0.8))
    for x0, x1 in spec.gaps:
        ax.add_patch(
            mp.Rectangle(
                (x0, spec.row_y - spec.row_half_depth),
                x1 - x0,
                2 * spec.row_half_depth,
                facecolor="none",
                edgecolor="tab:red",
                hatch="//",
                lw=0.8,
            )
        )
        if dims:
            ax.annotate(
                f"gap {x1 - x0:g}",
                ((x0 + x1) / 2, spec.row_y + spec.row_half_depth + 0.4 * spec.scale),
                ha="center",
                va="bottom",
                fontsize=7,
                color="tab:red",
            )
    bh = spec.box_half[0]
    cands = spec.box_candidates
    for i, (cx, cy) in enumerate(cands):
        placed = boxes is None and spec.box_mode == "fixed"
        _rect(
            ax,
            cx - bh,
            cx + bh,
            cy - bh,
            cy + bh,
            "#b98a55" if placed else "none",
            "box" if placed else "",
            ls="-" if placed else ":",
        )
        if spec.box_mode == "choice":
            ax.text(cx, cy, "ABCD"[i], ha="center", va="center", fontsize=9, color="#7a5320")
    if boxes is not None:
        for cx, cy in boxes:
            _rect(ax, cx - bh, cx + bh, cy - bh, cy + bh, "#b98a55", "box")
    if dims:
        blocks = [spec.goal_block, spec.other_block] + ([spec.pillar] if spec.pillar else [])
        for b in blocks:
            ax.annotate(
                f"{b.x0:g}..{b.x1:g}", ((b.x0 + b.x1) / 2, b.y0 - 0.4 * spec.scale), ha="center", va="top", fontsize=6
            )
        ax.annotate(
            f"{r.x0:g}..{r.x1:g}", ((r.x0 + r.x1) / 2, r.y0 - 0.4 * spec.scale), ha="center", va="top", fontsize=6
        )
    ax.set_xlim(-0.5, S + 0.5)
    ax.set_ylim(-0.5, S + 0.5)
    ax.set_aspect("equal")


def layout(out_dir=None) -> list[Path]:
    """Top-down diagrams of the four tasks, full and reduced side by side (``arena_layout.png``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = IMG_DIR if out_dir is None else Path(out_dir)
    fig, axes = plt.subplots(2, 4, figsize=(18, 9.4))
    for i, t in enumerate(TASKS):
        for j, red in enumerate((False, True)):
            spec = arena_spec(t, red)
            ax = axes[j, i]
            draw_layout(ax, spec)
            ax.set_title(f"{task_name(t, red)}  ({spec.size:g} x {spec.size:g}, {spec.time_limit} frames)", fontsize=10)
            ax.set_xlabel("x")
            ax.set_ylabel("z (table) = PyBullet y")
    fig.tight_layout()
    p = out_dir / "arena_layout.png"
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=80)
    plt.close(fig)
    return [p]


def _load_demo(task: str, demo=None):
    from ppod_ros.io.bags import read_episode

    path = Path(demo) if demo is not None else demo_path(task)
    return read_episode(path), path


def strip(task: str, demo=None, frames: int = 10, out=None, scale: int = 3) -> Path:
    """A strip of ``frames`` first-person frames evenly spaced over the task's demonstration."""
    ep, _ = _load_demo(task, demo)
    name = _names([task])[0]
    idx = np.linspace(0, len(ep.obs) - 1, frames).round().astype(int)
    tiles = []
    for i in idx:
        f = np.kron(ep.obs[i], np.ones((scale, scale, 1), dtype=np.uint8))
        tiles.append(np.pad(f, ((0, 0), (0, 4), (0, 0)), constant_values=255))
    img = np.concatenate(tiles, axis=1)[:, :-4]
    out = IMG_DIR / f"strip_{name}.png" if out is None else Path(out)
    return _save_png(img, out)


def trajectory(task: str, demo=None, seed: int | None = None, out=None) -> Path:
    """The paper's Figure S1 for one episode: the path on the floor plan (table x-z, top) and the
    height profile (table x-y, bottom). From the task's demonstration (replayed from its seed) or,
    with ``seed``, from a fresh tele-operated episode."""
    name = _names([task])[0]
    base, reduced = parse_task(name)
    if seed is None:
        ep, _ = _load_demo(name, demo)
        if ep.meta.get("seed") is None:
            raise ValueError(
                f"{name}: the demonstration has no reset seed in its metadata, so it cannot be "
                "replayed (a tele-op capture after the simulator's first episode); pass --seed"
            )
        states = replay_states(name, ep.actions[:, 0], ep.meta["seed"], ep.meta.get("frame_skip", 2))
        label = f"demonstration (seed {ep.meta['seed']}, {len(ep)} steps)"
    else:
        env = make_arena(base, reduced=reduced, resolution=16)
        try:
            _, states = record_teleop_episode(env, seed, keep_obs=False)
        finally:
            env.close()
        label = f"tele-operator, seed {seed}, {len(states) - 1} steps"
    return paths_figure(name, [states], label, IMG_DIR / f"trajectory_{name}.png" if out is None else Path(out))


def paths_figure(task: str, episodes, title: str, out, successes=None) -> Path:
    """The paper's Figure S1 for one or more episodes of ``task`` (a reduced or full arena name):
    each episode's path on the floor plan (table x-z, top) and its height profile (table x-y,
    bottom). ``episodes``: per episode the list of :meth:`ArenaEnv.state` dicts, one per step.
    One episode is coloured by step (its boxes' paths dotted); several get one colour each, solid
    for ``successes[i]`` true and dashed otherwise."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base, reduced = parse_task(task)
    spec = arena_spec(base, reduced)
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(6.4, 8.6), gridspec_kw=dict(height_ratios=[3.2, 1]))
    last_boxes = np.array([s["box_pos"] for s in episodes[0]])[-1, :, :2]
    draw_layout(ax0, spec, boxes=last_boxes, dims=False, spawn=False)
    if len(episodes) == 1:
        states = episodes[0]
        a = np.array([s["agent_pos"] for s in states])
        boxes = np.array([s["box_pos"] for s in states])  # (T+1, n, 3)
        for k in range(boxes.shape[1]):
            ax0.plot(boxes[:, k, 0], boxes[:, k, 1], color="#7a5320", lw=1, ls=":")
            ax0.plot(boxes[0, k, 0], boxes[0, k, 1], "s", color="#7a5320", ms=4, mfc="none")
        sc = ax0.scatter(a[:, 0], a[:, 1], c=np.arange(len(a)), cmap="viridis", s=4, zorder=5)
        ax0.plot(a[0, 0], a[0, 1], "o", color="tab:blue", ms=7, zorder=6, label="start")
        ax0.plot(a[-1, 0], a[-1, 1], "*", color="tab:red", ms=11, zorder=6, label="end")
        fig.colorbar(sc, ax=ax0, label="step", shrink=0.7)
        ax1.scatter(a[:, 0], a[:, 2] - spec.agent.half_height, c=np.arange(len(a)), cmap="viridis", s=4)
    else:
        colors = plt.get_cmap("tab10")
        for i, states in enumerate(episodes):
            a = np.array([s["agent_pos"] for s in states])
            ok = True if successes is None else bool(successes[i])
            style = dict(color=colors(i % 10), lw=1.2, ls="-" if ok else "--", alpha=0.9)
            ax0.plot(a[:, 0], a[:, 1], **style, zorder=5)
            ax0.plot(a[0, 0], a[0, 1], "o", color=style["color"], ms=4, zorder=6)
            ax0.plot(a[-1, 0], a[-1, 1], "*" if ok else "x", color=style["color"], ms=8, zorder=6)
            ax1.plot(a[:, 0], a[:, 2] - spec.agent.half_height, **style)
        ax0.plot([], [], "k-", label="success")
        ax0.plot([], [], "k--", label="failure")
    ax0.legend(loc="upper right", fontsize=8)
    ax0.set_title(f"{task}: {title}", fontsize=10)
    ax0.set_xlabel("x")
    ax0.set_ylabel("z (table) = PyBullet y")
    ax1.axhline(spec.block_height, color="0.6", lw=0.8, ls="--")
    ax1.set_xlim(-0.5, spec.size + 0.5)
    ax1.set_ylim(-0.2 * spec.scale, spec.block_height * 1.6)
    ax1.set_xlabel("x")
    ax1.set_ylabel("height y (table)")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


# ----------------------------------------------------------------------------------------------
def _table(rows) -> str:
    lines = ["| task | success | mean length (steps) | max length | limit (steps) |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['successes']}/{r['episodes']} ({100 * r['success_rate']:.0f} %) | "
            f"{r['mean_length']:.0f} | {r['max_length']} | {r['limit_steps']} |"
            if r["mean_length"] is not None
            else f"| {r['task']} | 0/{r['episodes']} | - | - | {r['limit_steps']} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ppod arena", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    tasks_help = f"comma-separated task names (default all: {','.join(ALL_TASK_NAMES)})"
    p = sub.add_parser("demos", help="record one tele-operator demonstration per task")
    p.add_argument("--tasks", help=tasks_help)
    p.add_argument("--out", type=Path, help="parent folder (default ppod_ros/data/demos)")
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("teleop", help="tele-operator success rates")
    p.add_argument("--tasks", help=tasks_help)
    p.add_argument("--seeds", type=int, default=50, help="seeds 0..N-1 (default 50)")
    p.add_argument("--json", type=Path, help="also write the results here")
    p = sub.add_parser("overview", help="third-person picture of each task")
    p.add_argument("--tasks", help=tasks_help)
    p.add_argument("--out", type=Path, help="folder (default docs/img)")
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("layout", help="top-down diagrams of all tasks")
    p.add_argument("--out", type=Path, help="folder (default docs/img)")
    for name, helptext in (
        ("strip", "first-person frames of a demonstration"),
        ("trajectory", "X-Y / X-Z trajectory plot of an episode (Fig. S1 style)"),
    ):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("task")
        p.add_argument("--demo", type=Path, help="bag (default: the task's demonstration)")
        p.add_argument("--out", type=Path, help="PNG path (default docs/img/...)")
        if name == "strip":
            p.add_argument("--frames", type=int, default=10)
        else:
            p.add_argument("--seed", type=int, help="a fresh tele-operated episode instead of the demo")
    args = ap.parse_args(argv)

    try:
        if args.cmd == "demos":
            make_arena_demos(args.out, tasks=args.tasks, seed=args.seed)
        elif args.cmd == "teleop":
            rows = []
            for name in _names(args.tasks):
                r = teleop_success(name, range(args.seeds))
                rows.append(r)
                print(
                    f"{name}: {r['successes']}/{r['episodes']} successes, mean length "
                    f"{r['mean_length']}, failed seeds {r['failed_seeds']} ({r['seconds']:.0f} s)",
                    flush=True,
                )
            print(_table(rows))
            if args.json:
                args.json.write_text(json.dumps(rows, indent=1))
        elif args.cmd == "overview":
            for p_ in overview(args.tasks, args.out, args.seed):
                print(p_)
        elif args.cmd == "layout":
            for p_ in layout(args.out):
                print(p_)
        elif args.cmd == "strip":
            print(strip(args.task, args.demo, args.frames, args.out))
        elif args.cmd == "trajectory":
            print(trajectory(args.task, args.demo, args.seed, args.out))
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"ppod arena: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
